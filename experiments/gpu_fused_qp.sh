#!/usr/bin/env bash
# One device call: check the fused Pallas QP kernel on the GPU, then time it next to the XLA
# solver and bare-physics-vs-controlled env throughput. Usage (repo root, device machine):
#   bash experiments/gpu_fused_qp.sh [qp|env|all] ; results under $OUT
set -u
source experiments/gpu_setup.sh || exit 1
nvidia-smi --query-gpu=name,driver_version,clocks.sm,clocks.mem --format=csv
what=${1:-all}
if [[ $what == qp || $what == all ]]; then
  if python3 -c "import pytest" 2>/dev/null; then
    timeout 240 python3 -m pytest -x -q -p no:cacheprovider tests/test_qp_fused.py 2>&1 | tail -15
  else
    echo "pytest not on the device: skipping tests/test_qp_fused.py"
  fi
  timeout 300 python3 -m mjx_loco.bench.qp --out $OUT/bench-qp --pallas-warps 4,8 2>&1 | tail -28
fi
if [[ $what == env || $what == all ]]; then
  timeout 330 python3 -m mjx_loco.bench.env --out $OUT/bench-env --budget-s 280 2>&1 | tail -40
fi
