#!/usr/bin/env bash
# session 30, call 2: old (72ff269) against P (scale kernel writes Ā with zero rows to M: L⁻¹Āᵀ, S come out padded) and P2 (P + a second, unpadded Ā for the K gemm); trace of P; bench.qp on P
# Not run in session 30 (no device time left). P and P2 were untracked ab/ copies: P = P_pad_rows.patch applied on 72ff269;
# P2 = P with the scale kernel writing a second, unpadded Ā for the K gemm (not kept).
source experiments/gpu_setup.sh || exit 1
nvidia-smi --query-gpu=name,driver_version,clocks.sm --format=csv,noheader
T0=$(date +%s)
for v in old P P2 old P P2 old P P2; do
  cp ab/$v/fused.py ab/$v/admm.py mjx_loco/qp/
  python3 experiments/warm_gap.py --batch 16384 --loops pallas --ways stream --no-trace --reps 20 \
    --out $OUT/ab.json 2>&1 | grep pipelined | sed "s/^/$v /"
done
rm -f $OUT/ab.json
echo "ab done $(( $(date +%s) - T0 )) s"
cp ab/P/fused.py ab/P/admm.py mjx_loco/qp/
timeout 40 python3 experiments/warm_gap.py --batch 16384 --loops pallas --passes pallas --reps 5 \
  --out $OUT/c2_warm_gap_P.json 2>&1 | grep -E "pipelined|trace|us  x" | head -24
echo "trace done $(( $(date +%s) - T0 )) s"
timeout 70 python3 -m mjx_loco.bench.qp --closed-chain --single-stance --batches 16384 --reps 5 --pallas-warps none \
  --out $OUT/bqp_P 2>&1 | grep -E "^\||OSQP" | tail -8
echo "bench done $(( $(date +%s) - T0 )) s"
rm -f $OUT/*.partial* $OUT/*/*.partial*
ls -R $OUT | head -30
