#!/usr/bin/env bash
# session 32, call 3 (cut off: the machine was taken back before it printed anything): P against
# chol_inv_blocked's products as XLA reduce fusions (CR, V_products_by_env.patch on P) and XLA's
# command buffers on / off, alternated. Needs ab/old, ab/P, ab/V as docs/bench/cpu-s31/call1_not_run.sh.
source experiments/gpu_setup.sh >/dev/null 2>&1
CBON="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL --xla_gpu_graph_min_graph_size=1"
r() {
  cp ab/$2/fused.py ab/$2/admm.py mjx_loco/qp/
  env $3 timeout 40 python3 experiments/warm_gap.py --batch 16384 --loops pallas --ways stream --no-trace --reps 20 \
    --out /tmp/a.json 2>&1 | grep -E "pipelined|Error" | tail -1 | sed "s/^/$1 /"
}
nvidia-smi --query-gpu=name,clocks.sm --format=csv,noheader
for i in $(seq ${ROUNDS:-2}); do
  r P P X=1; r CR V MJX_MM_CHOL=reduce; r CBon P "XLA_FLAGS=$CBON"; r CBoff P XLA_FLAGS=--xla_gpu_enable_command_buffer=
done
cp ab/old/fused.py ab/old/admm.py mjx_loco/qp/
