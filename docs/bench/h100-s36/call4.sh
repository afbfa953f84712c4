#!/usr/bin/env bash
# Session 36, call 4 (carry [".whl"]; ~400-550 s on a fresh H100). (Calls 2 and 3 were a trace and
# an HLO dump of call 1's pad_a_rows=false.)
# (1) warm_gap --variants in one process, two alternated rounds (streamed ms per 16384 QPs):
#     committed | pad_a_rows=false (call 1's winner) | + factor_sqrt_rho | + factor_leaf=10 |
#     + factor_gemms=pallas_x3 (session 34's K kernel, now on the unpadded Ā);
# (2) the fastest by the alternated mean is picked by the script;
# (3) bench.qp at 16384 on the committed setting and on the pick (experiments/env_variant.py --bench qp);
# (4) bench.env at 4096 envs, committed then the pick;
# (5) a trace of the pick; then factor_leaf=20 (19-row leaves: a large unrolled XLA graph, so
#     last and on its own, against the pick).
source experiments/gpu_setup.sh || exit 1
nvidia-smi --query-gpu=name,driver_version,clocks.sm --format=csv,noheader
T0=$(date +%s)
el() { echo $(( $(date +%s) - T0 )); }
P=pad_a_rows=false
V=pad_a_rows=true,$P,$P+factor_sqrt_rho=true,$P+factor_leaf=10,$P+factor_gemms=pallas_x3
timeout 240 python3 experiments/warm_gap.py --batch 16384 --loops pallas --variants $V --ways stream --no-trace \
  --reps 20 --alternate 2 --out $OUT/wg_ab.json 2>&1 | grep -E "pipelined|alternate|Error|error" | tail -16
echo "A/B $(el) s"
BEST=$(python3 - <<'PY'
import json, os, sys
d = json.load(open(os.environ["OUT"] + "/wg_ab.json"))
alt = d.get("alternate") or {}
means = {k: sum(v) / len(v) for k, v in alt.items() if v}
for k, v in sorted(means.items(), key=lambda kv: kv[1]):
    print(f"mean {k:56s} {v * 1e3:.3f} ms", file=sys.stderr)
best = min(means, key=means.get) if means else "pallas/pad_a_rows=false"
print(best.split("/", 1)[1])
PY
)
echo "BEST=$BEST"
BQ="--closed-chain --single-stance --batches 16384 --reps 5 --pallas-warps none"
timeout 90 python3 experiments/env_variant.py --bench qp -- $BQ --out $OUT/bqp_old 2>&1 | grep -E "^\| 16384 \| (cold|loopk) |OSQP C|Error" | sed "s/^/old /"
echo "bench old $(el) s"
timeout 90 python3 experiments/env_variant.py --bench qp --variant "$BEST" -- $BQ --out $OUT/bqp_new 2>&1 | grep -E "env_variant|^\| 16384 \| (cold|loopk) |OSQP C|Error" | sed "s/^/new /"
echo "bench new $(el) s"
if [ "$(el)" -lt 330 ]; then
  EA="--envs 4096 --breakdown-envs 0 --no-compare --budget-s 200"
  timeout 100 python3 experiments/env_variant.py -- $EA --out $OUT/env_old 2>&1 | grep -E "^\\| |Error" | head -8
  echo "env old $(el) s"
  timeout 100 python3 experiments/env_variant.py --variant "$BEST" -- $EA --out $OUT/env_new 2>&1 \
    | grep -E "env_variant|^\\| |Error" | head -8
  echo "env new $(el) s"
fi
if [ "$(el)" -lt 480 ]; then
  timeout 60 python3 experiments/warm_gap.py --batch 16384 --loops pallas --variants "$BEST" \
    --ways jit_full,jit_x --reps 3 --out $OUT/trace_best.json 2>&1 | grep -E "trace jit_full|us  x" | head -20
  echo "trace $(el) s"
fi
if [ "$(el)" -lt 500 ]; then
  timeout $(( 570 - $(el) )) python3 experiments/warm_gap.py --batch 16384 --loops pallas \
    --variants "$BEST,$BEST+factor_leaf=20" --ways stream --no-trace --reps 20 --alternate 2 \
    --out $OUT/wg_leaf20.json 2>&1 | grep -E "pipelined|alternate|Error|error" | tail -8
  echo "leaf20 $(el) s"
fi
rm -f $OUT/*/*.partial*
