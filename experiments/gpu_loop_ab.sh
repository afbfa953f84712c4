#!/usr/bin/env bash
# One device call: time versions of mjx_loco/qp/fused.py against each other, alternated in the
# same call (METHOD.md: rerun the baseline beside the change). Each version is a file
# ab/<name>.py in the repo root, untracked and carried with the tree, for example:
#   mkdir -p ab && git show 0bf2857~1:mjx_loco/qp/fused.py > ab/before.py
#   git show 0bf2857:mjx_loco/qp/fused.py > ab/cols.py && cp mjx_loco/qp/fused.py ab/now.py
# Usage (repo root, device machine): bash experiments/gpu_loop_ab.sh "now before cols now"
# What it times, each under a limit, results under $OUT:
#   1. for each name in the order given, setup_breakdown's loop-kernel stage (controller's size,
#      16384 QPs): sb_<i>_<name>.json;
#   2. the first two distinct names: bench.qp on the controller's QPs at 16384, loop-kernel warps
#      1, 2, 4 (paired matvec): qp_<name>.json;
#   3. the last name: bench.qp at its defaults (4096, 8192, 16384): bench-qp/.
# The tree is left with the last name's fused.py.
set -u
source experiments/gpu_setup.sh || exit 1
nvidia-smi --query-gpu=name,driver_version,clocks.sm,clocks.max.sm --format=csv,noheader
order=${1:-"now before now"}
use() { cp "ab/$1.py" mjx_loco/qp/fused.py || exit 1; }
i=0
for v in $order; do
  use "$v"; i=$((i + 1))
  echo "== $i $v: loop stage"
  timeout ${SB_T:-60} python3 experiments/setup_breakdown.py --batch 16384 --n 38 --m 42 --reps 5 \
    --only 'admm_loop_50_kernel_sym_w2$' --out "$OUT/sb_${i}_$v.json" 2>&1 | grep -E "kernel_sym|FAILED"
done
for v in $(echo $order | tr ' ' '\n' | awk '!seen[$0]++' | head -2); do
  use "$v"
  echo "== $v: bench.qp, loop-kernel warps"
  timeout ${QP_T:-110} python3 -m mjx_loco.bench.qp --closed-chain --single-stance --batches 16384 --reps 3 \
    --pallas-warps none --loop-warps 1,2,4 --loop-sym --out "$OUT/qp_$v" 2>&1 | grep -E "^batch|OSQP|rror"
done
last=$(echo $order | awk '{print $NF}')
use "$last"
echo "== $last: bench.qp defaults"
timeout ${QPD_T:-150} python3 -m mjx_loco.bench.qp --closed-chain --single-stance --reps 3 \
  --out "$OUT/bench-qp" > "$OUT/qp_defaults.log" 2>&1
tail -24 "$OUT/qp_defaults.log"
