#!/usr/bin/env bash
# Session 36, call 8 (carry [".whl"]; ~250 s; the last of the device time): end to end on one machine.
# (1) warm_gap: session 35's setting (pad_a_rows=true, narrow_cols=false) against the committed one,
#     three rounds; (2) bench.qp on the committed setting at 4096, 8192, 16384; (3) bench.qp on
#     session 35's setting at 16384.
source experiments/gpu_setup.sh || exit 1
nvidia-smi --query-gpu=name,driver_version,clocks.sm --format=csv,noheader
T0=$(date +%s)
el() { echo $(( $(date +%s) - T0 )); }
OLD=pad_a_rows=true+narrow_cols=false
timeout 100 python3 experiments/warm_gap.py --batch 16384 --loops pallas --variants $OLD,narrow_cols=true \
  --ways stream --no-trace --reps 20 --alternate 3 --out $OUT/wg_ab.json 2>&1 | grep -E "pipelined|alternate|Error|error" | tail -10
echo "A/B $(el) s"
BQ="--closed-chain --single-stance --reps 5 --pallas-warps none"
timeout 150 python3 -m mjx_loco.bench.qp $BQ --batches 4096,8192,16384 --out $OUT/bqp_new 2>&1 \
  | grep -E "^\| [0-9]+ \| (cold|loopk) |OSQP C|Error" | sed "s/^/new /"
echo "bench new $(el) s"
timeout 90 python3 experiments/env_variant.py --bench qp --variant $OLD -- $BQ --batches 16384 --out $OUT/bqp_old 2>&1 \
  | grep -E "env_variant|^\| [0-9]+ \| (cold|loopk) |OSQP C|Error" | sed "s/^/old /"
echo "bench old $(el) s"
rm -f $OUT/*/*.partial*
