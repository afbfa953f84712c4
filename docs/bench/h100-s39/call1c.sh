#!/usr/bin/env bash
# Session 39, call 1c (carry [".whl"]): call1.sh cut to fit the device time left after five
# failed starts (381 s): the streamed A/B (its eq_rows=0 row is the baseline) and bench.qp with eq_rows=14 (accuracy), no trace. Prediction as call1.sh.
source experiments/gpu_setup.sh || exit 1
nvidia-smi --query-gpu=name,driver_version,clocks.sm --format=csv,noheader
T0=$(date +%s)
el() { echo $(( $(date +%s) - T0 )); }
timeout 110 python3 experiments/warm_gap.py --batch 16384 --eq 14 --loops pallas --variants eq_rows=0,eq_rows=14 \
  --ways stream --no-trace --reps 10 --alternate 3 --out $OUT/wg_ab.json 2>&1 | grep -E "pipelined|alternate|Error|error" | tail -20
echo "A/B $(el) s"
BQ="--closed-chain --single-stance --batches 16384 --reps 5 --pallas-warps none --osqp-n 200"
for v in "eq_rows=14"; do
  d=bqp_$(echo "${v:-committed}" | tr '=+' '__')
  timeout 100 python3 experiments/env_variant.py --bench qp ${v:+--variant $v} -- $BQ --out $OUT/$d 2>&1 \
    | grep -E "^\| [0-9]+ \| (cold|loopk|warm)|OSQP C|Error|rror" | sed "s/^/${v:-committed} /"
  echo "bench.qp ${v:-committed} $(el) s"
done
