#!/usr/bin/env bash
# One device call: check the fused Pallas QP kernel on the GPU, then time it next to the XLA
# solver and bare-physics-vs-controlled env throughput. Usage (repo root, device machine):
#   bash experiments/gpu_fused_qp.sh [qp|env|all] ; results under $OUT
set -u
source experiments/gpu_setup.sh || exit 1
nvidia-smi --query-gpu=name,driver_version,clocks.sm,clocks.mem --format=csv
what=${1:-all}
if [[ $what == qp || $what == all ]]; then
  if [[ ${TESTS:-0} == 1 ]]; then
    timeout 240 python3 -m pytest -x -q -p no:cacheprovider tests/test_qp_fused.py 2>&1 | tail -15
  fi
  # the accuracy columns (vs OSQP at 1e-9) of the fused rows are the GPU kernel's correctness check
  timeout 180 python3 -m mjx_loco.bench.qp --out $OUT/bench-qp --pallas-warps 4,8 --reps 3 2>&1 | tail -24
fi
if [[ $what == env || $what == all ]]; then
  QPB=""
  if [[ $what == all ]] && ! grep -q '"fused-w4"' $OUT/bench-qp/qp_bench.json 2>/dev/null; then
    echo "fused kernel rows missing: env bench on the XLA solver"; QPB="--qp-backend xla"
  fi
  timeout ${ENV_TIMEOUT:-280} python3 -m mjx_loco.bench.env $QPB --out $OUT/bench-env --budget-s ${ENV_BUDGET:-230} 2>&1 | tail -34
fi
