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

Session 15 adds L⁻¹ from K with one QP per GPU thread (qp/lanes.py, QPSettings.triangular="lanes"):
`lanes_chol_inv_wK` (K QPs per program), `lanes_chol_inv_and_LinvAt_from_K` (against the alt_chol
row) and the controller's setting with it (`controller_setting_*_loop_pallas_lanes_sym_w2`); and the
iterations with one QP per thread (`admm_loop_*_lanes_wK`, lanes.loop_call) and the controller's
setting with both (`controller_setting_*_loop_lanes_lanes`).

Session 16 adds the whole factor in one lanes kernel (L⁻¹, L⁻¹Aᵀ, S and b; qp/lanes.py
_factor_t) on operands already in lane layout (`lanes_factor_kernel_lane_layout`) and with the
moves from K and A (`lanes_factor_from_K_with_layout_moves`), against alt_chol + form_S; and the
factor forming K itself from P, A and ρ (`lanes_factor_forming_K_from_P_A`, against form_K +
alt_chol + form_S); the factor with the iterations, the layout kept between them
(`lanes_factor_and_loop_*[_g4]`, lanes.factor_and_loop, K formed in the kernel), against those +
admm_loop_*_kernel_sym_w2; and the loop with g lane groups per program (`admm_loop_*_lanes_w32_gG`). Since then
`controller_setting_*_loop_lanes_lanes` runs factor_and_loop (admm.solve picks it for that pair).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time

import numpy as np
import jax
import jax.numpy as jnp

from mjx_loco.bench.qp import _time_solve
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


