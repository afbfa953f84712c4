#!/usr/bin/env bash
# For session 37's first call (carry [".whl"]; ~150-250 s): QPSettings.gram_warps, untimed so far.
# ptxas (session 36, sm_90a, the controller's 3xTF32 Gram kernel): 126 registers at 4 and 8 warps,
# no spills; 48 wgmma at 4 against 88 at 8. Prediction before timing: 8 warps −0.02 ± 0.04 ms
# (the same warps per SM, two warpgroups sharing each program's dots).
# (1) warm_gap: the committed setting (gram_warps=None = 4) against gram_warps=8, three rounds;
# (2) a trace of gram_warps=8; (3) if it wins, bench.qp at 16384 on both (names without '=').
source experiments/gpu_setup.sh || exit 1
nvidia-smi --query-gpu=name,driver_version,clocks.sm --format=csv,noheader
T0=$(date +%s)
el() { echo $(( $(date +%s) - T0 )); }
timeout 120 python3 experiments/warm_gap.py --batch 16384 --loops pallas --variants gram_warps=none,gram_warps=8 \
  --ways stream --no-trace --reps 20 --alternate 3 --out $OUT/wg_ab.json 2>&1 | grep -E "pipelined|alternate|Error|error" | tail -10
echo "A/B $(el) s"
timeout 80 python3 experiments/warm_gap.py --batch 16384 --loops pallas --variants gram_warps=8 \
  --ways jit_full,jit_x --reps 3 --out $OUT/trace_w8.json 2>&1 | grep -E "trace jit_full|us  x" | head -10
echo "trace $(el) s"
WIN=$(python3 - <<'PY'
import json, os
d = json.load(open(os.environ["OUT"] + "/wg_ab.json"))
m = {k: sum(v) / len(v) for k, v in (d.get("alternate") or {}).items() if v}
print(int(bool(m) and m.get("pallas/gram_warps=8", 9) < m.get("pallas/gram_warps=none", 0)))
PY
)
echo "8 warps win: $WIN"
if [ "$WIN" = 1 ]; then
  BQ="--closed-chain --single-stance --batches 16384 --reps 5 --pallas-warps none"
  for v in none 8; do
    timeout 100 python3 experiments/env_variant.py --bench qp --variant gram_warps=$v -- $BQ --out $OUT/bqp_w$v 2>&1 \
      | grep -E "^\| [0-9]+ \| (cold|loopk) |OSQP C|Error" | sed "s/^/gram_warps=$v /"
  done
fi
rm -f $OUT/*/*.partial*
