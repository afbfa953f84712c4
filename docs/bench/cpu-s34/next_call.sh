#!/usr/bin/env bash
# Planned for the next session with device time (not run in session 34, which had 216 s left of the
# 1,800, under the 240 s a machine needs to start). Carry [".whl"]; if .whl/ is missing, first
# `bash ../shared/tools/gpu-wheels.sh osqp==1.1.3` here. ~300-380 s of wall on a fresh H100.
# (1) An A/B in ONE process of QPSettings.factor_gemms (xla = the committed controller, pallas,
#     pallas_x3) and factor_k_in_scale (K0 in the scale kernel), streamed ms per 16384 controller
#     QPs, two alternated rounds after each row's own timing (warm_gap --variants, session 34: no
#     ab/ copies needed);
# (2) per-kernel traces of pallas_x3 with and without K0 in the scale kernel (mjx_loco_qp_k,
#     mjx_loco_qp_gram, mjx_loco_qp_scale by name);
# (3) bench.qp at 16384 on xla, pallas_x3 and pallas_x3 + K0 in the scale kernel: QPs/s and the
#     GPU's own 3xTF32 accuracy against OSQP.
# Short window: BENCH=0 skips (3) (~180 s).
source experiments/gpu_setup.sh || exit 1
nvidia-smi --query-gpu=name,driver_version,clocks.sm --format=csv,noheader
T0=$(date +%s)
V=factor_gemms=xla,factor_gemms=pallas,factor_gemms=pallas_x3
V=$V,factor_gemms=pallas+factor_k_in_scale=true,factor_gemms=pallas_x3+factor_k_in_scale=true
timeout 260 python3 experiments/warm_gap.py --batch 16384 --loops pallas --variants $V --ways stream --no-trace \
  --reps 20 --alternate 2 --out $OUT/wg_ab.json 2>&1 | grep -E "pipelined|alternate|Error|error" | tail -16
echo "A/B $(( $(date +%s) - T0 )) s"
timeout 120 python3 experiments/warm_gap.py --batch 16384 --loops pallas \
  --variants factor_gemms=pallas_x3,factor_gemms=pallas_x3+factor_k_in_scale=true \
  --ways jit_full,jit_x --reps 3 --out $OUT/trace_x3.json 2>&1 | grep -E "trace jit_full|us  x" | head -48
echo "trace $(( $(date +%s) - T0 )) s"
if [ "${BENCH:-1}" = 1 ]; then
  for g in xla pallas_x3 pallas_x3_kis; do
    timeout 90 python3 -m mjx_loco.bench.qp --closed-chain --single-stance --batches 16384 --reps 5 --pallas-warps none \
      --factor-gemms ${g%_kis} $([ "$g" != "${g%_kis}" ] && echo --factor-k-in-scale) --out $OUT/bqp_$g 2>&1 \
      | grep -E "^\| 16384|OSQP C" | sed "s/^/$g /"
    echo "bench $g $(( $(date +%s) - T0 )) s"
  done
fi
rm -f $OUT/*/*.partial*