def timed(fn, *args, reps=5):
    """(median s, first-call s) of fn(*args), as bench.qp times its solves."""
    _, first, med, _ = _time_solve(fn, args, reps)
    return med, first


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
    rng = np.random.default_rng(0)
    G = rng.normal(size=(256, n, n))
    P = G @ np.swapaxes(G, 1, 2) / n + 1e-2 * np.eye(n)
    q = rng.normal(size=(256, n)) * 3
    A = rng.normal(size=(256, m, n))
    ax = np.einsum("bij,bj->bi", A, rng.normal(size=(256, n)))
    lo, hi = ax - rng.uniform(0.1, 1, (256, m)), ax + rng.uniform(0.1, 1, (256, m))
    kq = m // 6
    lo[:, :kq] = hi[:, :kq] = ax[:, :kq]
    lo[:, kq:2 * kq] = -np.inf
    idx = np.arange(B) % 256
    P, q, A, lo, hi = (jnp.asarray(x[idx], jnp.float32) for x in (P, q, A, lo, hi))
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
    loopk = jax.jit(lambda F, z, y: fused.loop_call(F.S, F.Bt, F.Linv, jnp.zeros((B, n)), F.b, z, y, rho_vec,
                                                     lo, hi, F.sig, st)[:2])
    # session 10: the loop kernel as the controller runs it since (2 warps, matvec="symmetric":
    # paired S w / Sᵀ w, L⁻¹Aᵀ and L⁻¹ loaded at the refreshes only); and the controller's setting
    # at 1 iteration, i.e. its setup alone
    st_s10 = dataclasses.replace(st, matvec="symmetric", pallas_warps=2)
    loopk_s10 = jax.jit(lambda F, z, y: fused.loop_call(F.S, F.Bt, F.Linv, jnp.zeros((B, n)), F.b, z, y, rho_vec,
                                                         lo, hi, F.sig, st_s10)[:2])
    ctrl_fns["loop_pallas_blocked_chol_sym_w2"] = jax.jit(lambda P, q, A, l, u, w: admm.solve(
        P, q, A, l, u, dataclasses.replace(ctrl, loop="pallas", triangular="blocked_chol", matvec="symmetric",
                                           pallas_warps=2), warm=w).x)
    # session 15: L⁻¹ from K with one QP per GPU thread (qp/lanes.py, QPSettings.triangular="lanes"),
    # alone at 32 / 64 / 128 QPs per program, with L⁻¹Aᵀ (as the alt_chol row), and in the
    # controller's setting (otherwise the row above)
    from mjx_loco.qp import lanes
    lanes_fns = {w: jax.jit(lambda K, w=w: lanes.chol_inv(K, lanes=w)) for w in (32, 64, 128)}
    lanes_at = jax.jit(lambda K, A: (lambda X: (jnp.einsum("bij,bkj->bik", X, A, precision=HIGHEST), X))(
        lanes.chol_inv(K)))
    # session 16: g lane groups per program, one after the other (fewer groups resident per SM,
    # so that S may stay in the L1 across the iterations)
    lanes_loop = {(w, g): jax.jit(lambda F, z, y, w=w, g=g: lanes.loop_call(
        F.S, F.Bt, F.Linv, jnp.zeros((B, n)), F.b, z, y, rho_vec, lo, hi, F.sig, st, lanes=w, groups=g)[:2])
        for w, g in ((32, 1), (32, 2), (32, 4), (32, 8))}
    # session 16: the whole factor (L⁻¹, L⁻¹Aᵀ, S, b) in one lanes kernel, on operands already in
    # lane layout and with the layout moves from K and A; then factor and iterations together
    # (lanes.factor_and_loop, the layout kept between the two kernels), against alt_chol + form_S
    # + admm_loop_50_kernel_sym_w2
    Bp = -(-B // 32) * 32
    dK = jnp.sqrt(jnp.diagonal(K, axis1=1, axis2=2))
    lane_ops = (lanes._T(lanes._packed(K), Bp), lanes._T(As, Bp), lanes._T(dK, Bp), lanes._T(qs, Bp))
    from mjx_loco._compat import on_gpu
    interp = not on_gpu()
    lanes_fac_t = jax.jit(lambda *o: lanes._factor_t(*o, n=n, m=m, lanes=32, interpret=interp))
    lanes_fac = jax.jit(lambda K, A, dK, r: lanes._factor_t(
        lanes._T(lanes._packed(K), Bp), lanes._T(A, Bp), lanes._T(dK, Bp), lanes._T(r, Bp), n=n, m=m, lanes=32,
        interpret=interp))
    # with K formed in the kernel too (form_k: P, A, ρ in; the layout moves of P and A outside),
    # against form_K + alt_chol + form_S
    lanes_fack = jax.jit(lambda P, A, q: lanes._factor_t(
        lanes._T(lanes._packed(P), Bp), lanes._T(A, Bp), lanes._T(rho_vec, Bp), lanes._T(q, Bp),
        lanes._T(jnp.zeros_like(q), Bp), n=n, m=m, lanes=32, interpret=interp, form_k=True, sigma=1e-6,
        max_cond=1e6))
    st_l = dataclasses.replace(st, loop="lanes", triangular="lanes")
    lanes_fl = {g: jax.jit(lambda P, A, q, z, y, g=g: lanes.factor_and_loop(
        P, A, rho_vec, q, jnp.zeros_like(q), z, y, lo, hi, st_l, 1e6, groups=g)[:2]) for g in (1, 4)}
    # "loop_lanes_lanes": admm.solve runs lanes.factor_and_loop for this pair
    ctrl_fns["loop_lanes_lanes"] = jax.jit(lambda P, q, A, l, u, w: admm.solve(
        P, q, A, l, u, dataclasses.replace(ctrl, loop="lanes", triangular="lanes"), warm=w).x)
    ctrl_fns["loop_lanes_lanes_g4"] = jax.jit(lambda P, q, A, l, u, w: admm.solve(
        P, q, A, l, u, dataclasses.replace(ctrl, loop="lanes", triangular="lanes", lane_groups=4), warm=w).x)
    ctrl_fns["loop_pallas_lanes_sym_w2"] = jax.jit(lambda P, q, A, l, u, w: admm.solve(
        P, q, A, l, u, dataclasses.replace(ctrl, loop="pallas", triangular="lanes", matvec="symmetric",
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
             *((f"lanes_chol_inv_w{w}", fn, (K,)) for w, fn in lanes_fns.items()),
             *((f"admm_loop_{a.iters}_lanes_w{w}" + (f"_g{g}" if g > 1 else ""), fn, (F, z0, y0))
               for (w, g), fn in lanes_loop.items()),
             ("lanes_chol_inv_and_LinvAt_from_K", lanes_at, (K, As)),
             ("lanes_factor_kernel_lane_layout", lanes_fac_t, lane_ops),
             ("lanes_factor_from_K_with_layout_moves", lanes_fac, (K, As, dK, qs)),
             ("lanes_factor_forming_K_from_P_A", lanes_fack, (Ps, As, qs)),
             *((f"lanes_factor_and_loop_{a.iters}" + (f"_g{g}" if g > 1 else ""), fn,
                (Ps, As, qs, z0, y0)) for g, fn in lanes_fl.items()),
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
            med, first = timed(fn, *args, reps=a.reps)
        except Exception as e:   # a kernel that fails to compile on this card: report it, time the rest
            rows[name] = {"failed": f"{type(e).__name__}: {str(e)[:300]}"}
            print(f"{name:30s} FAILED {rows[name]['failed']}", flush=True)
            continue
        rows[name] = {"ms": med * 1e3, "ns_per_qp": med / B * 1e9, "first_call_s": first}
        # the controller's setting: x against the XLA-factor + loop-kernel row (timed before it)
        lp = name[len(f"controller_setting_{a.iters}_"):]
        if name.startswith(f"controller_setting_{a.iters}_") and lp != ctrl_base and lp in ctrl_fns \
                and "ms" in rows.get(f"controller_setting_{a.iters}_{ctrl_base}", {}):
            x0, x1 = ctrl_fns[ctrl_base](P, q, A, lo, hi, prev), fn(P, q, A, lo, hi, prev)
            rows[name]["max_rel_diff_x_vs_" + ctrl_base] = float(jnp.max(
                jnp.max(jnp.abs(x1 - x0), -1) / jnp.maximum(1.0, jnp.max(jnp.abs(x0), -1))))
            rows[name]["nonfinite_x"] = int(jnp.sum(~jnp.all(jnp.isfinite(x1), -1)))
        print(f"{name:30s} {med * 1e3:9.3f} ms  {med / B * 1e9:8.1f} ns/QP  (first call {first:.2f} s)", flush=True)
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
    if "ms" in rows.get("lanes_chol_inv_w32", {}):
        Linv_l = lanes_fns[32](K)
        acc["lanes_LinvKLinvT_minus_I"] = float(jnp.max(jnp.abs(
            jnp.einsum("bij,bjk,blk->bil", Linv_l, K, Linv_l, precision=HIGHEST) - eye)))
    if "lanes_factor_kernel_lane_layout" in rows and "failed" not in rows["lanes_factor_kernel_lane_layout"]:
        _, Btt, St, _, badt = lanes_fac_t(*lane_ops)     # against trsm's L⁻¹Aᵀ and S (float32)
        acc["lanes_factor_max_abs_diff_LinvAt"] = float(jnp.max(jnp.abs(Btt.T[:B].reshape(B, n, m) - W[..., :m])))
        acc["lanes_factor_max_abs_diff_S"] = float(jnp.max(jnp.abs(St.T[:B] - lanes._packed(S))))
        acc["lanes_factor_failed_QPs"] = int(jnp.sum(badt[0, :B] > 0.5))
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
