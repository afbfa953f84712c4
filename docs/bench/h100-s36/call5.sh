#!/usr/bin/env bash
# Session 36, call 5 (carry [".whl"]; ~200-400 s): the controller now has pad_a_rows=False.
# (1) warm_gap: committed against lazy_k0=true (K0 = P̄ + Āᵀdiag(ρ)Ā never written), three rounds;
# (2) a trace of lazy_k0 (does XLA fuse the sum into its readers?);
# (3) if lazy_k0 is faster by the alternated mean: bench.qp and bench.env on both.
source experiments/gpu_setup.sh || exit 1
nvidia-smi --query-gpu=name,driver_version,clocks.sm --format=csv,noheader
T0=$(date +%s)
el() { echo $(( $(date +%s) - T0 )); }
timeout 200 python3 experiments/warm_gap.py --batch 16384 --loops pallas --variants lazy_k0=false,lazy_k0=true \
  --ways stream --no-trace --reps 20 --alternate 3 --out $OUT/wg_ab.json 2>&1 | grep -E "pipelined|alternate|Error|error" | tail -10
echo "A/B $(el) s"
timeout 90 python3 experiments/warm_gap.py --batch 16384 --loops pallas --variants lazy_k0=true \
  --ways jit_full,jit_x --reps 3 --out $OUT/trace_lazy.json 2>&1 | grep -E "trace jit_full|us  x" | head -16
echo "trace $(el) s"
WIN=$(python3 - <<'PY'
import json, os
d = json.load(open(os.environ["OUT"] + "/wg_ab.json"))
m = {k: sum(v) / len(v) for k, v in (d.get("alternate") or {}).items() if v}
print(int(bool(m) and m.get("pallas/lazy_k0=true", 9) < m.get("pallas/lazy_k0=false", 0)))
PY
)
echo "lazy wins: $WIN"
if [ "$WIN" = 1 ]; then
  BQ="--closed-chain --single-stance --batches 4096,8192,16384 --reps 5 --pallas-warps none"
  for v in lazy_k0=false lazy_k0=true; do
    timeout 120 python3 experiments/env_variant.py --bench qp --variant $v -- $BQ --out $OUT/bqp_$v 2>&1 \
      | grep -E "^\| [0-9]+ \| (cold|loopk) |OSQP C|Error" | sed "s/^/$v /"
    echo "bench $v $(el) s"
  done
  EA="--envs 4096 --breakdown-envs 0 --no-compare --budget-s 200"
  for v in lazy_k0=false lazy_k0=true; do
    timeout 100 python3 experiments/env_variant.py --variant $v -- $EA --out $OUT/env_$v 2>&1 | grep -E "^\\| |Error" | head -4
    echo "env $v $(el) s"
  done
fi
rm -f $OUT/*/*.partial*
