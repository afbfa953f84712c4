#!/usr/bin/env bash
# Session 35's one call (carry [".whl"]; ~450-560 s on a fresh H100). It is session 34's planned
# call (docs/bench/cpu-s34/next_call.sh) with the env check added and the traces last, because
# machines were scarce this session and a second start may not come:
# (1) warm_gap --variants: factor_gemms xla / pallas / pallas_x3, and each kernel mode with
#     factor_k_in_scale, in one process, two alternated rounds (streamed ms per 16384 QPs);
# (2) the fastest variant by the alternated mean is picked here, by the script, not by me;
# (3) bench.qp at 16384 on xla and the pick: QPs/s and the GPU's own accuracy against OSQP;
# (4) if the pick is not xla: bench.env at 4096 envs, old then the pick (experiments/env_variant.py);
# (5) a trace of the pick if time is left.
source experiments/gpu_setup.sh || exit 1
nvidia-smi --query-gpu=name,driver_version,clocks.sm --format=csv,noheader
T0=$(date +%s)
el() { echo $(( $(date +%s) - T0 )); }
V=factor_gemms=xla,factor_gemms=pallas,factor_gemms=pallas_x3
V=$V,factor_gemms=pallas+factor_k_in_scale=true,factor_gemms=pallas_x3+factor_k_in_scale=true
timeout 250 python3 experiments/warm_gap.py --batch 16384 --loops pallas --variants $V --ways stream --no-trace \
  --reps 20 --alternate 2 --out $OUT/wg_ab.json 2>&1 | grep -E "pipelined|alternate|Error|error" | tail -16
echo "A/B $(el) s"
BEST=$(python3 - <<'EOF'
import json, os
d = json.load(open(os.environ["OUT"] + "/wg_ab.json"))
alt = d.get("alternate") or {}
means = {k: sum(v) / len(v) for k, v in alt.items() if v}
for k, v in sorted(means.items(), key=lambda kv: kv[1]):
    print(f"mean {k:48s} {v * 1e3:.3f} ms", file=__import__("sys").stderr)
best = min(means, key=means.get) if means else "pallas/factor_gemms=xla"
print(best.split("/", 1)[1])
EOF
)
echo "BEST=$BEST"
G=$(echo "$BEST" | sed -n 's/.*factor_gemms=\([a-z_0-9]*\).*/\1/p')
KIS=$(echo "$BEST" | grep -q "factor_k_in_scale=true" && echo --factor-k-in-scale)
RUNS=xla; [ "$G" != xla ] && RUNS="xla $G"
for g in $RUNS; do
  [ "$g" = xla ] && k= || k=$KIS
  timeout 90 python3 -m mjx_loco.bench.qp --closed-chain --single-stance --batches 16384 --reps 5 --pallas-warps none \
    --factor-gemms $g $k --out $OUT/bqp_$g$k 2>&1 | grep -E "^\| 16384|OSQP C" | sed "s/^/$g$k /"
  echo "bench $g$k $(el) s"
done
if [ "$G" != xla ] && [ "$(el)" -lt 360 ]; then
  EA="--envs 4096 --breakdown-envs 0 --no-compare --budget-s 200"
  timeout 100 python3 experiments/env_variant.py -- $EA --out $OUT/env_old 2>&1 | grep -E "^\\| |Error" | head -12
  echo "env old $(el) s"
  timeout 100 python3 experiments/env_variant.py --variant "$BEST" -- $EA --out $OUT/env_new 2>&1 \
    | grep -E "env_variant|^\\| |Error" | head -12
  echo "env new $(el) s"
fi
if [ "$(el)" -lt 480 ]; then
  timeout $(( 560 - $(el) )) python3 experiments/warm_gap.py --batch 16384 --loops pallas --variants "$BEST" \
    --ways jit_full,jit_x --reps 3 --out $OUT/trace_best.json 2>&1 | grep -E "trace jit_full|us  x" | head -14
  echo "trace $(el) s"
fi
rm -f $OUT/*/*.partial*
