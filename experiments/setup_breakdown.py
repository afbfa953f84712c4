"""Where the warm QP solve's time goes, stage by stage, on random TSID-sized QPs (a GPU probe).

    python experiments/setup_breakdown.py [--batch 16384] [--n 50] [--m 58] [--iters 50] [--out FILE]

Why: bench.qp measured (H200, session 7) that one warm solve with 1 iteration runs at 1.38M QPs/s
and with 50 at 1.00M, so the per-solve setup is ~72 % of the controller's QP. This times the
setup's stages of `admm._solve_flat` / `admm._factor` as separate jitted programs on the same
batch: Ruiz equilibration (10 steps; also OSQP's in-place loop that admm._ruiz ran until
session 7, `ruiz_10_rewriting_loop`), forming K = P + σI + Aᵀ diag(ρ) A, the batched Cholesky,
the triangular solve for [Aᵀ, I] (L⁻¹Aᵀ and L⁻¹), S = (L⁻¹Aᵀ)ᵀ(L⁻¹Aᵀ), and the 50-iteration loop,
next to the whole warm solve at `--iters` and at 1 iteration. Separate programs pay their own
launches and HBM round trips, so the stages need not add up to the fused whole; the probe says
which stage is large, it is not a profile.

It also times the alternative for the triangular solve, `admm.tri_inv_blocked`: L⁻¹ by
recursive 2×2 blocking (X21 = -X22 L21 X11) with batched matmuls at HIGHEST precision down to
8×8 leaves, then L⁻¹Aᵀ as one matmul (QPSettings.triangular="blocked"), alone and in the whole
warm solve, with its accuracy ‖L⁻¹L − I‖∞ next to solve_triangular's. Needs only jax
(no mujoco): `PYTHONPATH=$PWD python3 experiments/setup_breakdown.py`.

Since session 8 it also times the loop alone as one Pallas kernel per QP (`admm_loop_50_kernel`,
qp/fused.py loop_call), and the whole solve at the controller's setting (one Ruiz step from the
warm start's scaling, blocked inverse) with XLA's loop and with the kernel
(`controller_setting_50_loop_{xla,pallas}`). Off the GPU the kernel is interpreted (slow).

Since session 9 it times `admm.chol_inv_blocked` (QPSettings.triangular="blocked_chol"): L⁻¹
straight from K by a recursive blocked Cholesky, so no library Cholesky runs
(`alt_chol_inv_blocked_and_LinvAt_from_K` against `cholesky` + `alt_blocked_Linv_and_LinvAt`),
in the whole warm solve and at the controller's setting (`..._blocked_chol` rows), with its
accuracy ‖L⁻¹KL⁻ᵀ − I‖∞ next to the library Cholesky + trsm's.

Sessions 11-13 also timed a factorisation kernel (`factor_kernel_wK`) and a one-kernel
factor+iterations solve (`controller_setting_*_one_kernel_wK`, `..._factor_kernel_xla_loop`);
those rows were removed with the kernels in session 14 (results kept in BENCHMARKS.md, "The
factor kernel and the one-kernel solve, timed", and docs/bench/h100-s13/; code at commit cf4c826).

Sessions 15-20 added rows for one QP per GPU thread (qp/lanes.py: `lanes_*`,
`admm_loop_*_lanes_*`, `controller_setting_*_loop_lanes_*`); they were removed with the kernels
in session 21, never timed: Triton cannot compile those kernels in practical time (BENCHMARKS.md,
"The lanes kernels do not compile"; code at commit 31ea918).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time

import numpy as np
import jax
import jax.numpy as jnp

from mjx_loco.bench.qp import _time_solve, _time_stream
from mjx_loco.qp import admm
from mjx_loco.qp.admm import chol_inv_blocked, tri_inv_blocked

HIGHEST = jax.lax.Precision.HIGHEST


def ruiz_rewriting(P, q, A, iters):
    """OSQP's equilibration loop as admm._ruiz ran it until session 7: each step rescales P, A, q
    in place (about 3 passes over P and A per step), for the side-by-side timing."""
    lim = admm._limit

    def step(_, c):
        P, q, A, D, E, cs = c
        Dt = 1.0 / jnp.sqrt(lim(jnp.maximum(jnp.max(jnp.abs(P), -2), jnp.max(jnp.abs(A), -2))))
        Et = 1.0 / jnp.sqrt(lim(jnp.max(jnp.abs(A), -1)))
        P = P * Dt[:, :, None] * Dt[:, None, :]
        A = A * Et[:, :, None] * Dt[:, None, :]
        q = q * Dt
        ct = 1.0 / lim(jnp.maximum(lim(jnp.mean(jnp.max(jnp.abs(P), -2), -1)), lim(jnp.max(jnp.abs(q), -1))))
        return P * ct[:, None, None], q * ct[:, None], A, D * Dt, E * Et, cs * ct

    B, n = q.shape
    one = jnp.ones((B,), q.dtype)
    return jax.lax.fori_loop(0, iters, step, (P, q, A, jnp.ones((B, n)), jnp.ones(A.shape[:2]), one))


def random_qps(B, n, m, seed=0, n_eq=None):
    """B float32 QPs (256 distinct, tiled): P = GGᵀ/n + 0.01 I, a feasible box around A x* with
    the first m // 6 rows equalities (or the first `n_eq`) and the next m // 6 free below. The
    probes' common input."""
    rng = np.random.default_rng(seed)
    G = rng.normal(size=(256, n, n))
    P = G @ np.swapaxes(G, 1, 2) / n + 1e-2 * np.eye(n)
    q = rng.normal(size=(256, n)) * 3
    A = rng.normal(size=(256, m, n))
    ax = np.einsum("bij,bj->bi", A, rng.normal(size=(256, n)))
    lo, hi = ax - rng.uniform(0.1, 1, (256, m)), ax + rng.uniform(0.1, 1, (256, m))
    kq = m // 6
    ke = kq if n_eq is None else n_eq
    lo[:, :ke] = hi[:, :ke] = ax[:, :ke]
    lo[:, ke:ke + kq] = -np.inf
    idx = np.arange(B) % 256
    return tuple(jnp.asarray(x[idx], jnp.float32) for x in (P, q, A, lo, hi))


