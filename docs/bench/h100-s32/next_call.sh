#!/usr/bin/env bash
# Planned for session 33 (not run): (1) bench.qp on main (P + CR: the controller's factor_products
# "reduce") with --factor-products einsum as the same-call baseline; (2) an A/B of the rest of the
# factor's products as multiply + sum (W_more_reduce.patch, env MJX_W_{K,BT,S}=reduce); (3) a trace.
# Setup on the CPU first (untracked copies):
#   mkdir -p ab/main ab/W && cp mjx_loco/qp/admm.py ab/main/ && git apply docs/bench/h100-s32/W_more_reduce.patch \
#     && cp mjx_loco/qp/admm.py ab/W/ && git checkout mjx_loco/qp/admm.py
# Carry [".whl"]. ~250-300 s of wall. Short window: BENCH=0 (the A/B and the trace only, ~120 s).
source experiments/gpu_setup.sh || exit 1
nvidia-smi --query-gpu=name,driver_version,clocks.sm --format=csv,noheader
T0=$(date +%s)
declare -A ENVS=([main]="X=1" [Wk]="MJX_W_K=reduce" [Wbt]="MJX_W_BT=reduce" [Ws]="MJX_W_S=reduce"
  [Wall]="MJX_W_K=reduce MJX_W_BT=reduce MJX_W_S=reduce")
declare -A FILES=([main]=main [Wk]=W [Wbt]=W [Ws]=W [Wall]=W)
run() {
  cp ab/${FILES[$1]}/admm.py mjx_loco/qp/
  env ${ENVS[$1]} timeout 40 python3 experiments/warm_gap.py --batch 16384 --loops pallas --ways stream --no-trace \
    --reps 20 --out /tmp/a.json 2>&1 | grep -E "pipelined|Error" | tail -1 | sed "s/^/$1 /"
}
for r in 1 2; do for v in ${VERSIONS:-main Wk Wbt Ws Wall}; do run $v; done; echo "round $r $(( $(date +%s) - T0 )) s"; done
cp ab/main/admm.py mjx_loco/qp/
timeout 45 python3 experiments/warm_gap.py --batch 16384 --loops pallas --reps 3 --out $OUT/trace_main.json 2>&1 \
  | grep -E "trace jit_full|us  x" | head -24
echo "trace $(( $(date +%s) - T0 )) s"
if [ "${BENCH:-1}" = 1 ]; then
  for fp in reduce einsum; do
    timeout 90 python3 -m mjx_loco.bench.qp --closed-chain --single-stance --batches 16384 --reps 5 --pallas-warps none \
      --factor-products $fp --out $OUT/bqp_$fp 2>&1 | grep -E "^\| 16384|OSQP C" | sed "s/^/$fp /"
    echo "bench $fp $(( $(date +%s) - T0 )) s"
  done
fi
rm -f $OUT/*/*.partial*
