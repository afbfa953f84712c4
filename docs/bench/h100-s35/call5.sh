#!/usr/bin/env bash
# Session 35, call 5 (carry [".whl"]; ~150 s with the start, on the 343 s left): QPSettings.top_warps,
# the two top-level kernels at 4 (as committed), 2 and 1 warps, on the committed controller
# (factor_gemms auto, the loop kernel at 1 warp), alternated in one process; then a trace at 2.
# Predictions (before the call): top_warps=2 -0.02 ms (-0.06 to +0.03); top_warps=1 +0.02
# (-0.04 to +0.1), against 4.
source experiments/gpu_setup.sh >/dev/null 2>&1 || exit 1
nvidia-smi --query-gpu=name,driver_version,clocks.sm --format=csv,noheader
timeout 100 python3 experiments/warm_gap.py --batch 16384 --loops pallas \
  --variants top_warps=4,top_warps=2,top_warps=1 --ways stream --no-trace --reps 20 --alternate 3 \
  --out $OUT/wg_top.json 2>&1 | grep -E "alternate|Error"
timeout 60 python3 experiments/warm_gap.py --batch 16384 --loops pallas --variants top_warps=2 \
  --ways jit_full,jit_x --reps 3 --out $OUT/trace_top2.json 2>&1 | grep -E "trace jit_full|chol_top" | head -6
