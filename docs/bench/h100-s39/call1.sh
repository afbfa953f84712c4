#!/usr/bin/env bash
# Session 39, call 1 (carry [".whl"]). QPSettings.eq_rows=14 on the loop kernel (fused._loop_kernel_eq:
# the elimination made in registers from the full S, L⁻¹Āᵀ, L⁻¹; S' = S_ii − T1ᵀT1). Session 38 timed
# the loop on 28 rows at 289 us against ~560 (XLA elimination before it). ptxas (triton 3.9.0, 2 warps):
# 165 registers, no spills, iteration loop 169 SASS instructions against 350.
# Prediction, streamed ms per 16384 QPs vs eq_rows=0 (~2.09): loop kernel 300 +- 30 us (560), scale
# kernel unchanged (session 38's 356 against 276 us is checked here by tracing both, last): -0.25 +- 0.08 ms.
# After the first try: the loop kernel makes S' = Bt'ᵀBt' by 16-row chunks (163 registers, 4,600 instructions).
# Then the final refinement on Ēx = b̄ (168 registers, 20 B spilled, 5,024 instructions). Not run in session 39.
source experiments/gpu_setup.sh || exit 1
nvidia-smi --query-gpu=name,driver_version,clocks.sm --format=csv,noheader
T0=$(date +%s)
el() { echo $(( $(date +%s) - T0 )); }
timeout 170 python3 experiments/warm_gap.py --batch 16384 --eq 14 --loops pallas --variants eq_rows=0,eq_rows=14 \
  --ways stream --no-trace --reps 20 --alternate 3 --out $OUT/wg_ab.json 2>&1 | grep -E "pipelined|alternate|Error|error" | tail -20
echo "A/B $(el) s"
BQ="--closed-chain --single-stance --batches 16384 --reps 5 --pallas-warps none"
for v in "" "eq_rows=14"; do
  d=bqp_$(echo "${v:-committed}" | tr '=+' '__')
  timeout 130 python3 experiments/env_variant.py --bench qp ${v:+--variant $v} -- $BQ --out $OUT/$d 2>&1 \
    | grep -E "^\| [0-9]+ \| (cold|loopk|warm)|OSQP C|Error|rror" | sed "s/^/${v:-committed} /"
  echo "bench.qp ${v:-committed} $(el) s"
done
timeout 140 python3 experiments/warm_gap.py --batch 16384 --eq 14 --loops pallas --variants eq_rows=0,eq_rows=14 \
  --ways jit_full,jit_x --reps 5 --out $OUT/wg_trace.json > $OUT/wg_trace.txt 2>&1
grep -E "trace| us  x|Error" $OUT/wg_trace.txt | head -50
echo "trace $(el) s"
