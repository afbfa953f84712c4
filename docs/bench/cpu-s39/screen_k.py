import dataclasses, sys, numpy as np, jax
np.set_printoptions(formatter={"float": lambda v: f"{v:.1e}"}, linewidth=200)
from mjx_loco.qp import solve, QPSettings, QPWarmStart, controller_qps
from mjx_loco.qp import reference as ref
from mjx_loco.control.tsid import controller_qp_settings, TSIDConfig
B = int(sys.argv[1]); single = sys.argv[2] == "single"
kw = dict(stance_mix=("single_left","single_right"), cfg=TSIDConfig(single_stance=True)) if single else {}
arrs = tuple(np.asarray(a, np.float32) for a in controller_qps.controller_batch(B, seed=7, closed_chain=True, **kw).arrays)
sol = solve(*arrs, QPSettings.warm(200))
warm = QPWarmStart(x=sol.x, z=sol.z, y=sol.y, rho=sol.rho, scale_d=sol.scale_d, scale_e=sol.scale_e, scale_c=sol.scale_c)
q = arrs[1] * (1 + 0.01 * np.random.default_rng(2).normal(size=arrs[1].shape)).astype(np.float32)
arrs = (arrs[0], q) + arrs[2:]
r = ref.osqp_solve(*(np.asarray(a, np.float64) for a in arrs), eps=1e-9)
st = dataclasses.replace(controller_qp_settings(), scale="pallas", residuals="pallas", loop="pallas",
                         triangular="blocked_chol", factor_top="pallas").validate()
A, l = arrs[2].astype(np.float64), arrs[3].astype(np.float64)
for name, s in [("full-kernel", st), ("eq-kernel", dataclasses.replace(st, eq_rows=14).validate()),
                ("eq-xla", dataclasses.replace(st, eq_rows=14, loop="xla").validate())]:
    x = np.asarray(solve(*arrs, s, warm=warm).x)
    e = np.abs(x - r.x).max(-1) / np.maximum(1, np.abs(r.x).max(-1))
    eqr = np.abs(np.einsum("bij,bj->bi", A[:, :14], x) - l[:, :14]).max(-1)
    print(name, "err median %.2e p90 %.2e max %.2e" % (np.median(e), np.quantile(e, .9), e.max()), "eqres median %.1e max %.1e" % (np.median(eqr), eqr.max()))
