"""max diag(S_ee) / smallest pivot of S_ee's Cholesky (two estimates) on controller, random and
dependent-row QPs: what sets fused.EQ_PIVOT_MIN (session 39)."""
import pathlib
import dataclasses, sys, numpy as np, jax, jax.numpy as jnp
np.set_printoptions(formatter={"float": lambda v: f"{v:.1e}"}, linewidth=200)
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[3] / "tests"))
from mjx_loco.qp import admm, QPSettings, solve
from test_qp_fused import _random_qps, _f32, _controller_ms
vals = []
orig = admm._eliminate
def elim(F, k, m, beq, products="einsum"):
    S = F.S[..., :m, :m][..., :k, :k]
    out = orig(F, k, m, beq, products)
    dmax = jnp.max(jnp.abs(jnp.diagonal(S, axis1=-2, axis2=-1)), axis=-1)
    # _eliminate's X_e before its pivot check zeroes it: (max |X_e|², max diag X_e²) times max diag S_ee
    Xe = admm.chol_inv_blocked(S, 8, shift=jnp.finfo(S.dtype).eps * dmax, products=products)
    jax.debug.callback(lambda v: vals.append(np.asarray(v)), (dmax * jnp.max(Xe * Xe, axis=(-2, -1)), dmax * jnp.max(jnp.diagonal(Xe, axis1=-2, axis2=-1)**2, axis=-1)))
    return out
admm._eliminate = elim
from mjx_loco.qp import controller_qps
from mjx_loco.control.tsid import TSIDConfig, controller_qp_settings
b = controller_qps.controller_batch(64, seed=5, closed_chain=True, stance_mix=("single_left","single_right"), cfg=TSIDConfig(single_stance=True))
arrs = _f32(b.arrays)
solve(*arrs, QPSettings.warm(20, eq_rows=14)); print("controller cold-scaled", [np.sort(v)[[0, 32, -1]] for v in vals[-1]])
P, q, A, l, u = (np.array(a) for a in _random_qps(np.random.default_rng(0), 6, 20, 30))
solve(*_f32((P, q, A, l, u)), QPSettings.warm(20, eq_rows=5)); print("random", vals[-1])
A[2, 1], l[2, 1], u[2, 1] = A[2, 0], l[2, 0], u[2, 0]
A[3, 1] = A[3, 0] * 1.0001; l[3,1]=u[3,1]=l[3,0]*1.0001
solve(*_f32((P, q, A, l, u)), QPSettings.warm(20, eq_rows=5)); print("dup", vals[-1])
