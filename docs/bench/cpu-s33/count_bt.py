"""Offline ptxas counts (no GPU) of kernel B with L⁻¹Āᵀ folded in (Bt_in_kernel_B.patch), session 33.

    git show HEAD:mjx_loco/qp/fused.py > /tmp/fused_bt.py && patch /tmp/fused_bt.py docs/bench/cpu-s33/Bt_in_kernel_B.patch
    [BT_T=1] python docs/bench/cpu-s33/count_bt.py /tmp/fused_bt.py /tmp/tvenv/bin/python OUTDIR

BT_T=1: the kernel takes Āᵀ (n, M) and has no transposed dot operand; else Ā (M, n).
"""
import importlib.util
import json
import os
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[3]))
import experiments.triton_offline as to  # noqa: E402

src, triton_py, out = sys.argv[1:4]
spec = importlib.util.spec_from_file_location("fused_bt", src)
fb = importlib.util.module_from_spec(spec)
spec.loader.exec_module(fb)
B, n, h = 256, 38, 19
a_shape = (B, n, 64) if os.environ.get("BT_T") == "1" else (B, 64, n)
specs = {"chol_top_b_bt": (lambda X11, L21, X22, d, A: fb.chol_top_assemble_bt(X11, L21, X22, d, A, 64, interpret=False),
                           [(B, h, h), (B, n - h, h), (B, n - h, n - h), (B, n), a_shape], 4, ("chol_top_b_bt",))}
pathlib.Path(out).mkdir(parents=True, exist_ok=True)
rows = to._offline(specs, pathlib.Path(out), 600, triton_py, [2, 4, 8])
(pathlib.Path(out) / "triton_offline.json").write_text(json.dumps(rows, indent=1))
