"""Screen (CPU or GPU): the controller's QPs with their equality rows eliminated, x = x_p + Z w.

Why: on the closed-chain single-stance QPs (n 38, m 42), 14 rows are equalities (floating-base
dynamics, stance contact, loop closure) of full row rank. Eliminating them leaves a QP in w
(n − 14 = 24 variables) with only the 28 inequality rows: the factor's products shrink to
~(24/38)³ of their flops, and S fits a 32 × 32 tile instead of 64 × 64 in the loop kernel. This
script asks the first question before any kernel work: at the controller's warm setting (same
iterations, same ρ, same warm-start protocol as `mjx_loco.bench.qp`), is the reduced solve as
accurate as the full one, against OSQP at 1e-9 on the full QPs?

The reduction, in float32 like the solve: A_eqᵀ = [Q1 Z] [R1; 0] (complete QR), x_p = Q1 R1⁻ᵀ b
(the minimum-norm point of A_eq x = b), P_w = Zᵀ P Z, q_w = Zᵀ (P x_p + q), A_w = A_in Z, and the
bounds shifted by A_in x_p. The warm start maps x by w = Zᵀ (x − x_p); z and y of the inequality
rows keep their meaning. Not built here: the equality rows' duals (a least-squares solve with R1),
a rank-revealing factor for rank-deficient equality rows, and the speed (QR per QP).

    python experiments/eq_elim.py --pool 256 --iters 10,15,25 --out /tmp/eq_elim.json
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time

import numpy as np


def reduce_qps(P, q, A, l, u, eq):
    """(P_w, q_w, A_w, l_w, u_w, Z, x_p, r_ratio) for a float32 batch; eq: static (m,) bool mask."""
    import jax.numpy as jnp
    from jax.scipy.linalg import solve_triangular

    k = int(eq.sum())
    Ae, b = A[:, eq, :], l[:, eq]
    Q, R = jnp.linalg.qr(jnp.swapaxes(Ae, -1, -2), mode="complete")          # (B,n,n), (B,n,k)
    Q1, Z, R1 = Q[..., :k], Q[..., k:], R[..., :k, :]
    t = solve_triangular(R1, b[..., None], trans="T", lower=False)[..., 0]  # R1ᵀ t = b
    xp = jnp.einsum("bij,bj->bi", Q1, t)
    Ai, li, ui = A[:, ~eq, :], l[:, ~eq], u[:, ~eq]
    Pw = jnp.einsum("bki,bkl,blj->bij", Z, P, Z)
    qw = jnp.einsum("bki,bk->bi", Z, jnp.einsum("bij,bj->bi", P, xp) + q)
    Aw = jnp.einsum("bik,bkj->bij", Ai, Z)
    s = jnp.einsum("bij,bj->bi", Ai, xp)
    d = jnp.abs(jnp.diagonal(R1, axis1=-2, axis2=-1))
    return Pw, qw, Aw, li - s, ui - s, Z, xp, d.min(-1) / d.max(-1)


def reduce_prescaled(P, q, A, l, u, eq, ruiz_iters, start=None):
    """reduce_qps in the full QP's Ruiz coordinates: x = D x̄, P̄ = cDPD, q̄ = cDq, Ā = EAD, and
    the bounds scaled by E. The reduced QP in w is that of c·f(x) (same minimiser); the returned
    Z and x_p map w back to raw x (x = D (x̄_p + Z̄ w)), so callers use them as reduce_qps's."""
    import jax.numpy as jnp
    from mjx_loco.qp.admm import _ruiz

    Pb, qb, Ab, D, E, c = _ruiz(P, q, A, ruiz_iters, start=start)
    Pw, qw, Aw, lw, uw, Z, xp, ratio = reduce_qps(Pb, qb, Ab, l * E, u * E, eq)
    return Pw, qw, Aw, lw, uw, D[..., None] * Z, D * xp, ratio, (D, E, c)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--pool", type=int, default=256)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--iters", default="10,15,25", help="warm iteration counts, comma-separated")
    p.add_argument("--reduce64", action="store_true",
                   help="build the reduced QPs in float64 (then cast to float32 for the solve): "
                        "separates the reduction's rounding from the ADMM's behaviour")
    p.add_argument("--prescale", type=int, default=0,
                   help="eliminate in the full QP's Ruiz-scaled coordinates (this many Ruiz steps from "
                        "the identity, admm._ruiz): Z is then orthonormal in scaled units, not in raw "
                        "accelerations and forces (session 38's question)")
    p.add_argument("--prescale-warm", action="store_true",
                   help="with --prescale N: the current QP's scaling is one Ruiz step from the previous "
                        "QP's N-step scaling (the controller's warm_scaling protocol), not N from the identity")
    p.add_argument("--inner-scaling", choices=("default", "off"), default="default",
                   help="off: the reduced solves run with scaling=0 (the prescale is their only scaling)")
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    try:
        iters = [int(s) for s in a.iters.split(",")]
    except ValueError:
        sys.exit(f"--iters {a.iters!r}: must be comma-separated integers >= 1, e.g. 10,25,50")
    if a.pool < 1 or any(k < 1 for k in iters):
        sys.exit(f"--pool {a.pool} / --iters {a.iters}: must be >= 1")

    import jax
    import jax.numpy as jnp

    if a.reduce64:
        jax.config.update("jax_enable_x64", True)
    from mjx_loco.bench.qp import _stats, make_pool, perturb
    from mjx_loco.control.tsid import TSIDConfig, controller_qp_settings
    from mjx_loco.qp import QPSettings, QPWarmStart, solve
    from mjx_loco.qp import reference as ref

    t0 = time.perf_counter()
    pool, desc = make_pool("controller", a.pool, a.seed, closed_chain=True, single_stance=True)
    prev = perturb(pool, 0.01, a.seed + 1)
    l64, u64 = pool.l, pool.u
    eq_all = np.isclose(l64, u64) & np.isfinite(l64)
    eq = eq_all[0]
    if not (eq_all == eq).all():
        sys.exit("the equality rows differ between QPs; this screen needs one row layout")
    print(f"{a.pool} QPs ({desc}), n {pool.q.shape[1]}, m {pool.l.shape[1]}, {int(eq.sum())} equality rows, "
          f"built in {time.perf_counter() - t0:.1f} s", flush=True)
    r_ref = ref.osqp_solve(*pool.arrays, eps=1e-9)
    keep = np.flatnonzero(r_ref.solved)
    f32 = lambda arrs: tuple(jnp.asarray(x, jnp.float32) for x in arrs)  # noqa: E731
    cur, old = f32(pool.arrays), f32(prev.arrays)
    rho = TSIDConfig().qp_rho
    out = dict(reduce64=a.reduce64, pool=a.pool, n=int(pool.q.shape[1]), m=int(pool.l.shape[1]), n_eq=int(eq.sum()),
               jax=jax.__version__, device=str(jax.devices()[0]), rows={})

    with jax.default_matmul_precision("highest"):
        if a.reduce64:
            f64 = lambda arrs: tuple(jnp.asarray(x, jnp.float64) for x in arrs)  # noqa: E731
            red_cur, red_old = (f32(reduce_qps(*f64(b.arrays), eq)) for b in (pool, prev))
        elif a.prescale:
            red_old = reduce_prescaled(*old, eq, a.prescale)
            start = red_old[8] if a.prescale_warm else None
            red_cur = reduce_prescaled(*cur, eq, 1 if a.prescale_warm else a.prescale, start=start)
        else:
            red_cur, red_old = reduce_qps(*cur, eq), reduce_qps(*old, eq)
        out["r1_diag_ratio_min"] = float(np.min(np.asarray(red_cur[7])))
        # the reduction alone is exact up to float32: its minimiser, mapped back, vs OSQP on the full QP
        for form, (qc, qo) in {"full": (cur, old), "reduced": (red_cur[:5], red_old[:5])}.items():
            Z, xp = red_cur[5], red_cur[6]
            back = (lambda w: np.asarray(xp + jnp.einsum("bij,bj->bi", Z, w))) if form == "reduced" \
                else (lambda x: np.asarray(x))
            inner = dict(scaling=0, warm_scaling=False) if (form == "reduced" and a.inner_scaling == "off") else {}
            cold = solve(*qc, dataclasses.replace(QPSettings(), **inner).validate())
            out["rows"][f"{form}/cold"] = _stats(back(cold.x)[keep], r_ref.x[keep], np.asarray(cold.flags)[keep])
            prev_sol = solve(*qo, dataclasses.replace(QPSettings(), **inner).validate())      # the previous ms: cold solution of the perturbed QP
            wx = prev_sol.x
            if form == "reduced":   # w = Zᵀ(x − x_p) with the current Z, x_p (x from the previous basis)
                x_prev = red_old[6] + jnp.einsum("bij,bj->bi", red_old[5], prev_sol.x)
                # least squares (ZᵀZ) w = Zᵀ (x − x_p): Zᵀ (x − x_p) when Z is orthonormal, and
                # the right map when --prescale makes Z = D Z̄
                ZtZ = jnp.einsum("bki,bkj->bij", Z, Z)
                wx = jnp.linalg.solve(ZtZ, jnp.einsum("bji,bj->bi", Z, x_prev - xp)[..., None])[..., 0]
            warm = QPWarmStart(x=wx, z=prev_sol.z, y=prev_sol.y, rho=jnp.full_like(prev_sol.rho, rho),
                               scale_d=prev_sol.scale_d, scale_e=prev_sol.scale_e, scale_c=prev_sol.scale_c)
            for k in iters:
                st = dataclasses.replace(controller_qp_settings(), iters=k, **inner).validate()
                sol = solve(*qc, st, warm=warm)
                r = _stats(back(sol.x)[keep], r_ref.x[keep], np.asarray(sol.flags)[keep])
                if form == "full":
                    r["prim_res_median"] = float(np.median(np.asarray(sol.prim_res)))
                    r["prim_res_p90"] = float(np.quantile(np.asarray(sol.prim_res), 0.9))
                    r["dual_res_median"] = float(np.median(np.asarray(sol.dual_res)))
                out["rows"][f"{form}/warm{k}"] = r
        # QPSettings.eq_rows (the solver's own elimination, session 38): the full QPs, the full
        # warm start (the previous ms's cold solution), the controller's settings plus eq_rows
        prev_sol = solve(*old, QPSettings())
        warm = QPWarmStart(x=prev_sol.x, z=prev_sol.z, y=prev_sol.y, rho=jnp.full_like(prev_sol.rho, rho),
                           scale_d=prev_sol.scale_d, scale_e=prev_sol.scale_e, scale_c=prev_sol.scale_c)
        for k in iters:
            st = dataclasses.replace(controller_qp_settings(), iters=k, eq_rows=int(eq.sum())).validate()
            sol = solve(*cur, st, warm=warm)
            r = _stats(np.asarray(sol.x)[keep], r_ref.x[keep], np.asarray(sol.flags)[keep])
            r["prim_res_median"] = float(np.median(np.asarray(sol.prim_res)))
            r["prim_res_p90"] = float(np.quantile(np.asarray(sol.prim_res), 0.9))
            r["dual_res_median"] = float(np.median(np.asarray(sol.dual_res)))
            out["rows"][f"eq_rows/warm{k}"] = r
    print(f"min over QPs of min|diag R1| / max|diag R1|: {out['r1_diag_ratio_min']:.2e}")
    print("| form / setting | err median | err p99 | err max | non-finite | not converged | prim_res median / p90 "
          "| dual_res median |")
    print("|---|---|---|---|---|---|---|---|")
    fmt = lambda r, f: f"{r[f]:.1e}" if f in r else "-"     # noqa: E731
    for key, r in out["rows"].items():
        print(f"| {key} | {r['err_median']:.1e} | {r['err_p99']:.1e} | {r['err_max']:.1e} | {r['nonfinite']} | "
              f"{r['flag_counts']['not_converged']} | {fmt(r, 'prim_res_median')} / {fmt(r, 'prim_res_p90')} | "
              f"{fmt(r, 'dual_res_median')} |")
    if a.out:
        with open(a.out, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
