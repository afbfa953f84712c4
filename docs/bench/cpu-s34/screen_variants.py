"""Offline ptxas counts (no GPU) of kern_scratch.py's kernels, session 34.

    python docs/bench/cpu-s34/screen_variants.py /tmp/tvenv/bin/python OUTDIR

Writes OUTDIR/triton_offline.json (as experiments/triton_offline.py), rows <kernel>_<form>_<prec>_w<warps>.
"""
import json
import pathlib
import sys

here = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(here.parents[2]))
sys.path.insert(0, str(here))
import experiments.triton_offline as to  # noqa: E402
import kern_scratch as kern  # noqa: E402

triton_py, out = sys.argv[1], pathlib.Path(sys.argv[2])
B, n, m, M = 256, 38, 42, 64
specs = {}
for prec in ("ieee", "x3"):
    specs[f"k_{prec}"] = (lambda P, A, r, prec=prec: kern.k_call(P, A, r, 1e-6, 1e6, prec=prec, interpret=False),
                          [(B, n, n), (B, M, n), (B, m)], 4, (f"k_{prec}",))
    for form in ("B", "C"):
        specs[f"gram{form}_{prec}"] = (lambda L, A, form=form, prec=prec: kern.gram_call(L, A, form=form, prec=prec,
                                                                                         interpret=False),
                                       [(B, n, 64), (B, M, n)], 4, (f"gram{form}_{prec}",))
out.mkdir(parents=True, exist_ok=True)
rows = to._offline(specs, out, 600, triton_py, [2, 4, 8])
(out / "triton_offline.json").write_text(json.dumps(rows, indent=1))
