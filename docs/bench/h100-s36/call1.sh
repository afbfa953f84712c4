#!/usr/bin/env bash
# Session 36, call 1 (carry [".whl"]; ~300-400 s on a fresh H100):
# (1) warm_gap --variants: the committed controller setting against pad_a_rows=false (Ā at its
#     true m rows, the Gram kernel pads L⁻¹Āᵀ and S in columns, kernel B writes only the padded
#     L⁻¹), one process, three alternated rounds (streamed ms per 16384 QPs);
# (2) bench.qp at 16384 on both (QPs/s and the GPU's accuracy against OSQP);
# (3) a trace of pad_a_rows=false (kernel times).
source experiments/gpu_setup.sh || exit 1
nvidia-smi --query-gpu=name,driver_version,clocks.sm --format=csv,noheader
T0=$(date +%s)
el() { echo $(( $(date +%s) - T0 )); }
V=pad_a_rows=true,pad_a_rows=false
timeout 200 python3 experiments/warm_gap.py --batch 16384 --loops pallas --variants $V --ways stream --no-trace \
  --reps 20 --alternate 3 --out $OUT/wg_ab.json 2>&1 | grep -E "pipelined|alternate|Error|error" | tail -12
echo "A/B $(el) s"
for f in --pad-a-rows --no-pad-a-rows; do
  timeout 90 python3 -m mjx_loco.bench.qp --closed-chain --single-stance --batches 16384 --reps 5 --pallas-warps none \
    $f --out $OUT/bqp$f 2>&1 | grep -E "^\| 16384|OSQP C|Error" | sed "s/^/$f /"
  echo "bench $f $(el) s"
done
timeout 150 python3 experiments/warm_gap.py --batch 16384 --loops pallas --variants pad_a_rows=false \
  --ways jit_full --reps 3 --out $OUT/trace.json 2>&1 | grep -E "trace jit_full|us  x|Error" | head -48
echo "trace $(el) s"
rm -f $OUT/*/*.partial*