def timed(fn, *args, reps=5):
    """(median s, first-call s, streamed s) of fn(*args), as bench.qp times its solves. The
    blocked median includes the host's dispatch of each call; the streamed time (calls back to
    back, blocked once) leaves it out. On an H100 in session 28 the loop stage read 82-92 ns per
    QP blocked (session 27), while its kernel took 40-42 ns in a profiler trace."""
    _, first, med, _ = _time_solve(fn, args, reps)
    return med, first, _time_stream(fn, args, reps)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--batch", type=int, default=16384)
    ap.add_argument("--n", type=int, default=50)
    ap.add_argument("--m", type=int, default=58)
    ap.add_argument("--iters", type=int, default=50)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--out", default=None)
    ap.add_argument("--only", default="", help="comma-separated substrings: time only the rows whose name has one "
                                             "(an entry ending in $ matches a whole name; if all do, "
                                             "the rows run in the order given)")
    a = ap.parse_args(argv)
    for k in ("batch", "n", "m", "iters", "reps"):
        if getattr(a, k) < 1:
            raise SystemExit(f"--{k} {getattr(a, k)} must be >= 1")
    B, n, m = a.batch, a.n, a.m
    P, q, A, lo, hi = random_qps(B, n, m)
    kq = m // 6
    rho_vec = jnp.full((B, m), 0.01, jnp.float32).at[:, :kq].set(10.0)
    eye = jnp.eye(n, dtype=jnp.float32)

    ruiz = jax.jit(lambda P, q, A: admm._ruiz(P, q, A, 10)[:3])
    kform = jax.jit(lambda P, A, r: P + jnp.einsum("bki,bk,bkj->bij", A, r, A, precision=HIGHEST) + 1e-6 * eye)
    chol = jax.jit(jnp.linalg.cholesky)
    trsm = jax.jit(lambda L, A: jax.scipy.linalg.solve_triangular(
        L, jnp.concatenate([jnp.swapaxes(A, -1, -2), jnp.broadcast_to(eye, L.shape)], axis=-1), lower=True))
    sform = jax.jit(lambda W: jnp.einsum("bki,bkj->bij", W[..., :m], W[..., :m], precision=HIGHEST))
    blocked = jax.jit(lambda L, A: (lambda X: (jnp.einsum("bij,bkj->bik", X, A, precision=HIGHEST), X))(
        tri_inv_blocked(L)))
    # session 9: L⁻¹ straight from K (no library Cholesky), then L⁻¹Aᵀ: replaces cholesky + blocked
    chol_blocked = jax.jit(lambda K, A: (lambda X: (jnp.einsum("bij,bkj->bik", X, A, precision=HIGHEST), X))(
        chol_inv_blocked(K)))

    Ps, qs, As = ruiz(P, q, A)
    K = kform(Ps, As, rho_vec)
    L = chol(K)
    W = trsm(L, As)
    S = sform(W)
    F = admm._Factor(S=S, cvec=jnp.zeros((B, m)), Linv=W[..., m:], Bt=W[..., :m], b=jnp.zeros((B, n)),
                     sig=jnp.full((B,), 1e-6), bad=jnp.zeros((B,), bool))
    st = admm.QPSettings.warm(a.iters)
    loop = jax.jit(lambda F, z, y: admm._admm_loop(F, z, y, rho_vec, lo, hi, a.iters, st, y)[:2])
    z0, y0 = jnp.zeros((B, m)), jnp.zeros((B, m))
    whole = {(k, t): jax.jit(lambda P, q, A, l, u, k=k, t=t: admm.solve(
        P, q, A, l, u, admm.QPSettings.warm(k, triangular=t)).x) for k in (a.iters, 1)
        for t in ("trsm", "blocked", "blocked_chol")}
    # the controller's setting (control.tsid.controller_qp_settings: one Ruiz step from the warm
    # start's scaling, blocked inverse), warm-started from a solve of the same QPs, with XLA's loop
    # and with the loop kernel (QPSettings.loop="pallas", qp/fused.py loop_call)
    from mjx_loco.qp import fused
    ctrl = admm.QPSettings.warm(a.iters, scaling=1, warm_scaling=True, triangular="blocked")
    prev = jax.block_until_ready(admm.solve(P, q, A, lo, hi, admm.QPSettings.warm(a.iters)))
    ctrl_fns = {f"loop_{lp}{'' if t == 'blocked' else '_' + t}": jax.jit(lambda P, q, A, l, u, w, lp=lp, t=t: admm.solve(
        P, q, A, l, u, dataclasses.replace(ctrl, loop=lp, triangular=t), warm=w).x)
        for t in ("blocked", "blocked_chol") for lp in ("xla", "pallas")}
    zn = jnp.zeros((B, n))     # q and the proximal centre: b = 0, as F.b above
    loopk = jax.jit(lambda F, z, y: fused.loop_call(F.S, F.Bt, F.Linv, zn, zn, z, y, rho_vec,
                                                     lo, hi, F.sig, st)[:2])
    # session 10: the loop kernel as the controller runs it since (2 warps, matvec="symmetric":
    # paired S w / Sᵀ w, L⁻¹Aᵀ and L⁻¹ loaded at the refreshes only); and the controller's setting
    # at 1 iteration, i.e. its setup alone
    st_s10 = dataclasses.replace(st, matvec="symmetric", pallas_warps=2)
    loopk_s10 = jax.jit(lambda F, z, y: fused.loop_call(F.S, F.Bt, F.Linv, zn, zn, z, y, rho_vec,
                                                         lo, hi, F.sig, st_s10)[:2])
    ctrl_fns["loop_pallas_blocked_chol_sym_w2"] = jax.jit(lambda P, q, A, l, u, w: admm.solve(
        P, q, A, l, u, dataclasses.replace(ctrl, loop="pallas", triangular="blocked_chol", matvec="symmetric",
                                           pallas_warps=2), warm=w).x)
    ctrl_1 = jax.jit(lambda P, q, A, l, u, w: admm.solve(
        P, q, A, l, u, dataclasses.replace(ctrl, iters=1, triangular="blocked_chol"), warm=w).x)

    rows = {}
    ruiz_old = jax.jit(lambda P, q, A: ruiz_rewriting(P, q, A, 10)[:3])
    table = (("ruiz_10", ruiz, (P, q, A)), ("ruiz_10_rewriting_loop", ruiz_old, (P, q, A)),
             ("form_K", kform, (Ps, As, rho_vec)),
             ("cholesky", chol, (K,)), ("trsm_[At,I]", trsm, (L, As)), ("form_S", sform, (W,)),
             (f"admm_loop_{a.iters}", loop, (F, z0, y0)),
             (f"admm_loop_{a.iters}_kernel", loopk, (F, z0, y0)),
             (f"admm_loop_{a.iters}_kernel_sym_w2", loopk_s10, (F, z0, y0)),
             ("alt_blocked_Linv_and_LinvAt", blocked, (L, As)),
             ("alt_chol_inv_blocked_and_LinvAt_from_K", chol_blocked, (K, As)),
             *((f"whole_warm_{k}_{t}", whole[k, t], (P, q, A, lo, hi))
               for (k, t) in whole),
             *((f"controller_setting_{a.iters}_{lp}", fn, (P, q, A, lo, hi, prev))
               for lp, fn in ctrl_fns.items()),
             ("controller_setting_1_blocked_chol", ctrl_1, (P, q, A, lo, hi, prev)))
    ctrl_base = "loop_pallas_blocked_chol_sym_w2"
    only = [k.strip() for k in a.only.split(",") if k.strip()]
    if only and all(k.endswith("$") for k in only):   # whole names: in the order given
        by_name = {row[0]: row for row in table}
        table = [by_name[k[:-1]] for k in only if k[:-1] in by_name]
    for name, fn, args in table:
        if only and not any((name == k[:-1]) if k.endswith("$") else k in name for k in only):
            continue
        try:
            med, first, stream = timed(fn, *args, reps=a.reps)
        except Exception as e:   # a kernel that fails to compile on this card: report it, time the rest
            rows[name] = {"failed": f"{type(e).__name__}: {str(e)[:300]}"}
            print(f"{name:30s} FAILED {rows[name]['failed']}", flush=True)
            continue
        rows[name] = {"ms": med * 1e3, "ns_per_qp": med / B * 1e9, "first_call_s": first,
                      "ms_stream": stream * 1e3, "ns_per_qp_stream": stream / B * 1e9}
        # the controller's setting: x against the XLA-factor + loop-kernel row (timed before it)
        lp = name[len(f"controller_setting_{a.iters}_"):]
        if name.startswith(f"controller_setting_{a.iters}_") and lp != ctrl_base and lp in ctrl_fns \
                and "ms" in rows.get(f"controller_setting_{a.iters}_{ctrl_base}", {}):
            x0, x1 = ctrl_fns[ctrl_base](P, q, A, lo, hi, prev), fn(P, q, A, lo, hi, prev)
            rows[name]["max_rel_diff_x_vs_" + ctrl_base] = float(jnp.max(
                jnp.max(jnp.abs(x1 - x0), -1) / jnp.maximum(1.0, jnp.max(jnp.abs(x0), -1))))
            rows[name]["nonfinite_x"] = int(jnp.sum(~jnp.all(jnp.isfinite(x1), -1)))
        print(f"{name:30s} {med * 1e3:9.3f} ms  {med / B * 1e9:8.1f} ns/QP, streamed {stream / B * 1e9:8.1f} ns/QP  "
              f"(first call {first:.2f} s)", flush=True)
        if a.out:   # partial results survive a timeout
            with open(a.out + ".partial", "w") as f:
                json.dump({"device": jax.devices()[0].device_kind, "batch": B, "n": n, "m": m, "rows": rows}, f)

    # accuracy of the two triangular inverses (float32 against identity)
    Linv_t = W[..., m:]
    Bt_b, Linv_b = blocked(L, As)
    err = lambda X: float(jnp.max(jnp.abs(jnp.einsum("bij,bjk->bik", X, L, precision=HIGHEST) - eye)))  # noqa: E731
    Bt_c, Linv_c = chol_blocked(K, As)
    # L of the library Cholesky differs from the blocked one by rounding; K-based check for it
    kerr = float(jnp.max(jnp.abs(jnp.einsum("bij,bjk,blk->bil", Linv_c, K, Linv_c, precision=HIGHEST) - eye)))
    kerr_t = float(jnp.max(jnp.abs(jnp.einsum("bij,bjk,blk->bil", Linv_t, K, Linv_t, precision=HIGHEST) - eye)))
    acc = {"trsm_LinvL_minus_I": err(Linv_t), "blocked_LinvL_minus_I": err(Linv_b),
           "chol_blocked_LinvKLinvT_minus_I": kerr, "trsm_LinvKLinvT_minus_I": kerr_t,
           "max_abs_diff_LinvAt_chol_blocked": float(jnp.max(jnp.abs(Bt_c - W[..., :m]))),
           "max_abs_diff_LinvAt": float(jnp.max(jnp.abs(Bt_b - W[..., :m]))),
           "max_abs_LinvAt": float(jnp.max(jnp.abs(W[..., :m])))}
    acc["max_abs_S"] = float(jnp.max(jnp.abs(S)))
    print(json.dumps(acc))
    out = {"device": jax.devices()[0].device_kind, "jax": jax.__version__, "batch": B, "n": n, "m": m,
           "iters": a.iters, "reps": a.reps, "rows": rows, "accuracy": acc,
           "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    if a.out:
        with open(a.out, "w") as f:
            json.dump(out, f, indent=1)
        print("wrote", a.out)


if __name__ == "__main__":
    main()
