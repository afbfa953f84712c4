#!/usr/bin/env bash
# Session 35, call 2 (carry [".whl"]; ~330-420 s on a fresh H100), after call 1 (call1.sh) showed the
# K kernel slower than XLA's K and the Gram kernel faster than cuBLAS's two gemms. On the tree with
# QPSettings.factor_gemms="pallas_x3_gram" (K0 by XLA, L⁻¹Āᵀ and S by the 3xTF32 kernel), which the
# controller now takes through "auto":
# (1) warm_gap --variants, one process, two alternated rounds: xla (the old controller), pallas_x3,
#     pallas_x3_gram, and pallas_x3_gram with the loop kernel at 1 and 4 warps (it is 2);
# (2) bench.qp, the committed controller (auto) at 4096, 8192, 16384, and factor_gemms=xla at 16384;
# (3) bench.env at 4096 envs: old (factor_gemms=xla, experiments/env_variant.py) then the committed;
# (4) a trace of the committed controller.
# Predictions (written before the call; BENCHMARKS.md session 35), streamed ms against xla:
#   pallas_x3_gram -0.08 (-0.15 to -0.02); against pallas_x3 -0.05 (-0.12 to +0.02);
#   loop kernel at 1 warp +0.05 (-0.05 to +0.2), at 4 warps +0.1 (0 to +0.3);
#   bench.qp's controller row at 16384 ~6.6M QPs/s streamed (6.4-6.9M), accuracy unchanged
#   (warm median 7.4e-3, p99 7.2e-2, 0 non-finite); the env ratio +0.003 (noise-sized).
source experiments/gpu_setup.sh || exit 1
nvidia-smi --query-gpu=name,driver_version,clocks.sm --format=csv,noheader
T0=$(date +%s)
el() { echo $(( $(date +%s) - T0 )); }
V=factor_gemms=xla,factor_gemms=pallas_x3,factor_gemms=pallas_x3_gram
V=$V,factor_gemms=pallas_x3_gram+pallas_warps=1,factor_gemms=pallas_x3_gram+pallas_warps=4
timeout 200 python3 experiments/warm_gap.py --batch 16384 --loops pallas --variants $V --ways stream --no-trace \
  --reps 20 --alternate 2 --out $OUT/wg_ab.json 2>&1 | grep -E "pipelined|alternate|Error|error" | tail -16
echo "A/B $(el) s"
timeout 120 python3 -m mjx_loco.bench.qp --closed-chain --single-stance --batches 4096,8192,16384 --reps 5 \
  --pallas-warps none --out $OUT/bqp_auto 2>&1 | grep -E "^\| [0-9]|OSQP C" | sed "s/^/auto /"
echo "bench auto $(el) s"
timeout 90 python3 -m mjx_loco.bench.qp --closed-chain --single-stance --batches 16384 --reps 5 --pallas-warps none \
  --factor-gemms xla --out $OUT/bqp_xla 2>&1 | grep -E "^\| 16384|OSQP C" | sed "s/^/xla /"
echo "bench xla $(el) s"
EA="--envs 4096 --breakdown-envs 0 --no-compare --budget-s 200"
timeout 100 python3 experiments/env_variant.py --variant factor_gemms=xla -- $EA --out $OUT/env_old 2>&1 \
  | grep -E "env_variant|^\| |Error" | head -12
echo "env old $(el) s"
timeout 100 python3 experiments/env_variant.py -- $EA --out $OUT/env_new 2>&1 | grep -E "^\| |Error" | head -12
echo "env new $(el) s"
if [ "$(el)" -lt 480 ]; then
  timeout $(( 560 - $(el) )) python3 experiments/warm_gap.py --batch 16384 --loops pallas --variants factor_gemms=auto \
    --ways jit_full,jit_x --reps 3 --out $OUT/trace_auto.json 2>&1 | grep -E "trace jit_full|us  x" | head -14
  echo "trace $(el) s"
fi
rm -f $OUT/*/*.partial*
