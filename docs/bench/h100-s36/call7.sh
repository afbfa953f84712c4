#!/usr/bin/env bash
# Session 36, call 7 (carry [".whl"]; ~300-420 s): the controller has pad_a_rows=False, narrow_cols=True.
# (1) warm_gap: committed against gram_split=true (the Gram kernel's products in row blocks of L⁻¹),
#     three rounds; (2) a trace of gram_split; (3) bench.qp at 16384 on both (names without '=', so
#     that the JSON comes back).
source experiments/gpu_setup.sh || exit 1
nvidia-smi --query-gpu=name,driver_version,clocks.sm --format=csv,noheader
T0=$(date +%s)
el() { echo $(( $(date +%s) - T0 )); }
timeout 150 python3 experiments/warm_gap.py --batch 16384 --loops pallas --variants gram_split=false,gram_split=true \
  --ways stream --no-trace --reps 20 --alternate 3 --out $OUT/wg_ab.json 2>&1 | grep -E "pipelined|alternate|Error|error" | tail -10
echo "A/B $(el) s"
timeout 80 python3 experiments/warm_gap.py --batch 16384 --loops pallas --variants gram_split=true \
  --ways jit_full,jit_x --reps 3 --out $OUT/trace_split.json 2>&1 | grep -E "trace jit_full|us  x" | head -10
echo "trace $(el) s"
BQ="--closed-chain --single-stance --batches 16384 --reps 5 --pallas-warps none"
for v in false true; do
  timeout 100 python3 experiments/env_variant.py --bench qp --variant gram_split=$v -- $BQ --out $OUT/bqp_split_$v 2>&1 \
    | grep -E "^\| [0-9]+ \| (cold|loopk) |OSQP C|Error" | sed "s/^/split=$v /"
  echo "bench $v $(el) s"
done
rm -f $OUT/*/*.partial*
