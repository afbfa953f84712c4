#!/usr/bin/env bash
# Session 38, call 2 (carry [".whl"]). Call 1: eq_rows=14 with admm._eliminate as XLA ops ran 4.89
# against 2.10 ms (two multiply-reduce fusions 1.35 + 0.91 ms), but its loop kernel took 289 us
# against ~560. Now the Gram kernel makes the elimination itself (fused.gram_elim_call; ptxas at
# 4 warps: 255 registers, no spills, 4,376 instructions a thread against the Gram kernel's 1,328).
# Prediction before timing, streamed ms per 16384 QPs against eq_rows=0: the new kernel 350-450 us
# (replacing the Gram kernel's 292), the loop kernel 289 (560), ~40 us of extra vector passes:
# -0.10 +- 0.08 ms. With factor_halves on top: a further -0.02.
source experiments/gpu_setup.sh || exit 1
nvidia-smi --query-gpu=name,driver_version,clocks.sm --format=csv,noheader
T0=$(date +%s)
el() { echo $(( $(date +%s) - T0 )); }
V=eq_rows=0,eq_rows=14,eq_rows=14+factor_halves=ieee+top_warps=1
timeout 200 python3 experiments/warm_gap.py --batch 16384 --eq 14 --loops pallas --variants $V \
  --ways stream --no-trace --reps 20 --alternate 3 --out $OUT/wg_ab.json 2>&1 | grep -E "pipelined|alternate|Error|error" | tail -20
echo "A/B $(el) s"
timeout 120 python3 experiments/warm_gap.py --batch 16384 --eq 14 --loops pallas --variants eq_rows=14 \
  --ways jit_full,jit_x --reps 5 --out $OUT/wg_trace_eq14.json > $OUT/wg_trace_eq14.txt 2>&1
grep -E "trace| us  x|Error" $OUT/wg_trace_eq14.txt | head -34
echo "trace $(el) s"
BQ="--closed-chain --single-stance --batches 16384 --reps 5 --pallas-warps none"
for v in "eq_rows=14"; do
  d=bqp_$(echo "${v:-committed}" | tr '=+' '__')
  timeout 200 python3 experiments/env_variant.py --bench qp ${v:+--variant $v} -- $BQ --out $OUT/$d 2>&1 \
    | grep -E "^\| [0-9]+ \| (cold|loopk) |OSQP C|Error|rror" | sed "s/^/${v:-committed} /"
  echo "bench.qp ${v:-committed} $(el) s"
done
