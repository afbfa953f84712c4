import pathlib
import sys, jax.numpy as jnp
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[3] / "experiments"))
from mjx_loco.qp import admm
mode = sys.argv[1]
if mode == "schur":
    orig = admm._eliminate
    def elim(F, k, m, beq, products="einsum"):
        F2, ex, bad = orig(F, k, m, beq, products)
        Sii = F.S[..., :m, :m][..., k:, k:]
        S2 = Sii - jnp.einsum("bki,bkj->bij", ex.T1, ex.T1)
        return F2.replace(S=S2), ex, bad
    admm._eliminate = elim
import eq_elim
eq_elim.main(sys.argv[2:])
