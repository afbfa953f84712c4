#!/usr/bin/env bash
# Session 38, call 1 (carry [".whl"]). QPSettings.eq_rows (new): the first 14 rows of the
# controller's QP (closed chain, single stance: n 38, m 42) are equalities, kept exactly in each
# x-update (admm._eliminate, XLA ops after the Gram kernel); the loop kernel then runs on 28 rows
# (tile 32 instead of 64). Prediction before timing, streamed ms per 16384 QPs against eq_rows=0:
# loop kernel 560 -> ~200 us (a quarter of the pair's FP work; its latency-bound parts shrink
# less), the XLA post-step +150 to +300 us (~15-25 small fusions): -0.15 +- 0.10 ms.
# (1) warm_gap A/B on random QPs with 14 leading equalities, alternated; (2) a trace of eq_rows=14;
# (3) bench.qp at 16384 on the controller's QPs, committed and eq_rows=14 (accuracy and speed).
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
grep -E "trace| us  x|Error" $OUT/wg_trace_eq14.txt | head -70
echo "trace $(el) s"
BQ="--closed-chain --single-stance --batches 16384 --reps 5 --pallas-warps none"
for v in "" "eq_rows=14"; do
  d=bqp_$(echo "${v:-committed}" | tr '=+' '__')
  timeout 120 python3 experiments/env_variant.py --bench qp ${v:+--variant $v} -- $BQ --out $OUT/$d 2>&1 \
    | grep -E "^\| [0-9]+ \| (cold|loopk) |OSQP C|Error" | sed "s/^/${v:-committed} /"
  echo "bench.qp ${v:-committed} $(el) s"
done
