#!/usr/bin/env bash
# session 31, call 1: old (72ff269) / P (P_pad_rows.patch) / V (P + the factor's products by env:
# MJX_MM_{CHOL,K,BT,S} = highest|x3|reduce) / XLA command-buffer flags on old; bench.qp on P, and
# on the fastest V variant if it beats P; a trace of it.
source experiments/gpu_setup.sh || exit 1
nvidia-smi --query-gpu=name,driver_version,clocks.sm --format=csv,noheader
T0=$(date +%s); rm -f /tmp/ab.txt
CBON="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL --xla_gpu_graph_min_graph_size=1"
declare -A ENVS=([old]="X=1" [P]="X=1" [S3]="MJX_MM_S=x3" [A3]="MJX_MM_S=x3 MJX_MM_BT=x3 MJX_MM_K=x3 MJX_MM_CHOL=x3"
  [CR]="MJX_MM_CHOL=reduce" [CBoff]="XLA_FLAGS=--xla_gpu_enable_command_buffer=" [CBon]="X=1")
declare -A FILES=([old]=old [P]=P [S3]=V [A3]=V [CR]=V [CBoff]=old [CBon]=old)
run() {
  local name=$1
  cp ab/${FILES[$name]}/fused.py ab/${FILES[$name]}/admm.py mjx_loco/qp/
  if [ $name = CBon ]; then export XLA_FLAGS="$CBON"; fi
  env ${ENVS[$name]} timeout 60 python3 experiments/warm_gap.py --batch 16384 --loops pallas --ways stream --no-trace --reps 20 \
    --out /tmp/ab.json 2>&1 | grep -E "pipelined|Error|error" | tail -2 | sed "s/^/$name /" | tee -a /tmp/ab.txt
  unset XLA_FLAGS
}
for r in 1 2; do
  for v in old P A3; do run $v; done
  echo "round $r done $(( $(date +%s) - T0 )) s"
done
cp ab/old/fused.py ab/old/admm.py mjx_loco/qp/
rm -f $OUT/*.partial* $OUT/*/*.partial*
ls -R $OUT | head
