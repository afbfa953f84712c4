import pathlib
import dataclasses, sys, numpy as np, jax
np.set_printoptions(formatter={"float": lambda v: f"{v:.1e}"}, linewidth=200)
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[3] / "tests"))
from test_qp_fused import _controller_ms
from mjx_loco.qp import solve
from mjx_loco.qp import reference as ref
from mjx_loco.control.tsid import controller_qp_settings
arrs, warm = _controller_ms(8)
st = dataclasses.replace(controller_qp_settings(), scale="pallas", residuals="pallas", loop="pallas",
                         triangular="blocked_chol", factor_top="pallas").validate()
r = ref.osqp_solve(*(np.asarray(a, np.float64) for a in arrs), eps=1e-9)
def err(s):
    x = np.asarray(s.x); return np.abs(x - r.x).max(-1) / np.maximum(1, np.abs(r.x).max(-1))
rows = {}
for name, s in [("k0", st), ("k14", dataclasses.replace(st, eq_rows=14).validate()),
                ("x14", dataclasses.replace(st, eq_rows=14, loop="xla").validate()),
                ("x0", dataclasses.replace(st, loop="xla").validate())]:
    sol = solve(*arrs, s, warm=warm); rows[name] = sol
    print(name, "err", err(sol), "prim", np.asarray(sol.prim_res),
          "dual", np.asarray(sol.dual_res), "flags", np.asarray(sol.flags))
a, b = rows["k14"], rows["x14"]
print("k14 vs x14 x", np.abs(np.asarray(a.x) - np.asarray(b.x)).max(-1))
print("k14 vs x14 y", np.abs(np.asarray(a.y) - np.asarray(b.y)).max(-1))
A = np.asarray(arrs[2]); l = np.asarray(arrs[3])
print("eq residual k14", np.abs(np.einsum("bij,bj->bi", A[:, :14], np.asarray(a.x)) - l[:, :14]).max(-1))
print("eq residual k0", np.abs(np.einsum("bij,bj->bi", A[:, :14], np.asarray(rows['k0'].x)) - l[:, :14]).max(-1))
for nm in ("x14", "x0"):
    print("eq residual", nm, np.abs(np.einsum("bij,bj->bi", A[:, :14], np.asarray(rows[nm].x)) - l[:, :14]).max(-1))
print("scale of eq rows |A|max, |l|max", np.abs(A[:, :14]).max((1, 2)), np.abs(l[:, :14]).max(-1))
