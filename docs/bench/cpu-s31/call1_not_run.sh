#!/usr/bin/env bash
# session 31, call 1: old (72ff269) / P (P_pad_rows.patch) / V (P + the factor's products by env:
# MJX_MM_{CHOL,K,BT,S} = highest|x3|reduce) / XLA command-buffer flags on old; bench.qp on P, and
# on the fastest V variant if it beats P; a trace of it.
# For a short window: VERSIONS="old P A3" BENCH=0 bash call1_not_run.sh (~110 s: the A/B rounds only).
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
  for v in ${VERSIONS:-old P S3 A3 CR CBoff CBon}; do run $v; done
  echo "round $r done $(( $(date +%s) - T0 )) s"
done
if [ "${BENCH:-1}" = 1 ]; then
BEST=$(python3 - <<'PY'
import re, collections
t = collections.defaultdict(list)
for l in open('/tmp/ab.txt'):
    m = re.match(r'(\w+) pallas\s+bench_pipelined\s+([\d.]+) ms', l)
    if m: t[m[1]].append(float(m[2]))
avg = {k: sum(v)/len(v) for k, v in t.items()}
print(' '.join(f'{k}={v:.3f}' for k, v in sorted(avg.items(), key=lambda kv: kv[1])), flush=True, file=open('/dev/stderr','w'))
c = {k: v for k, v in avg.items() if k in ('S3', 'A3', 'CR')}
b = min(c, key=c.get) if c else ''
print(b if b and 'P' in avg and c[b] < avg['P'] - 0.03 else '')
PY
)
echo "best V variant beating P: '$BEST'"
cp ab/P/fused.py ab/P/admm.py mjx_loco/qp/
timeout 90 python3 -m mjx_loco.bench.qp --closed-chain --single-stance --batches 16384 --reps 5 --pallas-warps none \
  --out $OUT/bqp_P 2>&1 | grep -E "^\||OSQP" | tail -9
echo "bench P done $(( $(date +%s) - T0 )) s"
if [ -n "$BEST" ]; then
  cp ab/V/fused.py ab/V/admm.py mjx_loco/qp/
  env ${ENVS[$BEST]} timeout 90 python3 -m mjx_loco.bench.qp --closed-chain --single-stance --batches 16384 --reps 3 \
    --pallas-warps none --out /tmp/bqp_V 2>&1 | grep -E "^\||OSQP" | tail -9 | sed "s/^/$BEST /"
  echo "bench $BEST done $(( $(date +%s) - T0 )) s"
  env ${ENVS[$BEST]} timeout 45 python3 experiments/warm_gap.py --batch 16384 --loops pallas --reps 3 \
    --out /tmp/tr.json 2>&1 | grep -E "trace jit_full|us  x" | head -20 | sed "s/^/$BEST /"
  echo "trace done $(( $(date +%s) - T0 )) s"
fi
fi
cp ab/old/fused.py ab/old/admm.py mjx_loco/qp/
rm -f $OUT/*.partial* $OUT/*/*.partial*
ls -R $OUT | head
