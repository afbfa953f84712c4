#!/usr/bin/env bash
# One device call for the lanes QP path (qp/lanes.py): results under $OUT. Usage (repo root,
# device machine; carry .whl for qp and env, nothing for sb):
#   bash experiments/gpu_lanes.sh qp   # bench.qp's lanes rows (lanes-g4, lanes, loopk-lchol after the
#                                      # loopk baseline), then setup_breakdown's split in the time left
#   bash experiments/gpu_lanes.sh sb   # setup_breakdown only (jax only: no wheels, the quickest check)
#   bash experiments/gpu_lanes.sh env  # bench.env at 4096 envs without and with the lanes QP, then a
#                                      # flat walk on the full preset with it (the controller-default check)
# Time limits (s): TOTAL_T for the whole call (default 560), BQ_T for bench.qp (330), SB_T for
# setup_breakdown alone (200), E_T per bench.env run (150); SB_ONLY overrides the split's rows,
# G the lane groups (4).
set -u
T0=$(date +%s)
what=${1:-qp}
case $what in qp|sb|env) ;; *) echo "gpu_lanes.sh: unknown target '$what'; allowed: qp, sb, env" >&2; exit 2 ;; esac
left() { echo $(( ${TOTAL_T:-560} - ( $(date +%s) - T0 ) )); }
if [[ $what == sb ]]; then
  export PYTHONPATH=$PWD PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
else
  source experiments/gpu_setup.sh || exit 1
fi
nvidia-smi --query-gpu=name,driver_version,clocks.sm,clocks.mem --format=csv
split() {   # setup_breakdown rows, exact names in the order given (the baseline before the rows compared with it)
  local only=${SB_ONLY:-$1}
  timeout "$2" python3 experiments/setup_breakdown.py --batch 16384 --n 38 --m 42 --reps 3 --only "$only" \
    --out "$OUT/sb_lanes.json" 2>&1 | tail -30
  echo "setup_breakdown rc=${PIPESTATUS[0]} at $(( $(date +%s) - T0 )) s"
}
case $what in
  qp)
    timeout "${BQ_T:-330}" python3 -m mjx_loco.bench.qp --closed-chain --single-stance --batches 16384 --reps 3 \
      --pallas-warps none --warm-backends pallas --lanes --out "$OUT/bq_lanes" 2>&1 | tail -40
    echo "bench.qp rc=${PIPESTATUS[0]} at $(( $(date +%s) - T0 )) s"
    if (( $(left) > 40 )); then
      split 'lanes_factor_forming_K_from_P_A$,admm_loop_50_lanes_w32_g4$,admm_loop_50_lanes_w32$,admm_loop_50_kernel_sym_w2$,alt_chol_inv_blocked_and_LinvAt_from_K$,form_K$,form_S$' "$(left)"
    fi ;;
  sb)
    split 'controller_setting_50_loop_pallas_blocked_chol_sym_w2$,controller_setting_50_loop_lanes_lanes_g4$,controller_setting_50_loop_lanes_lanes$,admm_loop_50_lanes_w32_g4$,lanes_factor_forming_K_from_P_A$' "${SB_T:-200}" ;;
  env)
    LQ="--qp-loop lanes --qp-triangular lanes --qp-lane-groups ${G:-4}"
    for tag in base lanes; do
      flags=""; [[ $tag == lanes ]] && flags=$LQ
      # shellcheck disable=SC2086
      timeout "${E_T:-150}" python3 -m mjx_loco.bench.env --envs 4096 --no-closed --no-parts $flags \
        --out "$OUT/env_$tag" 2>&1 | tail -15
      echo "bench.env $tag at $(( $(date +%s) - T0 )) s"
    done
    if (( $(left) > 60 )); then
      # shellcheck disable=SC2086
      timeout "$(left)" python3 -m mjx_loco.walk_demo --preset full --flat-envs 1024 --families flat --steps 60 \
        --chunk 30 $LQ --run "$OUT/walk_lanes" --force 2>&1 | tail -25
    fi ;;
esac
