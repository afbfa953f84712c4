import pathlib
import dataclasses, sys, numpy as np, jax
np.set_printoptions(formatter={"float": lambda v: f"{v:.1e}"}, linewidth=200)
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[3] / "tests"))
from test_qp_fused import _controller_ms
from mjx_loco.qp import solve
from mjx_loco.control.tsid import controller_qp_settings
arrs, warm = _controller_ms(4)
st = dataclasses.replace(controller_qp_settings(), scale="pallas", residuals="pallas", loop="pallas",
                         triangular="blocked_chol", factor_top="pallas").validate()
for it in (1, 5, 20):
    for ke in (0, 14):
        s = dataclasses.replace(st, iters=it, prox_every=0 if it < 25 else st.prox_every, eq_rows=ke).validate()
        a = solve(*arrs, s, warm=warm); b = solve(*arrs, dataclasses.replace(s, loop="xla").validate(), warm=warm)
        print(it, ke, "dx", np.abs(np.asarray(a.x) - np.asarray(b.x)).max(-1), "|x|", np.abs(np.asarray(b.x)).max(-1))
print("vs f64")
for it in (1, 20):
    s = dataclasses.replace(st, iters=it, prox_every=0, eq_rows=14).validate()
    a = solve(*arrs, s, warm=warm); b = solve(*arrs, dataclasses.replace(s, loop="xla").validate(), warm=warm)
    with jax.enable_x64(True):
        s64 = dataclasses.replace(s, loop="xla", scale="xla", residuals="xla", factor_top="xla").validate()
        w64 = jax.tree.map(lambda v: np.asarray(v, np.float64), warm)
        c = solve(*(np.asarray(v, np.float64) for v in arrs), s64, warm=w64)
        x64 = np.asarray(c.x)
    print(it, "kernel-f64", np.abs(np.asarray(a.x) - x64).max(-1), "xla-f64", np.abs(np.asarray(b.x) - x64).max(-1))
