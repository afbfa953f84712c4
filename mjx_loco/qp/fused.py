"""The warm-start solve as ONE fused GPU kernel (Pallas, Triton backend): one program per QP.

Why: `admm._solve_flat` is a chain of XLA ops (Ruiz scaling, K = P + σI + Aᵀ diag(ρ) A,
batched Cholesky, a triangular solve, S = A K⁻¹ Aᵀ, then one launch chain per ADMM
iteration). At the controller's size (n = 42..50, m = 50..70) every stage writes its (B, m, m)
or (B, n, n) intermediates to HBM and reads them back, and the 50-iteration loop streams S
from HBM once per iteration: 50 × 13-20 kB per QP. That bounds an XLA loop at ~3M QPs/s on
an H100 before any setup (BENCHMARKS.md, the floor). Here a program loads its QP once
(P, A, q, l, u: ~17 kB), does every stage in registers, and writes x, z, y and a few
scalars: ~1 kB. What is left is arithmetic (~1-3 MFLOP per QP, padded to powers of 2).

Scope: only the warm setting (`QPSettings.warm(k)`: no ρ re-estimation, no polishing), in
float32; the cold default (ρ updates, active-set polishing with an (n+m)² LU) stays on XLA.
The algorithm is `admm._solve_flat`'s, step for step (same sanitising, Ruiz + cost scaling,
conditioning guard, lagged proximal centre every `prox_every` iterations, OSQP residuals and
primal-infeasibility test); only the order of floating-point sums differs. The dense
factorisation is a right-looking Cholesky, then one forward substitution for L⁻¹ and L⁻¹Aᵀ
together, both unrolled over the true n (the padded columns are diagonal).

Padding: Triton tensors must have power-of-2 sizes, so QPs are zero-padded to N = 2^⌈log2 n⌉
columns and M = 2^⌈log2 m⌉ rows (≥ 16). Padded rows are free (±inf bounds), padded columns
have zero cost and no constraint; they change neither the solution nor the iterates of the
real entries. (The cost scaling averages over the true n, as the unpadded solver does.)

On a CPU (tests, CI) the same kernel runs through Pallas' interpreter (slow, exact).

Status (session 6, H100, jax 0.11.2; docs/bench/h100-s6/): it compiles and runs. On the
controller's QPs (n 42, m 58, 50 iterations) it runs at 0.88M / 1.03M QPs/s at 4096 / 16384
(16 warps), against 0.90M / 1.26M for the XLA program with a warm-started scaling in the same
run, at the same accuracy. By its own operation count that is ~5 T operations/s, a fifteenth of
the card's float32 rate: each program walks serial loops (42 Cholesky and 42 L⁻¹ steps, 50
iterations) of whole-tile operations with a cross-warp reduction in each step, so it is most
likely bound by latency, not arithmetic or bandwidth (a reading of the count, not a profile). In the open-chain env at 4096 envs it made the step 13 %
faster than XLA with OSQP's scaling (0.449 against 0.394 of bare physics). Session 7 (H200,
docs/bench/h200-s7/, no normal rows): closed-chain QPs (n 50, m 58) at 1.04M QPs/s against XLA's
1.00M at 16384; with 1 iteration instead of 50 it still runs at only 1.20M, so 87 % of its time is
the setup (Ruiz, Cholesky, L⁻¹, S), the serial loops above. In the closed-chain env at 4096 envs it
is 7 % faster than XLA, with twice XLA's median closed-loop residual. Not the default
(`QPSettings.backend` is "xla"): no whole walk has run on it. After those runs the kernel took the
XLA path's one-pass equilibration and computes L⁻¹Aᵀ by substitution (more accurate on the CPU,
BENCHMARKS.md "CPU, seventh session"). Session 8 (H100, docs/bench/h100-s8/): 0.94-0.96M QPs/s
on the closed-chain QPs at 16384, level with XLA's triangular-solve program and 16 % behind its
blocked-inverse one; the first whole walk on it (1024 flat envs, 9 s) succeeded in 99.7 % with the
lowest residual of the settings tried (2.7e-4), but the open-chain env ran 2 % slower than XLA.
`python -m mjx_loco.bench.qp` times it next to the XLA program (rows "fused-wK");
`experiments/fused_quick.py` is a one-minute check that needs no wheels.

Session 11 also put the factorisation alone (16×16 register tiles) and the factorisation with the
iterations (one kernel) here; timed slower than XLA's factor on an H100 (BENCHMARKS.md, "The
factor kernel and the one-kernel solve, timed"), both were removed in session 14 (the code is in
git history at commit cf4c826).

The file also holds the kernels that the XLA backend runs for single stages, one program per QP:
the ADMM iterations (`loop_call`, QPSettings.loop, session 8), and since session 29 the sanitising
with the Ruiz equilibration (`scale_call`, QPSettings.scale) and the residuals (`residual_call`,
QPSettings.residuals). The controller's settings run all three on a GPU.
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp

HIGHEST = jax.lax.Precision.HIGHEST

# Layout of the per-QP statistics row written by the kernel (width _NSTAT).
_NSTAT = 16
ST_PRIM, ST_DUAL, ST_EPS_P, ST_EPS_D, ST_FBAD, ST_PINF, ST_FIN_OUT, ST_FIN_IN, ST_INVERTED, ST_RHO = range(10)


def _pow2(k: int) -> int:
    return max(16, 1 << (int(k) - 1).bit_length())


def padded_sizes(n: int, m: int) -> tuple[int, int]:
    """(N, M): the kernel's power-of-2 tile sizes for a QP with n variables and m rows."""
    return _pow2(n), _pow2(m)


def unsupported_reason(settings, dtype) -> str | None:
    """Why `settings` cannot run on the fused kernel (None if they can)."""
    if settings.rho_updates:
        return f"rho_updates={settings.rho_updates!r} (the fused kernel runs the warm setting: rho_updates=())"
    if settings.polish_rounds:
        return f"polish_rounds={settings.polish_rounds!r} (the fused kernel runs the warm setting: polish_rounds=0)"
    if settings.warm_scaling:
        return "warm_scaling=True (the fused kernel equilibrates from the identity; QPSettings.with_backend)"
    if jnp.dtype(dtype) != jnp.float32:
        return f"dtype {jnp.dtype(dtype).name} (the fused kernel is float32 only)"
    if getattr(settings, "eq_rows", 0):
        return f"eq_rows={settings.eq_rows} (the fused kernel iterates on every row)"
    return None


# QPSettings.eq_rows: S_ee's smallest Cholesky pivot must be ≥ EQ_PIVOT_MIN·ε·max diag(S_ee), else
# the equality rows count as dependent (FLAG_FACTOR_FAILED). Why 25 (float32: cond(S_ee) ≲ 3.4e5):
# on 64 closed-chain single-stance controller QPs, max diag(S_ee)/min pivot was 1.1e4-2.9e4; with
# an equality row repeated (or repeated times 1.0001) it was 3.5e6-6.8e6 (session 39). Used by
# admm._eliminate and _loop_kernel_eq alike.
EQ_PIVOT_MIN = 25.0


def _fin(a):
    # |a| < inf is False for NaN and ±inf (avoids boolean reductions, which Triton lacks)
    return jnp.abs(a) < jnp.inf


def _allf(b):
    """all(b) for a 1-D or 2-D bool tile, as a float max/min reduction (Triton has no reduce_and)."""
    f = b.astype(jnp.float32)
    while f.ndim > 1:
        f = jnp.min(f, axis=-1)
    return jnp.min(f) > 0.5


def _anyf(b):
    f = b.astype(jnp.float32)
    while f.ndim > 1:
        f = jnp.max(f, axis=-1)
    return jnp.max(f) > 0.5


def _amax(v):
    return jnp.max(jnp.abs(v))


def _kmv(Mat, v):            # in a kernel: Mat @ v (contract the last axis), elementwise + sum
    return jnp.sum(Mat * v[None, :], axis=1)


def _kmtv(Mat, v):           # in a kernel: Mat^T @ v (contract the first axis)
    return jnp.sum(Mat * v[:, None], axis=0)


def _schedule(run, refresh, carry, iters, prox_every):
    """admm._solve_flat's segment schedule inside a kernel: `iters` iterations (`run(k, carry)`)
    in segments of `prox_every`, each later segment after `refresh(carry)`."""
    seg = prox_every if prox_every > 0 else max(iters, 1)
    first = min(seg, iters)
    n_full, rest = divmod(iters - first, seg)
    if first:
        carry = run(first, carry)
    if n_full:
        carry = jax.lax.fori_loop(0, n_full, lambda _, c: run(seg, refresh(c)), carry)
    if rest:
        carry = run(rest, refresh(carry))
    return carry


def _runner(S, rho_vec, ls, us, alpha, sym):
    """Inside a kernel: run(k, carry), k condensed ADMM iterations (admm._admm_loop's body) on
    carry = (z, y, y_prev, r, c), with c = -A K⁻¹ q_eff; r is the refresh's own state, untouched.

    sym (QPSettings.matvec="symmetric"): the iterations run in pairs, S w by a reduction over
    S's rows, then Sᵀ w over its columns (S is symmetric, so the algebra is the same). A
    reduction over one axis leaves its result laid out along the other axis; alternating the
    axes hands each matvec's output to the next in the layout it already has, where the
    one-axis form must move the vector across the program's threads every iteration."""
    inv_rho = 1.0 / rho_vec
    mv, mtv = _kmv, _kmtv

    def step(c, matvec):
        z, y, _yp, r, cvec = c
        zt = matvec(S, rho_vec * z - y) + cvec
        v = alpha * zt + (1.0 - alpha) * z
        zn = jnp.minimum(jnp.maximum(v + inv_rho * y, ls), us)
        return zn, y + rho_vec * (v - zn), y, r, cvec

    it = lambda _, c: step(c, mv)                                    # noqa: E731
    pair = lambda _, c: step(step(c, mv), mtv)                       # noqa: E731

    def run(k, c):                  # k iterations
        if not sym:
            return jax.lax.fori_loop(0, k, it, c)
        if k // 2:
            c = jax.lax.fori_loop(0, k // 2, pair, c)
        return step(c, mv) if k % 2 else c
    return run


def _segments(S, Bt, X, qs, sig, rho_vec, ls, us, z, y, b, iters, prox_every, alpha, sym=False):
    """Inside a kernel: `iters` condensed ADMM iterations in segments of `prox_every`, each later
    segment after a proximal-centre refresh (admm._solve_flat's prox: x_c = x̃(ρz - y),
    b = L⁻¹(q - σ x_c), c = -(L⁻¹Aᵀ)ᵀ b), as the XLA path schedules them. X = L⁻¹, Bt = L⁻¹Aᵀ,
    S = Btᵀ Bt, all in registers (the whole-solve kernel). Returns (z, y, y_prev, b)."""
    mv, mtv = _kmv, _kmtv

    def refresh(c):
        z, y, yp, b, _ = c
        xc = mtv(X, mv(Bt, rho_vec * z - y) - b)
        b = mv(X, qs - sig * xc)
        return z, y, yp, b, -mtv(Bt, b)

    carry = (z, y, y, b, -mtv(Bt, b))
    z, y, y_prev, b, _ = _schedule(_runner(S, rho_vec, ls, us, alpha, sym), refresh, carry, iters, prox_every)
    return z, y, y_prev, b


def _ruiz_tiles(P, A, q, D, E, c, iters, n):
    """admm._ruiz inside a kernel: `iters` steps on the tiles P (N, N), A (M, N), q (N,) of one QP
    (zero past the true n, m), from the scaling D (N,), E (M,), c (padded entries 1). Returns the
    new (D, E, c); the padded entries stay 1 (their norms are 0, and _limit maps 0 to 1).

    One pass per step over the ORIGINAL |P|, |A| with the current D, E folded in, the scaling applied
    by the caller once at the end: admm._ruiz's form (the same scaling as OSQP's in-place loop; its
    scaled data are one rounding from the exact ones instead of ~20). P must be symmetric: its
    column norms are read as its row norms, as in admm._ruiz."""
    from mjx_loco.qp import admm as _a   # _limit (no cycle at import time)
    _limit = _a._limit      # OSQP limit_scaling, the XLA solver's own (one traced operand per select)

    def norms(D, E):
        # |P| and |A| formed here, not held across the loop: fewer registers in the scale kernel
        absP, absA = jnp.abs(P), jnp.abs(A)
        return (D * jnp.max(absP * D[None, :], axis=1), D * jnp.max(absA * E[:, None], axis=0),
                E * jnp.max(absA * D[None, :], axis=1))

    def step(_, carry):
        D, E, c, pc, ac, ar = carry
        Dt = 1.0 / jnp.sqrt(_limit(jnp.maximum(c * pc, ac)))
        Et = 1.0 / jnp.sqrt(_limit(ar))
        D, E = D * Dt, E * Et
        pc, ac, ar = norms(D, E)
        # the mean over the TRUE n columns (padded columns have norm 0), as the unpadded solver
        ct = jnp.maximum(_limit(c * (jnp.sum(pc) / n)), _limit(c * _amax(q * D)))
        return D, E, c / _limit(ct), pc, ac, ar

    if iters:
        D, E, c, *_ = jax.lax.fori_loop(0, iters, step, (D, E, c) + norms(D, E))
    return D, E, c


def _kernel(P_ref, q_ref, A_ref, l_ref, u_ref, wx_ref, wz_ref, wy_ref, rho_ref,
            x_ref, z_ref, y_ref, st_ref, *, n, m, cfg):
    from mjx_loco.qp import admm as _a   # constants only (no cycle at import time)

    N = q_ref.shape[-1]
    M = l_ref.shape[-1]
    # Pallas-Triton lowering traps (jax 0.11.2, seen on an H200): a unary op (neg) on a constant
    # fails, and a select whose two cases are both constants gets the predicate's i1 type. So
    # constants are Python floats, never negated or selected between: bool -> float by astype.
    big = float(cfg.inf_bound)
    iN = jax.lax.broadcasted_iota(jnp.int32, (N,), 0)
    iM = jax.lax.broadcasted_iota(jnp.int32, (M,), 0)
    rN = jax.lax.broadcasted_iota(jnp.int32, (N, N), 0)
    cN = jax.lax.broadcasted_iota(jnp.int32, (N, N), 1)

    mv, mtv = _kmv, _kmtv

    def load_pa():
        P = P_ref[...]
        A = A_ref[...]
        P = jnp.where(_fin(P), P, 0.0)
        P = 0.5 * (P + P.T)
        A = jnp.where(_fin(A), A, 0.0)
        return P, A

    # --- sanitise inputs (admm._solve_flat) ----------------------------------------------
    P_in, A_in = P_ref[...], A_ref[...]
    q, l, u = q_ref[...], l_ref[...], u_ref[...]
    fin_in = (_allf(_fin(P_in)) & _allf(_fin(A_in)) & _allf(_fin(q))
              & _allf(l == l) & _allf(u == u))
    P, A = load_pa()
    q = jnp.where(_fin(q), q, 0.0)
    l = jnp.where(l == l, l, -big)
    u = jnp.where(u == u, u, big)
    inverted = _anyf(l > u)
    lo_inf = l <= -big
    hi_inf = u >= big
    l = jnp.minimum(jnp.maximum(l, -big), big)
    u = jnp.minimum(jnp.maximum(u, -big), big)

    # --- modified Ruiz equilibration + cost scaling (admm._ruiz) --------------------------
    ones_N = (iN >= 0).astype(jnp.float32)       # traced ones (loop carries must be IR values)
    ones_M = (iM >= 0).astype(jnp.float32)
    D, E, cs = _ruiz_tiles(P, A, q, ones_N, ones_M, jnp.max(ones_N), cfg.scaling, n)
    Ps = P * (cs * D[:, None] * D[None, :])
    As = A * (E[:, None] * D[None, :])
    qs = q * (cs * D)
    ls = jnp.where(lo_inf, -big, jnp.minimum(jnp.maximum(E * l, -big), big))
    us = jnp.where(hi_inf, big, jnp.minimum(jnp.maximum(E * u, -big), big))
    is_free = lo_inf & hi_inf
    is_eq = (us - ls < _a.RHO_TOL) & ~is_free

    # --- initial iterate (warm start; zeros for a cold one) --------------------------------
    wz, wy, wx = wz_ref[...], wy_ref[...], wx_ref[...]
    z = jnp.where(_fin(wz), wz, 0.0) * E
    y = jnp.where(_fin(wy), wy, 0.0) * cs / E
    z = jnp.minimum(jnp.maximum(z, ls), us)
    xc = jnp.where(_fin(wx), wx, 0.0) / D
    rho = jnp.max(rho_ref[...])          # the wrapper broadcasts the per-QP ρ over the row
    rho_vec = jnp.where(is_free, float(cfg.rho_min), jnp.where(is_eq, cfg.rho_eq_scale * rho, rho))

    # --- factor: K = P + σI + Aᵀ diag(ρ) A, L = chol(K), X = L⁻¹ (admm._factor) -----------
    K0 = Ps + jnp.dot((As * rho_vec[:, None]).T, As, precision=HIGHEST)
    kmax = jnp.max(jnp.sum(jnp.abs(K0), axis=1))
    sig = jnp.maximum(kmax / cfg.max_cond, float(cfg.sigma))
    sig = jnp.where(_fin(sig), sig, float(cfg.sigma))
    eyeN = (rN == cN).astype(jnp.float32)
    K = K0 + sig * eyeN
    pad_diag = ((rN == cN) & (rN >= n)).astype(jnp.float32)   # padded columns: K = σ there

    def chol(j, c):          # right-looking Cholesky, column j
        Kw, L = c
        colj = jnp.sum(jnp.where(cN == j, Kw, 0.0), axis=1)
        d = jnp.sum(jnp.where(iN == j, colj, 0.0))
        lj = jnp.where(iN >= j, colj / jnp.sqrt(d), 0.0)
        return Kw - lj[:, None] * lj[None, :], L + jnp.where(cN == j, lj[:, None], 0.0)

    _, L = jax.lax.fori_loop(0, n, chol, (K, pad_diag * jnp.sqrt(sig)))
    bad = ~_allf(_fin(L))
    dK = jnp.sqrt(jnp.maximum(jnp.abs(jnp.sum(K * eyeN, axis=1)), sig))
    dK = jnp.where(_fin(dK), dK, 1.0)
    L = jnp.where(bad, eyeN * dK[None, :], L)

    # Forward substitution on [Aᵀ, I] together, as admm._factor's one triangular solve: row i of
    # Bt = L⁻¹Aᵀ and of X = L⁻¹. Bt by substitution, not as X·Aᵀ: that product of the explicit
    # inverse carried ~3x the float32 error of the XLA path into S (tests/test_qp_fused.py).
    rNM = jax.lax.broadcasted_iota(jnp.int32, (N, M), 0)
    cMN = jax.lax.broadcasted_iota(jnp.int32, (M, N), 1)

    def tri_inv(i, c):
        X, Bt = c
        Li = jnp.sum(jnp.where(rN == i, L, 0.0), axis=0)
        dii = jnp.sum(jnp.where(iN == i, Li, 0.0))
        Lm = jnp.where(iN < i, Li, 0.0)
        row_x = ((iN == i).astype(jnp.float32) - mtv(X, Lm)) / dii
        row_b = (jnp.sum(jnp.where(cMN == i, As, 0.0), axis=1) - mtv(Bt, Lm)) / dii
        return jnp.where(rN == i, row_x[None, :], X), jnp.where(rNM == i, row_b[None, :], Bt)

    # padded rows (i >= n): X = σ^-1/2 on the diagonal, Bt = 0 (the padded columns of A are 0)
    X, Bt = jax.lax.fori_loop(0, n, tri_inv, (pad_diag / jnp.sqrt(sig), (rNM < 0).astype(jnp.float32)))
    S = jnp.dot(Bt.T, Bt, precision=HIGHEST)           # (M, M)  A K⁻¹ Aᵀ

    def set_q(xc):
        b = mv(X, qs - sig * xc)                       # L⁻¹ q_eff
        return b, -mtv(Bt, b)                          # c = -A K⁻¹ q_eff

    def x_from_w(w, b):                                # x̃ = L⁻ᵀ (L⁻¹Aᵀ w - b)
        return mtv(X, mv(Bt, w) - b)

    # --- ADMM (admm._admm_loop), segments separated by proximal-centre refreshes ----------
    b, _ = set_q(xc)
    z, y, y_prev, b = _segments(S, Bt, X, qs, sig, rho_vec, ls, us, z, y, b,
                                cfg.iters, cfg.prox_every, cfg.alpha)
    xs = x_from_w(rho_vec * z - y, b)

    # --- primal infeasibility certificate (OSQP is_primal_infeasible, scaled data) --------
    P0, A0 = load_pa()                                 # unscaled (sanitised) data
    q0 = jnp.where(_fin(q_ref[...]), q_ref[...], 0.0)
    dy = y - y_prev
    ndy = _amax(dy)
    dyn = dy / jnp.maximum(ndy, _a.DIVISION_TOL)
    atdy = _amax(mtv(A0, E * dyn))                     # = |D⁻¹ Āᵀ dy| unscaled by columns
    inf = float("inf")
    zeros_M = ones_M - ones_M
    sup = jnp.sum(jnp.where(hi_inf, jnp.where(dyn > 0, inf, zeros_M), us * jnp.maximum(dyn, 0.0))
                  + jnp.where(lo_inf, jnp.where(dyn < 0, inf, zeros_M), ls * jnp.minimum(dyn, 0.0)))
    pinf = (ndy > 1e-6) & (atdy < cfg.eps_prim_inf) & (sup < -cfg.eps_prim_inf)

    # --- unscale, make finite, residuals on the unscaled data -----------------------------
    x = D * xs
    zu = z / E
    yu = E * y / cs
    fin_out = _allf(_fin(x)) & _allf(_fin(zu)) & _allf(_fin(yu))
    x = jnp.minimum(jnp.maximum(jnp.where(_fin(x), x, 0.0), -big), big)
    zu = jnp.minimum(jnp.maximum(jnp.where(_fin(zu), zu, 0.0), l), u)
    yu = jnp.minimum(jnp.maximum(jnp.where(_fin(yu), yu, 0.0), -big), big)
    Ax = mv(A0, x)
    Px = mv(P0, x)
    Aty = mtv(A0, yu)
    prim = _amax(Ax - zu)
    dual = _amax(Px + q0 + Aty)
    prim = jnp.where(_fin(prim), prim, big)
    dual = jnp.where(_fin(dual), dual, big)
    eps_p = cfg.eps_abs + cfg.eps_rel * jnp.maximum(_amax(Ax), _amax(zu))
    eps_d = cfg.eps_abs + cfg.eps_rel * jnp.maximum(jnp.maximum(_amax(Px), _amax(Aty)), _amax(q0))

    x_ref[...] = x
    z_ref[...] = zu
    y_ref[...] = yu
    iS = jax.lax.broadcasted_iota(jnp.int32, (_NSTAT,), 0)
    vals = ((ST_PRIM, prim), (ST_DUAL, dual), (ST_EPS_P, eps_p), (ST_EPS_D, eps_d),
            (ST_FBAD, bad.astype(jnp.float32)), (ST_PINF, pinf.astype(jnp.float32)),
            (ST_FIN_OUT, fin_out.astype(jnp.float32)), (ST_FIN_IN, fin_in.astype(jnp.float32)),
            (ST_INVERTED, inverted.astype(jnp.float32)), (ST_RHO, rho))
    st = (iS < 0).astype(jnp.float32)                # traced zeros
    for k, v in vals:
        st = jnp.where(iS == k, v, st)
    st_ref[...] = st


def _pad(a, shape, value=0.0):
    """Zero-pad (or `value`-pad) the trailing axes of a batch to the kernel's tile `shape`, as float32."""
    widths = [(0, 0)] + [(0, s - d) for s, d in zip(shape, a.shape[1:])]
    a = a.astype(jnp.float32)
    return jnp.pad(a, widths, constant_values=value) if any(w for _, w in widths) else a


@functools.lru_cache(maxsize=None)
def _has_gpu_backend() -> bool:
    return jax.default_backend() == "gpu"


def _program_specs(warps, interpret):
    """One program per QP at `warps` Triton warps: (interpret, vector BlockSpec, matrix BlockSpec,
    pallas_call kwargs)."""
    from jax.experimental import pallas as pl

    if interpret is None:
        interpret = not _has_gpu_backend()
    vec = lambda k: pl.BlockSpec((None, k), lambda i: (i, 0))            # noqa: E731
    mat = lambda r, c: pl.BlockSpec((None, r, c), lambda i: (i, 0, 0))   # noqa: E731
    kw = {}
    if not interpret:
        from jax.experimental.pallas import triton as plt
        kw["compiler_params"] = plt.CompilerParams(num_warps=warps, num_stages=1)
    return interpret, vec, mat, kw


def fused_call(P, q, A, l, u, wx, wz, wy, rho, settings, max_cond, interpret=None):
    """Run the fused kernel on flat float32 batches: P (B,n,n), q (B,n), A (B,m,n), l/u (B,m),
    warm wx (B,n), wz/wy (B,m) (zeros = cold), rho (B,).

    Returns x (B,n), z (B,m), y (B,m) (unscaled, finite) and a (B, 16) statistics array
    (columns ST_*). `interpret` None: compiled on a GPU, Pallas' interpreter elsewhere.
    """
    from jax.experimental import pallas as pl

    Bn, n = q.shape
    m = l.shape[-1]
    N, M = padded_sizes(n, m)
    big = jnp.float32(settings.inf_bound)
    f32 = jnp.float32

    args = (_pad(P, (N, N)), _pad(q, (N,)), _pad(A, (M, N)), _pad(l, (M,), -big), _pad(u, (M,), big),
            _pad(wx, (N,)), _pad(wz, (M,)), _pad(wy, (M,)),
            jnp.broadcast_to(rho.astype(f32)[:, None], (Bn, _NSTAT)))
    interpret, vec, mat, kw = _program_specs(settings.pallas_warps, interpret)
    # the kernel reads its static numbers off the (frozen) settings, with the resolved cond cap
    kernel = functools.partial(_kernel, n=n, m=m, cfg=dataclasses.replace(settings, max_cond=float(max_cond)))
    x, z, y, st = pl.pallas_call(
        kernel,
        out_shape=(jax.ShapeDtypeStruct((Bn, N), f32), jax.ShapeDtypeStruct((Bn, M), f32),
                   jax.ShapeDtypeStruct((Bn, M), f32), jax.ShapeDtypeStruct((Bn, _NSTAT), f32)),
        grid=(Bn,),
        in_specs=[mat(N, N), vec(N), mat(M, N), vec(M), vec(M), vec(N), vec(M), vec(M), vec(_NSTAT)],
        out_specs=(vec(N), vec(M), vec(M), vec(_NSTAT)),
        interpret=interpret,
        name="mjx_loco_qp_warm",
        **kw,
    )(*args)
    return x[:, :n], z[:, :m], y[:, :m], st


# ------------------------------------------------------------------------------------------
# The ADMM iterations alone as one kernel per QP (QPSettings.loop="pallas").
#
# Why: on an H100 (session 8, BENCHMARKS.md) XLA's setup stages are fast batched ops, but its
# 50-iteration loop takes 361 ns per QP: each iteration is a launch chain that streams S
# (15.3 kB at m = 58) from HBM, 2.1 TB/s. The whole-solve kernel above keeps S on chip and took
# 2.6 ns per QP-iteration against XLA's 5.6 on the H200 (session 7, by iteration count), but its
# serial setup loops make it no faster overall. This kernel takes the XLA setup's products
# (S, L⁻¹Aᵀ, L⁻¹, c, b) and runs only the loop, with the same proximal refreshes: one read of
# ~35 kB per QP, then arithmetic. Prediction before timing: ~130-190 ns per QP for 50 iterations
# (H100), so ~170 ns saved of the controller's ~600. Measured (H100, experiments/setup_breakdown.py,
# 16384 QPs): 174.7 ns at n 50 / m 58 with 16 warps (session 9); at the controller's n 38 / m 42,
# 191.6 ns with 16 warps and 103.4 with 2 warps and the paired matvec (session 10, the
# controller's setting since). Session 22's column padding and chunked refresh (below), timed
# alternately in one call (session 27, H100): 82-92 ns against 105-107 before them.

# Rows of L⁻¹ and L⁻¹Aᵀ per chunk of the loop kernel's refresh: 8 × 64 floats, 8 registers a thread
# at 2 warps. ptxas, 2 warps, n 38 / m 42: 128 registers at 8 rows and at 4, 148 at 16, 168 at 32.
_REFRESH_ROWS = 8


def _loop_kernel(S_ref, Bt_ref, X_ref, qs_ref, xc_ref, z_ref, y_ref, rv_ref, l_ref, u_ref, sig_ref,
                 zo_ref, yo_ref, ypo_ref, xo_ref, *, n, m, big, iters, prox_every, alpha, sym, widths=None):
    """The loop kernel: `iters` iterations from the XLA setup's S, L⁻¹Aᵀ, L⁻¹, with the proximal
    refreshes of _segments in a form that holds neither L⁻¹Aᵀ nor L⁻¹ in registers.

    Why (session 22): ptxas gave the loop alone 125 registers a thread (2 warps) and the kernel
    with a whole-tile refresh 207, so the refresh set how many programs share an SM (4 at 207,
    8 at ≤ 128) in a kernel that is bound by latency (BENCHMARKS.md). Here the refresh streams
    L⁻¹ and L⁻¹Aᵀ through in chunks of _REFRESH_ROWS rows, in rolled loops (a dynamic chunk index,
    so no load is hoisted ahead of its chunk): 128 registers. Every product contracts over the
    chunk's rows or yields them, so no register vector is sliced. It carries p = L⁻ᵀ b, not b:
      x_c = L⁻ᵀ (L⁻¹Aᵀ w - b) = Σ_k X_kᵀ (Bt_k w) - p,
      b_k = X_k (q - σ x_c),  p = Σ_k X_kᵀ b_k,  c = -Σ_k Bt_kᵀ b_k,
    for row chunks X_k of X = L⁻¹ and Bt_k of Bt = L⁻¹Aᵀ.

    Since session 28 the first b comes from the initial proximal centre (xc_ref) here, and the
    last x̃ (the same sum as x_c, from the final z, y) goes out in xo_ref: XLA computed both
    before, as separate batched matvecs (3 of the warm solve's 7 matvec fusions on an H100).

    widths (QPSettings.narrow_cols): the true column counts of S, L⁻¹Aᵀ and L⁻¹ when they are
    narrower than their tiles (each ≥ m or n, a multiple of 4 so rows stay 16-byte aligned and the
    loads 4-wide); their columns past those are masked, read as 0. None: the arrays are the tiles'
    width (loop_call padded them)."""
    from jax.experimental import pallas as pl
    from jax.experimental.pallas import triton as plt

    # Each block is a power-of-2 tile, and its rows past the array's true n or m are masked: not
    # read, and set to the padding's value (0; or ρ = 1 and ±big for the free padded rows; loop_call)
    rows = lambda shape, k, r0=0: jax.lax.broadcasted_iota(jnp.int32, shape, 0) + r0 < k    # noqa: E731
    ld = lambda ref, k, other=0.0: plt.load(ref, mask=rows(ref.shape, k), other=other)       # noqa: E731
    wS, wB, wX = widths or (S_ref.shape[-1], Bt_ref.shape[-1], X_ref.shape[-1])

    def cols(mask, w):                   # and the columns past the array's width w (narrow_cols)
        if w >= mask.shape[-1]:
            return mask
        return mask & (jax.lax.broadcasted_iota(jnp.int32, mask.shape, mask.ndim - 1) < w)
    qs = ld(qs_ref, n)
    z, y = ld(z_ref, m), ld(y_ref, m)
    rho_vec, ls, us = ld(rv_ref, m, 1.0), ld(l_ref, m, -big), ld(u_ref, m, big)
    sig = jnp.max(sig_ref[...])          # the wrapper broadcasts the per-QP σ over the row
    S = plt.load(S_ref, mask=cols(rows(S_ref.shape, m), wS), other=0.0)
    mv, mtv = _kmv, _kmtv

    C = _REFRESH_ROWS
    # Chunks past the true n are all padding: skipped. The trip count must not be a compile-time
    # constant: LLVM would unroll the chunk loops and ptxas would then issue every chunk's loads
    # at once (194 registers at 2 warps instead of 128). Adding program_id >> 30 keeps it
    # uniform across the program and unknown to the compiler; it is 0 below 2^30 QPs, and a
    # further chunk would be all masked rows anyway.
    n_chunks = -(-n // C) + jax.lax.shift_right_logical(pl.program_id(0), 30)
    zeros_N, zeros_M = qs - qs, rho_vec - rho_vec      # traced zeros (loop carries must be IR values)

    def chunk(ref, k):                   # rows kC .. kC + C - 1 of a matrix (or vector) block
        sub = ref.at[pl.ds(k * C, C)]
        w = wX if ref is X_ref else wB
        return plt.load(sub, mask=cols(rows(sub.shape, n, k * C), w), other=0.0)

    def with_b(r):
        """(p, c) from b = L⁻¹ r, chunk by chunk: b_k = X_k r, p = Σ X_kᵀ b_k, c = -Σ Bt_kᵀ b_k."""
        def body(k, acc):
            p, c = acc
            bk = mv(chunk(X_ref, k), r)
            return p + mtv(chunk(X_ref, k), bk), c - mtv(chunk(Bt_ref, k), bk)
        return jax.lax.fori_loop(0, n_chunks, body, (zeros_N, zeros_M))

    def x_of(z, y, p):                   # x̃ = L⁻ᵀ (L⁻¹Aᵀ w - b), w = ρ∘z - y
        w = rho_vec * z - y
        return jax.lax.fori_loop(0, n_chunks, lambda k, a: a + mtv(chunk(X_ref, k), mv(chunk(Bt_ref, k), w)),
                                 zeros_N) - p

    def refresh(carry):
        z, y, yp, p, _ = carry
        p, c = with_b(qs - sig * x_of(z, y, p))
        return z, y, yp, p, c

    p, c = with_b(qs - sig * ld(xc_ref, n))
    z, y, y_prev, p, _ = _schedule(_runner(S, rho_vec, ls, us, alpha, sym), refresh, (z, y, y, p, c),
                                   iters, prox_every)
    for ref, v in ((zo_ref, z), (yo_ref, y), (ypo_ref, y_prev)):
        plt.store(ref, v, mask=rows(ref.shape, m))
    plt.store(xo_ref, x_of(z, y, p), mask=rows(xo_ref.shape, n))


def _loop_kernel_eq(S_ref, Bt_ref, X_ref, qs_ref, xc_ref, z_ref, y_ref, rv_ref, l_ref, u_ref, sig_ref, b_ref,
                    a_ref, zo_ref, yo_ref, ypo_ref, xo_ref, lo_ref, st_ref, *, n, k, mi, big, iters, prox_every,
                    alpha, sym, widths):
    """The loop kernel with the first k rows kept exactly in every x-update (QPSettings.eq_rows): the
    iterations run on the other mi rows, with S' = Bt'ᵀBt' (Bt' = Bt_in − Bt_e X_eᵀT1, T1 = X_e S_ei,
    X_e = chol(S_ee)⁻¹), from the factor's full S, L⁻¹Āᵀ and L⁻¹ (admm._eliminate's algebra, made
    here in registers).

    With w = ρ∘z − y on the mi rows, the x-update's multiplier of Ēx = b̄ is
    λ = S_ee⁻¹(S_ei w + c_e − b̄) = X_eᵀ(T1 w + h), h = X_e(c_e − b̄), where c = −(L⁻¹Āᵀ)ᵀb over all
    rows (b = L⁻¹(q − σx_c), c_e its first k entries). Then z̃ = S' w + c_in − T1ᵀh on the mi rows, and
    x̃ = L⁻ᵀ(L⁻¹Ā_inᵀw − L⁻¹Ēᵀλ − b). So the refresh makes (p = L⁻ᵀb, c' = c_in − T1ᵀh, h) in one chunk
    pass as _loop_kernel's does (L⁻¹Āᵀ's chunks loaded as their k and mi column blocks), and x̃ takes
    one pass with λ; nothing projected is ever written. The final x̃ gets one step of iterative
    refinement on Ēx = b̄ from Ā's first k rows (a_ref): the elimination's float32 rounding,
    ε·cond(S_ee)·‖x‖, leaves |Ēx̃ − b̄| ~1e-3 without it (admm._factor_and_iterate's restore does the
    same on XLA's loop). Outputs also λ (the equality rows' y) and a stats row [S_ee not
    numerically positive definite]. The rest is _loop_kernel's (its docstring)."""
    from jax.experimental import pallas as pl
    from jax.experimental.pallas import triton as plt

    rows = lambda shape, kk, r0=0: jax.lax.broadcasted_iota(jnp.int32, shape, 0) + r0 < kk   # noqa: E731
    ld = lambda ref, kk, other=0.0: plt.load(ref, mask=rows(ref.shape, kk), other=other)      # noqa: E731
    KT, MT = b_ref.shape[-1], z_ref.shape[-1]
    wS, wB, wX = widths

    qs = ld(qs_ref, n)
    z, y = ld(z_ref, mi), ld(y_ref, mi)
    rho_vec, ls, us = ld(rv_ref, mi, 1.0), ld(l_ref, mi, -big), ld(u_ref, mi, big)
    beq = ld(b_ref, k)
    sig = jnp.max(sig_ref[...])          # the wrapper broadcasts the per-QP σ over the row
    # S_ee's Cholesky-inverse, T1 and S' (IEEE float32 in registers, once)
    See = _get(S_ref, 0, 0, k, k, KT, KT)
    eye = jax.lax.broadcasted_iota(jnp.int32, (KT, KT), 0) == jax.lax.broadcasted_iota(jnp.int32, (KT, KT), 1)
    dmax = jnp.max(jnp.abs(jnp.sum(jnp.where(eye, See, 0.0), axis=1)))
    Xe = _leaf_inv_chol(See, k, dmax * float(jnp.finfo(jnp.float32).eps))   # as admm._eliminate's shift
    d2 = jnp.max(jnp.square(jnp.sum(jnp.where(eye, Xe, 0.0), axis=1)))        # admm._eq_pivot_bad
    bad = (_allf(_fin(Xe)) < 0.5) | (d2 * dmax * (EQ_PIVOT_MIN * float(jnp.finfo(jnp.float32).eps)) > 1.0)
    Xe = jnp.where(bad, 0.0, Xe)
    T1 = _dot(Xe, _get(S_ref, 0, k, k, min(mi, wS - k), KT, MT))
    mv, mtv = _kmv, _kmtv

    C = _REFRESH_ROWS
    n_chunks = -(-n // C) + jax.lax.shift_right_logical(pl.program_id(0), 30)   # see _loop_kernel
    zeros_N, zeros_M, zeros_K = qs - qs, rho_vec - rho_vec, beq - beq

    def chunk(ref, kk, c0=0, nc=None, width=None, C=C):
        """Rows kk·C .. kk·C + C − 1 of a matrix block, its columns c0 .. c0 + nc − 1 in a (C, width)
        tile (width: the block's), zero past them and past the array's width."""
        w = (wX if ref is X_ref else wB) - c0
        nc = w if nc is None else min(nc, w)
        tile = (C, ref.shape[-1] if width is None else width)
        cmask = jax.lax.broadcasted_iota(jnp.int32, tile, 1) < nc
        return plt.load(ref.at[pl.ds(kk * C, C), pl.ds(c0, tile[1])], mask=rows(tile, n, kk * C) & cmask,
                        other=0.0)

    # S' = Bt'ᵀBt' with Bt' = Bt_in − Bt_e G, G = X_eᵀT1 = S_ee⁻¹S_ei (admm._eliminate's form), by
    # 16-row chunks (Triton's dots need 16): S_ii − T1ᵀT1 is the same matrix, but it cancels
    # (cond(S_ee) ~1e4 on the controller's QPs); in XLA's elimination it gave a 1.5× larger median
    # error on 128 controller QPs (docs/bench/cpu-s39/schur_screen_*.txt), and in this kernel
    # errors several times XLA's form's on some of the GPU program's QPs (session 39)
    G = _dot_t(Xe, T1)
    C16 = 16

    def gram(kk, acc):
        D = chunk(Bt_ref, kk, k, mi, MT, C=C16) - _dot(chunk(Bt_ref, kk, 0, k, KT, C=C16), G)
        return acc + _dot_t(D, D)
    n16 = -(-n // C16) + jax.lax.shift_right_logical(pl.program_id(0), 30)
    S = jax.lax.fori_loop(0, n16, gram, jnp.zeros((MT, MT), jnp.float32))

    def with_b(r):
        """(p, c', h) from b = L⁻¹ r: b_k = X_k r, p = Σ X_kᵀ b_k, c = −Σ Bt_kᵀ b_k by column block."""
        def body(kk, acc):
            p, ce, ci = acc
            Xk = chunk(X_ref, kk)
            bk = mv(Xk, r)
            return (p + mtv(Xk, bk), ce - mtv(chunk(Bt_ref, kk, 0, k, KT), bk),
                    ci - mtv(chunk(Bt_ref, kk, k, mi, MT), bk))
        p, ce, ci = jax.lax.fori_loop(0, n_chunks, body, (zeros_N, zeros_K, zeros_M))
        h = mv(Xe, ce - beq)
        return (p, h), ci - mtv(T1, h)

    def x_of(z, y, ph):                  # x̃ = L⁻ᵀ(L⁻¹Ā_inᵀ w − L⁻¹Ēᵀ λ − b), and λ
        p, h = ph
        w = rho_vec * z - y
        lam = mtv(Xe, mv(T1, w) + h)
        x = jax.lax.fori_loop(
            0, n_chunks, lambda kk, a: a + mtv(chunk(X_ref, kk), mv(chunk(Bt_ref, kk, k, mi, MT), w)
                                               - mv(chunk(Bt_ref, kk, 0, k, KT), lam)), zeros_N) - p
        return x, lam

    def refresh(carry):
        z, y, yp, ph, _ = carry
        ph, c = with_b(qs - sig * x_of(z, y, ph)[0])
        return z, y, yp, ph, c

    ph, c = with_b(qs - sig * ld(xc_ref, n))
    z, y, y_prev, ph, _ = _schedule(_runner(S, rho_vec, ls, us, alpha, sym), refresh, (z, y, y, ph, c),
                                   iters, prox_every)
    for ref, v in ((zo_ref, z), (yo_ref, y), (ypo_ref, y_prev)):
        plt.store(ref, v, mask=rows(ref.shape, mi))
    x, lam = x_of(z, y, ph)
    # refinement: r = b̄ − Ēx̃, t = S_ee⁻¹r, x̃ += K⁻¹Ēᵀt = L⁻ᵀ(L⁻¹Ēᵀ)t, λ −= t
    NT = xo_ref.shape[-1]
    t = mtv(Xe, mv(Xe, beq - mv(_get(a_ref, 0, 0, k, n, KT, NT), x)))
    x = x + jax.lax.fori_loop(
        0, n_chunks, lambda kk, a: a + mtv(chunk(X_ref, kk), mv(chunk(Bt_ref, kk, 0, k, KT), t)), zeros_N)
    lam = lam - t
    plt.store(xo_ref, x, mask=rows(xo_ref.shape, n))
    plt.store(lo_ref, lam, mask=rows(lo_ref.shape, k))
    iS = jax.lax.broadcasted_iota(jnp.int32, st_ref.shape, 0)
    st_ref[...] = jnp.where(iS == 0, bad.astype(jnp.float32), 0.0)


def loop_call(S, Bt, Linv, qs, xc, z, y, rho_vec, ls, us, sig, settings, interpret=None, narrow=False, eq=None):
    """`settings.iters` ADMM iterations (with the proximal refresh every `prox_every`, no ρ
    updates) on flat float32 batches of admm._factor's products: S (B,m,m) or (B,M,M), Bt = L⁻¹Aᵀ
    (B,n,m) or (B,n,M) (zero past m: a scale kernel's pad_rows, then there is nothing to pad),
    Linv (B,n,n), the scaled q (B,n), the initial proximal centre x_c (B,n), the scaled iterate
    z, y (B,m), rho_vec, ls, us (B,m), σ (B,). Returns (z, y, y_prev, x̃) as admm._solve_flat's
    loop and its x̃ = K⁻¹(Aᵀ(ρ∘z - y) - q_eff) leave them (x̃ scaled, like z and y).
    `interpret` None: compiled on a GPU, Pallas' interpreter elsewhere.

    Padding (session 22): the wrapper pads only the matrices' columns, to the tiles' power-of-2
    widths, with zeros (S to (m, M), L⁻¹Aᵀ to (n, M), L⁻¹ to (n, N)). Their rows, and the vectors,
    go in unpadded: each program's block is the whole tile, and the kernel masks the rows past the
    true n or m. Two reasons:
    - Bytes. At n 38 / m 42 the pad pass writes 30 kB per QP instead of the 48 kB of 64 × 64
      tiles, and each read of a matrix is 10 kB, not 16 kB. (The kernel reads S once, then L⁻¹Aᵀ
      and L⁻¹ once at the start and twice per refresh, in row chunks: _loop_kernel.)
    - The rows stay 16-byte aligned. Masking the columns too (no pad pass at all) made Triton pick
      2-wide loads and a layout whose loop body had 112 shuffles per pair of iterations, against
      72 before. This form has 56 shuffles, 350 instructions against 409, and 207 registers
      against 254 (ptxas for sm_90 via experiments/triton_offline.py; BENCHMARKS.md, session 22).
    On an H100 (session 27) this form ran the loop stage in 82-92 ns per QP against 105-107 for
    64 × 64 operands (setup_breakdown, blocked call by call).

    narrow (QPSettings.narrow_cols): S, Bt and Linv go in as they are, their widths between m (or n)
    and the tile's and multiples of 4 (the factor's kernels write them so); the kernel masks the
    columns past those widths instead of reading zero columns.

    eq (QPSettings.eq_rows): None, or (k, b̄ (B,k), Ā (B,≥k,n)): the first k of S's and Bt's m rows
    and columns are equalities kept exactly (_loop_kernel_eq; Ā's first k rows, the scaled QP's,
    for the final refinement); z, y, rho_vec, ls, us are then the other m − k rows' only, and the
    call returns (z, y, y_prev, x̃, λ (B,k), bad (B,)), λ the equality rows' y."""
    if eq is not None:
        return _loop_call_eq(S, Bt, Linv, qs, xc, z, y, rho_vec, ls, us, sig, settings, interpret, narrow, eq)
    from jax.experimental import pallas as pl

    Bn, n = qs.shape
    m = ls.shape[-1]
    N, M = padded_sizes(n, m)
    f32 = jnp.float32
    big = float(settings.inf_bound)

    # padded rows (masked in the kernel): free (±big), ρ = 1, S = 0 there, so their z and y
    # stay 0; padded columns: 0
    widths = None
    if narrow:
        widths = (S.shape[-1], Bt.shape[-1], Linv.shape[-1])
        for name, w, lo, hi in (("S", widths[0], m, M), ("Bt", widths[1], m, M), ("Linv", widths[2], n, N)):
            if not (lo <= w <= hi and (w % 4 == 0 or w == lo)):
                raise ValueError(f"loop_call(narrow=True): {name} has {w} columns; need a multiple of 4 "
                                 f"in [{lo}, {hi}] (or exactly {lo})")
        mats = (S.astype(f32), Bt.astype(f32), Linv.astype(f32))
    else:
        mats = (_pad(S, (S.shape[1], M)), _pad(Bt, (n, M)), _pad(Linv, (n, N)))
    args = (mats
            + tuple(a.astype(f32) for a in (qs, xc, z, y, rho_vec, ls, us))
            + (jnp.broadcast_to(sig.astype(f32)[:, None], (Bn, _NSTAT)),))
    interpret, vec, mat, kw = _program_specs(settings.pallas_warps, interpret)
    kernel = functools.partial(_loop_kernel, n=n, m=m, big=big, iters=int(settings.iters),
                               prox_every=int(settings.prox_every), alpha=float(settings.alpha),
                               sym=settings.matvec == "symmetric", widths=widths)
    return pl.pallas_call(
        kernel,
        out_shape=(jax.ShapeDtypeStruct((Bn, m), f32), jax.ShapeDtypeStruct((Bn, m), f32),
                   jax.ShapeDtypeStruct((Bn, m), f32), jax.ShapeDtypeStruct((Bn, n), f32)),
        grid=(Bn,),
        in_specs=[mat(M, M), mat(N, M), mat(N, N), vec(N), vec(N), vec(M), vec(M), vec(M), vec(M), vec(M),
                  vec(_NSTAT)],
        out_specs=(vec(M), vec(M), vec(M), vec(N)),
        interpret=interpret,
        name="mjx_loco_qp_loop",
        **kw,
    )(*args)


def _loop_call_eq(S, Bt, Linv, qs, xc, z, y, rho_vec, ls, us, sig, settings, interpret, narrow, eq):
    """loop_call with eq = (k, b̄): _loop_kernel_eq on the factor's full S (B,m,·), Bt (B,n,·), Linv."""
    from jax.experimental import pallas as pl

    k, beq, Aeq = eq
    Bn, n = qs.shape
    mi = ls.shape[-1]
    m = k + mi                    # S may have more rows: zero rows up to the tile (scale_call's pad_rows)
    if not (0 < k and m <= S.shape[-2]):
        raise ValueError(f"loop_call(eq): k={k} equality rows and {mi} others, S has {S.shape[-2]} rows; need "
                         f"0 < k and k + {mi} <= {S.shape[-2]}")
    N, M = padded_sizes(n, m)
    KT, MT = _pow2(k), _pow2(mi)
    # the kernel reads the inequality rows' (MT, MT) tile at offset k: the block must hold k + MT
    # (as M does for the controller's 14 + 32 ≤ 64; past the arrays' widths the loads are masked)
    SM = max(M, _pow2(k + MT))
    f32 = jnp.float32
    big = float(settings.inf_bound)
    if narrow:
        mats = (S.astype(f32), Bt.astype(f32), Linv.astype(f32))
    else:
        mats = (_pad(S, (S.shape[-2], M)), _pad(Bt, (n, M)), _pad(Linv, (n, N)))
    widths = tuple(a.shape[-1] for a in mats)
    args = (mats
            + tuple(a.astype(f32) for a in (qs, xc, z, y, rho_vec, ls, us))
            + (jnp.broadcast_to(sig.astype(f32)[:, None], (Bn, _NSTAT)), beq.astype(f32), Aeq.astype(f32)))
    interpret, vec, mat, kw = _program_specs(settings.pallas_warps, interpret)
    kernel = functools.partial(_loop_kernel_eq, n=n, k=k, mi=mi, big=big, iters=int(settings.iters),
                               prox_every=int(settings.prox_every), alpha=float(settings.alpha),
                               sym=settings.matvec == "symmetric", widths=widths)
    sd = lambda *s: jax.ShapeDtypeStruct((Bn,) + s, f32)      # noqa: E731
    zo, yo, ypo, xo, lam, st = pl.pallas_call(
        kernel,
        out_shape=(sd(mi), sd(mi), sd(mi), sd(n), sd(k), sd(_NSTAT)),
        grid=(Bn,),
        in_specs=[mat(SM, SM), mat(N, SM), mat(N, N), vec(N), vec(N), vec(MT), vec(MT), vec(MT), vec(MT), vec(MT),
                  vec(_NSTAT), vec(KT), mat(_pow2(Aeq.shape[-2]), N)],
        out_specs=(vec(MT), vec(MT), vec(MT), vec(N), vec(KT), vec(_NSTAT)),
        interpret=interpret,
        name="mjx_loco_qp_loop_eq",
        **kw,
    )(*args)
    return zo, yo, ypo, xo, lam, st[:, 0] > 0.5


# ------------------------------------------------------------------------------------------
# The sanitising and the equilibration as one kernel per QP (QPSettings.scale="pallas").
#
# Why (session 29): in the controller's warm solve on an H100 (16384 QPs, n 38, m 42; session 28's
# trace, experiments/warm_gap.py) XLA runs admm._ruiz's one warm-started step as ~8 kernels that
# read P and A four times between them (the row norms of P before and after the step, the column
# and the row norms of A: a column reduction over A alone took 150 µs) and then write the scaled
# P, A (and ρ∘A for the K gemm): ~0.5 ms of the 3.56. A program here loads its P and A once
# (12 kB), does the norms and every Ruiz step in registers, and writes the scaled P̄, Ā, q̄ and the
# scaling: ~25 kB a QP, ~0.15 ms at the card's bandwidth. Prediction before timing (METHOD.md):
# the warm solve −0.3 ms (±0.1) at 16384 QPs on an H100. Measured (session 29, BENCHMARKS.md): −0.21 ms
# on an H200, alternated with XLA's passes in one process; the kernel itself took 196 µs there.

# Triton warps of the scale and residual kernels (speed only). 4: 64 × 64 tiles of P and A are 32 + 32
# registers a thread. On an H100 (session 29, docs/bench/h100-s29/) the warm solve took the same time
# at 2 warps (3.108 and 3.099 ms against 3.117 and 3.076 at 4, alternated in one call; BENCHMARKS.md).
_SCALE_WARPS = 4


def _mask2(r, c, R, C):
    """In a kernel: the (R, C) tile's entries in the first r rows and c columns (a matrix's true part)."""
    return ((jax.lax.broadcasted_iota(jnp.int32, (R, C), 0) < r)
            & (jax.lax.broadcasted_iota(jnp.int32, (R, C), 1) < c))


def _scale_kernel(*refs, n, m, iters, has_start, p_symmetric, m_out, rho_rows=None, k_out=None, emulate=False):
    """admm._solve_flat's sanitising of P, q, A and admm._ruiz (with its start scaling), for one QP.
    Writes P̄ = c·D P D, q̄ = c·D q, Ā = E A D, D, E, and a stats row [c, inputs finite, ...].
    rho_rows (ρ_eq, ρ_min, big, RHO_TOL): also ρ∘Ā, with the per-row ρ that admm._solve_flat makes
    from the scaled bounds (admm._rho_vector), from l, u (sanitised, clipped) and the QP's ρ.
    k_out (precision, σ, max_cond), with rho_rows: instead of P̄ and ρ∘Ā, K0 = P̄ + Āᵀdiag(ρ)Ā (in P̄'s
    place) with the guard's σ (stats column 2) and dK, as k_call makes them."""
    from jax.experimental.pallas import triton as plt

    if rho_rows is None:
        P_ref, q_ref, A_ref, d0_ref, e0_ref, c0_ref, Ps_ref, qs_ref, As_ref, d_ref, e_ref, st_ref = refs
    else:
        (P_ref, q_ref, A_ref, d0_ref, e0_ref, c0_ref, l_ref, u_ref, r_ref,
         Ps_ref, qs_ref, As_ref, d_ref, e_ref, st_ref, Ar_ref) = refs     # Ar_ref: ρ∘Ā, or dK (k_out)

    N, M = q_ref.shape[-1], e0_ref.shape[-1]
    iN = jax.lax.broadcasted_iota(jnp.int32, (N,), 0)
    iM = jax.lax.broadcasted_iota(jnp.int32, (M,), 0)

    mP, mA = _mask2(n, n, N, N), _mask2(m, n, M, N)
    P = plt.load(P_ref, mask=mP, other=0.0)           # the tile past the true n, m reads as 0
    A = plt.load(A_ref, mask=mA, other=0.0)
    q = plt.load(q_ref, mask=iN < n, other=0.0)
    fin_in = _allf(_fin(P)) & _allf(_fin(A)) & _allf(_fin(q))
    P = jnp.where(_fin(P), P, 0.0)
    A = jnp.where(_fin(A), A, 0.0)
    q = jnp.where(_fin(q), q, 0.0)
    if not p_symmetric:
        P = 0.5 * (P + P.T)

    def pos(v):          # a start scaling's non-finite or non-positive entries count as 1 (admm._ruiz)
        return jnp.where(_fin(v) & (v > 0.0), v, 1.0)

    ones_N = (iN >= 0).astype(jnp.float32)            # traced ones (loop carries must be IR values)
    ones_M = (iM >= 0).astype(jnp.float32)
    if has_start:
        # padded entries read as 1: they scale only the zero rows and columns of the tiles
        D = pos(plt.load(d0_ref, mask=iN < n, other=1.0))
        E = pos(plt.load(e0_ref, mask=iM < m, other=1.0))
        c = pos(jnp.max(c0_ref[...]))                 # the wrapper broadcasts c0 over the row
    else:
        D, E, c = ones_N, ones_M, jnp.max(ones_N)

    D, E, c = _ruiz_tiles(P, A, q, D, E, c, iters, n)
    Pb = P * (c * D[:, None] * D[None, :])
    if k_out is None:
        plt.store(Ps_ref, Pb, mask=mP)
    As = A * (E[:, None] * D[None, :])
    plt.store(As_ref, As, mask=_mask2(m_out, n, M, N))   # m_out > m: zero rows
    sig = 0.0
    if rho_rows is not None:
        # admm._solve_flat's ls, us, is_free, is_eq and admm._rho_vector, op for op (same rounding)
        rho_eq, rho_min, big, tol, zero_rows = rho_rows
        l = plt.load(l_ref, mask=iM < m, other=-big)
        u = plt.load(u_ref, mask=iM < m, other=big)
        lo_inf, hi_inf = l <= -big, u >= big
        ls = jnp.where(lo_inf, -big, jnp.clip(E * l, -big, big))
        us = jnp.where(hi_inf, big, jnp.clip(E * u, -big, big))
        is_free = lo_inf & hi_inf
        is_eq = (us - ls < tol) & ~is_free
        rho = jnp.max(r_ref[...])                      # the wrapper broadcasts ρ over the row
        rv = jnp.where(is_free, rho_min, jnp.where(is_eq, rho_eq * rho, rho))
        if zero_rows:    # QPSettings.eq_rows: those rows stay out of K
            rv = jnp.where(iM < zero_rows, 0.0, rv)
        if k_out is None:
            plt.store(Ar_ref, As * rv[:, None], mask=_mask2(m_out, n, M, N))
        else:
            precision, sigma, max_cond = k_out
            K = Pb + _dot_p(As, As * rv[:, None], 0, 0, precision, emulate)
            sig, dK = _k_guard(K, sigma, max_cond)
            plt.store(Ps_ref, K, mask=mP)
            plt.store(Ar_ref, dK, mask=iN < n)
    plt.store(qs_ref, q * (c * D), mask=iN < n)
    plt.store(d_ref, D, mask=iN < n)
    plt.store(e_ref, E, mask=iM < m)
    iS = jax.lax.broadcasted_iota(jnp.int32, st_ref.shape, 0)
    st_ref[...] = jnp.where(iS == 0, c, jnp.where(iS == 1, fin_in.astype(jnp.float32), jnp.where(iS == 2, sig, 0.0)))


def scale_call(P, q, A, start, iters, p_symmetric, interpret=None, pad_rows=False, rho_rows=None, k_out=None):
    """The scale kernel on flat float32 batches P (B,n,n), q (B,n), A (B,m,n); `start` None or
    (D0 (B,n), E0 (B,m), c0 (B,)) as admm._ruiz takes it. Returns (P̄, q̄, Ā, D, E, c, finite):
    admm._ruiz's outputs on admm._solve_flat's sanitised P, q, A (non-finite entries set to 0,
    P symmetrised unless `p_symmetric`), and whether P, q, A were all finite. The arrays go in and
    come out unpadded: each program's block is the power-of-2 tile, its rows and columns past the
    true n, m masked. `interpret` None: compiled on a GPU, Pallas' interpreter elsewhere.
    pad_rows: Ā comes out (B, M, n), its rows past m zero (M: the loop kernel's tile height).
    rho_rows: None, or (l, u, ρ (B,), ρ_eq scale, ρ_min, inf_bound, RHO_TOL[, k]) with l, u (B, m) as
    admm._solve_flat has sanitised and clipped them: then ρ∘Ā (shaped as Ā) is returned last, for
    K's gemm (admm._k_matrix), with ρ per row as admm._rho_vector makes it (0 on the first k rows:
    QPSettings.eq_rows).
    k_out: None, or (precision, σ, max_cond) with rho_rows (QPSettings.factor_k_in_scale): then the
    kernel makes admm._k_matrix's K0 = P̄ + Āᵀdiag(ρ)Ā, σ and dK itself (as k_call, with `precision`'s
    dots) and returns (K0, q̄, Ā, D, E, c, finite, σ, dK): K0 in P̄'s place, P̄ and ρ∘Ā not written."""
    from jax.experimental import pallas as pl

    Bn, n = q.shape
    m = A.shape[1]
    N, M = padded_sizes(n, m)
    f32 = jnp.float32
    if start is None:
        d0, e0, c0 = jnp.ones((Bn, n), f32), jnp.ones((Bn, m), f32), jnp.ones((Bn,), f32)
    else:
        d0, e0, c0 = (jnp.broadcast_to(jnp.asarray(v, f32), s) for v, s in zip(start, ((Bn, n), (Bn, m), (Bn,))))
    if k_out is not None and rho_rows is None:
        raise ValueError("scale_call: k_out needs rho_rows (the per-row ρ of K0)")
    interpret, vec, mat, kw = _program_specs(_SCALE_WARPS if k_out is None else _SCALE_K_WARPS[k_out[0]], interpret)
    rows_out = M if pad_rows else m
    consts, extra_in, extra_specs, extra_out, extra_ospec = None, (), [], (), ()
    if rho_rows is not None:
        l, u, rho, rho_eq, rho_min, big, tol, *zr = rho_rows
        consts = (float(rho_eq), float(rho_min), float(big), float(tol), int(zr[0]) if zr else 0)
        extra_in = (l.astype(f32), u.astype(f32), jnp.broadcast_to(rho.astype(f32)[:, None], (Bn, _NSTAT)))
        extra_specs = [vec(M), vec(M), vec(_NSTAT)]
        if k_out is None:
            extra_out, extra_ospec = (jax.ShapeDtypeStruct((Bn, rows_out, n), f32),), (mat(M, N),)
        else:
            extra_out, extra_ospec = (jax.ShapeDtypeStruct((Bn, n), f32),), (vec(N),)
    kout = None if k_out is None else (k_out[0], float(k_out[1]), float(k_out[2]))
    kernel = functools.partial(_scale_kernel, n=n, m=m, iters=int(iters), has_start=start is not None,
                               p_symmetric=bool(p_symmetric), m_out=rows_out, rho_rows=consts, k_out=kout,
                               emulate=bool(interpret))
    outs = pl.pallas_call(
        kernel,
        out_shape=(jax.ShapeDtypeStruct((Bn, n, n), f32), jax.ShapeDtypeStruct((Bn, n), f32),
                   jax.ShapeDtypeStruct((Bn, rows_out, n), f32), jax.ShapeDtypeStruct((Bn, n), f32),
                   jax.ShapeDtypeStruct((Bn, m), f32), jax.ShapeDtypeStruct((Bn, _NSTAT), f32)) + extra_out,
        grid=(Bn,),
        in_specs=[mat(N, N), vec(N), mat(M, N), vec(N), vec(M), vec(_NSTAT)] + extra_specs,
        out_specs=(mat(N, N), vec(N), mat(M, N), vec(N), vec(M), vec(_NSTAT)) + extra_ospec,
        interpret=interpret,
        name="mjx_loco_qp_scale",
        **kw,
    )(P.astype(f32), q.astype(f32), A.astype(f32), d0, e0, jnp.broadcast_to(c0[:, None], (Bn, _NSTAT)), *extra_in)
    Ps, qs, As, D, E, st = outs[:6]
    res = (Ps, qs, As, D, E, st[:, 0], st[:, 1] > 0.5)
    if k_out is not None:
        return res + (st[:, 2], outs[6])
    return res + tuple(outs[6:])


# ------------------------------------------------------------------------------------------
# The residuals and the infeasibility test's Aᵀ product as one kernel per QP
# (QPSettings.residuals="pallas").
#
# Why (session 29): after the iterations, admm._solve_flat reads the unscaled P and A again for
# OSQP's residuals (A x, P x, Aᵀ y) and the scaled A for the certificate's Aᵀ Δy: four batched
# reductions, two of them along A's columns (148 µs for Aᵀ y alone on an H100, session 28's
# trace), plus the finiteness check of P. A program here loads P and A once (12 kB) and makes all
# four products in registers. Prediction before timing: −0.2 ms (±0.1) of the controller's warm
# solve at 16384 QPs on an H100. Measured (session 29): −0.21 ms on an H200, and the two kernels
# together −0.43 ms there and −0.45 ms on an H100 (BENCHMARKS.md).

# Columns of the residual kernel's output row.
RS_PRIM, RS_DUAL, RS_AX, RS_PX, RS_ATY, RS_Q, RS_ATV = range(7)


def _residual_kernel(P_ref, q_ref, A_ref, x_ref, z_ref, y_ref, v_ref, st_ref, *, n, m, p_symmetric):
    from jax.experimental.pallas import triton as plt

    N, M = x_ref.shape[-1], z_ref.shape[-1]
    iN = jax.lax.broadcasted_iota(jnp.int32, (N,), 0)
    iM = jax.lax.broadcasted_iota(jnp.int32, (M,), 0)

    P = plt.load(P_ref, mask=_mask2(n, n, N, N), other=0.0)
    A = plt.load(A_ref, mask=_mask2(m, n, M, N), other=0.0)
    P = jnp.where(_fin(P), P, 0.0)                     # admm._solve_flat's sanitised P0, A0, q0
    A = jnp.where(_fin(A), A, 0.0)
    if not p_symmetric:
        P = 0.5 * (P + P.T)
    q = plt.load(q_ref, mask=iN < n, other=0.0)
    q = jnp.where(_fin(q), q, 0.0)
    x = plt.load(x_ref, mask=iN < n, other=0.0)
    z, y, v = (plt.load(r, mask=iM < m, other=0.0) for r in (z_ref, y_ref, v_ref))
    Ax, Px = _kmv(A, x), _kmv(P, x)
    Aty, Atv = _kmtv(A, y), _kmtv(A, v)
    vals = (_amax(Ax - z), _amax(Px + q + Aty), _amax(Ax), _amax(Px), _amax(Aty), _amax(q), _amax(Atv))
    iS = jax.lax.broadcasted_iota(jnp.int32, st_ref.shape, 0)
    st = jnp.zeros(st_ref.shape, jnp.float32)
    for k, val in enumerate(vals):
        st = jnp.where(iS == k, val, st)
    st_ref[...] = st


def residual_call(P, q, A, x, z, y, v, p_symmetric, interpret=None):
    """On flat float32 batches of the unscaled inputs P (B,n,n), q (B,n), A (B,m,n) (as given:
    non-finite entries count as 0, and P is symmetrised unless `p_symmetric`, as admm._solve_flat
    sanitises them) and x (B,n), z, y, v (B,m): a (B, 16) array whose columns RS_* are
    ‖Ax − z‖∞, ‖Px + q + Aᵀy‖∞, ‖Ax‖∞, ‖Px‖∞, ‖Aᵀy‖∞, ‖q‖∞ and ‖Aᵀv‖∞ (the primal-infeasibility
    test's ‖Āᵀ Δy / D‖∞ with v = E∘Δy). Unpadded operands, as scale_call's."""
    from jax.experimental import pallas as pl

    Bn, n = q.shape
    m = A.shape[1]
    N, M = padded_sizes(n, m)
    f32 = jnp.float32
    interpret, vec, mat, kw = _program_specs(_SCALE_WARPS, interpret)
    kernel = functools.partial(_residual_kernel, n=n, m=m, p_symmetric=bool(p_symmetric))
    return pl.pallas_call(
        kernel,
        out_shape=jax.ShapeDtypeStruct((Bn, _NSTAT), f32),
        grid=(Bn,),
        in_specs=[mat(N, N), vec(N), mat(M, N), vec(N), vec(M), vec(M), vec(M)],
        out_specs=vec(_NSTAT),
        interpret=interpret,
        name="mjx_loco_qp_residuals",
        **kw,
    )(*(a.astype(f32) for a in (P, q, A, x, z, y, v)))


# ------------------------------------------------------------------------------------------
# The top level of admm.chol_inv_blocked as two kernels per QP (QPSettings.factor_top="pallas").
#
# Why (session 33): in the controller's warm solve on an H100 (16384 QPs, n 38, m 42; the trace and
# HLO docs/bench/h100-s33/call5_*), with the top level's products as einsums, that level
# (K split 19 + 19) ran as four cuBLAS gemms of 19 × 19 blocks (316 µs between them, 32 × 32
# tiles, memory-bound at a few % of the card's float32 rate), a slice of K21 for them (25), the
# assembly of L⁻¹ (65), three finiteness reductions over its blocks (90) and the fallback's select
# (~30): ~0.5 ms. (With session 32's multiply + sum products it had been ~0.05 ms slower still.)
# Here one program per QP holds the blocks as 32 × 32 tiles and forms the products by in-register
# dots at IEEE float32 (Triton's TF32 would wreck them, as XLA's would): kernel A makes
# L21ᵀ = X11 K12 and the Schur complement K22 − L21 L21ᵀ; XLA's recursion then factors that (X22);
# kernel B makes X21 = −X22 L21 X11, checks every block for non-finite entries, applies the
# fallback and writes L⁻¹, plus a copy padded to the loop kernel's tile (so loop_call has no pad
# pass; masking the loop kernel's L⁻¹ columns instead cost it ~90 µs of unaligned loads).
# Prediction before timing (METHOD.md): −0.3 ms (±0.15) of the 2.65 ms warm solve. Measured
# (session 33, H100, experiments/warm_gap.py streamed, alternated in one call): 2.43 against
# 2.64 ms for the top level as einsums, −0.21; the kernels took 94 (A) and 160 µs (B, with the
# padded copy) in the trace. Against the session's starting code, 2.82 -> 2.42 ms with diag(ρ)Ā.

def _dot(a, b):
    """In a kernel: a b at IEEE float32."""
    return jax.lax.dot_general(a, b, (((1,), (0,)), ((), ())), precision=(HIGHEST, HIGHEST),
                               preferred_element_type=jnp.float32)


def _dot_t(a, b):
    """In a kernel: aᵀ b at IEEE float32 (a's first axis contracted)."""
    return jax.lax.dot_general(a, b, (((0,), (0,)), ((), ())), precision=(HIGHEST, HIGHEST),
                               preferred_element_type=jnp.float32)


# ------------------------------------------------------------------------------------------
# The halves of the top level inside kernels A and B (QPSettings.factor_halves).
#
# Why (session 37): below the top level, XLA's recursion (admm.chol_inv_blocked on the two 19 × 19
# halves, leaves of 4-5 rows) ran as ~28 small fusions, ~260 µs per 16384 controller QPs on an H100
# (session 36's trace): assemblies of (B, 19, 19) blocks, products and unrolled leaves, each a pass
# over HBM with short rows. Here kernel A factors K11 itself and kernel B the Schur complement, each
# by one more level of 2 × 2 blocking (19 = 9 + 10) whose 16 × 16 leaves are factored in registers
# (_leaf_inv_chol). ptxas (sm_90a, experiments/triton_offline.py --kernels chol_top_halves): at one
# warp kernels A and B have 5,224 and 6,656 instructions a thread (239 and 255 registers) against
# 2,928 and 4,016 without the halves. Measured on an H100 (session 37, 16384 controller QPs, streamed,
# alternated in one process, two calls): at one warp (QPSettings.top_warps=1) 2.100 against 2.120
# and 2.108 against 2.141 ms; A and B took 209 and 247 µs against 93 and 127, and the recursion's
# ~260 µs were gone. At 2 and 4 warps slower (2.207, 2.505 ms), and with 3xTF32 products 2.135.
# Not the controller's default: in one closed-loop env run (4096 envs) the fraction of policy steps
# whose worst ms had a primal residual ≤ 1e-3 fell from 0.825 to 0.773 (BENCHMARKS.md, session 37).

def _leaf_inv_chol(Kt, k, sig):
    """In a kernel: X = chol(K + σI)⁻¹ for the k × k block K held in the square tile Kt (zero past k),
    lower triangular, zero past k. Right-looking elimination as row operations: each step j takes
    column j's multipliers f_i = a_ij / a_jj (i > j) and subtracts f_i times row j from row i, of A
    and of R (from I), so that E (K + σI) Eᵀ = D with E = R unit lower triangular, and
    L⁻¹ = D^(-1/2) E for L = chol(K + σI). Row j of A is read as its column j's transpose (A stays
    symmetric in the trailing block, where the steps read it), so every vector is already in the
    layout its use needs: no layout conversion. A non-positive pivot gives NaN or inf (√ of a
    negative, or division by 0), which kernel B's finiteness check turns into the fallback, as
    admm._leaf_chol's NaN does in XLA's recursion."""
    T = Kt.shape[0]
    ri = jax.lax.broadcasted_iota(jnp.int32, (T, T), 0)
    ci = jax.lax.broadcasted_iota(jnp.int32, (T, T), 1)
    iv = jax.lax.broadcasted_iota(jnp.int32, (T,), 0)
    eye = ri == ci
    A = jnp.where(eye & (ri < k), Kt + sig, Kt)
    R = eye.astype(jnp.float32)
    piv = (iv >= 0).astype(jnp.float32)            # traced ones; pivot j at row j
    for j in range(k):
        c = jnp.sum(jnp.where(ci == j, A, 0.0), axis=1)        # column j (along rows)
        cr = jnp.sum(jnp.where(ri == j, A, 0.0), axis=0)       # row j (along columns)
        rj = jnp.sum(jnp.where(ri == j, R, 0.0), axis=0)       # row j of R
        p = jnp.sum(jnp.where(iv == j, c, 0.0))
        f = jnp.where(iv > j, c / p, 0.0)
        A = A - f[:, None] * cr[None, :]
        R = R - f[:, None] * rj[None, :]
        piv = jnp.where(iv == j, p, piv)
    return jnp.where((ri < k) & (ci < k), R / jnp.sqrt(piv)[:, None], 0.0)


def _half_inv_chol(ld, k, sig, T, dot=None, dot_t=None):
    """In a kernel: chol(K + σI)⁻¹ of a k × k block (k ≤ 2T) as the blocks (Xa, Xc, Xb) of
    [[Xa, 0], [Xc, Xb]] (T × T tiles, h = k // 2 rows in Xa): one level of admm.chol_inv_blocked
    (Xa = chol(Kaa + σI)⁻¹, U = Xa Kab = L_baᵀ, Schur complement Kbb − UᵀU, Xb from it,
    Xc = −Xb Uᵀ Xa) over _leaf_inv_chol. ld(r0, c0, nr, nc): K's nr × nc block at (r0, c0) as a
    T × T tile, zero past it. dot, dot_t: a b and aᵀ b (default IEEE float32: _dot, _dot_t)."""
    dot, dot_t = dot or _dot, dot_t or _dot_t
    h = k // 2
    r = k - h
    Xa = _leaf_inv_chol(ld(0, 0, h, h), h, sig)
    U = dot(Xa, ld(0, h, h, r))
    Xb = _leaf_inv_chol(ld(h, h, r, r) - dot_t(U, U), r, sig)
    return Xa, -dot(Xb, dot_t(U, Xa)), Xb


def _halves_dots(precision, emulate):
    """(a b, aᵀ b) at `precision` ("ieee" or "x3": 3xTF32 on the tensor cores, emulated off the GPU)."""
    return (lambda a, b: _dot_p(a, b, 1, 0, precision, emulate),
            lambda a, b: _dot_p(a, b, 0, 0, precision, emulate))


def _halves_ok(k: int) -> bool:
    """factor_halves' kernels take a top level of k rows whose halves fill 32-row tiles (quarters of
    ≤ 16 rows in 16 × 16 tiles: Triton's dots need every dimension ≥ 16)."""
    return 32 < k <= 64


def _top_schur_kernel(K_ref, X11_ref, L21_ref, S_ref, *rest, k, h, T, x11=False, dots=("ieee", False)):
    from jax.experimental.pallas import triton as plt

    r = k - h
    if x11:
        # factor_halves: X11 from K11 here (X11_ref is σ's row then, and rest holds X11's output)
        _top_schur_x11(K_ref, X11_ref, L21_ref, S_ref, rest[0], k=k, h=h, T=T, dots=dots)
        return
    # K is symmetric, so L21ᵀ = X11 K12 (K12 = K21ᵀ, loaded as it lies): no transposed operand for
    # the first dot. Written as L21 = K21 X11ᵀ and K22 − L21 L21ᵀ with two transposed operands,
    # ptxas gave this kernel 164 registers a thread at 4 warps, against 40 in this form
    # (experiments/triton_offline.py --kernels chol_top), and it took 333 against 94 µs per 16384 QPs
    # on an H100 (session 33).
    X11 = plt.load(X11_ref, mask=_mask2(h, h, T, T), other=0.0)
    U = _dot(X11, _get(K_ref, 0, h, h, r, T, T))     # (h, r) = L21ᵀ = L11⁻¹ K12
    UtU = _dot_t(U, U)
    Sch = _get(K_ref, h, h, r, r, T, T) - UtU        # K22 loaded after the dots, as timed (40 registers)
    L21 = U.T
    plt.store(L21_ref, L21, mask=_mask2(r, h, T, T))
    plt.store(S_ref, Sch, mask=_mask2(r, r, T, T))


def _put(ref, r0, c0, nr, nc, v):
    """In a kernel: v's rows and columns below (nr, nc) into ref at (r0, c0)."""
    from jax.experimental import pallas as pl
    from jax.experimental.pallas import triton as plt

    R, C = v.shape
    plt.store(ref.at[pl.ds(r0, R), pl.ds(c0, C)], v, mask=_mask2(nr, nc, R, C))


def _get(ref, r0, c0, nr, nc, R, C):
    """In a kernel: ref's nr × nc block at (r0, c0) as an R × C tile, zero past it."""
    from jax.experimental import pallas as pl
    from jax.experimental.pallas import triton as plt

    return plt.load(ref.at[pl.ds(r0, R), pl.ds(c0, C)], mask=_mask2(nr, nc, R, C), other=0.0)


def _top_schur_x11(K_ref, sig_ref, L21_ref, S_ref, X11_ref, *, k, h, T, dots):
    """Kernel A with X11 made in it (factor_halves): X11 = chol(K11 + σI)⁻¹ by _half_inv_chol in
    16 × 16 tiles, then L21ᵀ = U = X11 K12 by its row blocks (U_t = Xa K12_t, U_b = Xc K12_t + Xb K12_b,
    K12's rows split as X11's), the Schur complement K22 − U_tᵀU_t − U_bᵀU_b, and X11 written.
    dots: (precision, emulate) of every product (_halves_dots)."""
    r = k - h
    Q = T // 2
    dot, dot_t = _halves_dots(*dots)
    sig = jnp.max(sig_ref[...])                   # the wrapper broadcasts σ over the row
    Xa, Xc, Xb = _half_inv_chol(lambda r0, c0, nr, nc: _get(K_ref, r0, c0, nr, nc, Q, Q), h, sig, Q, dot, dot_t)
    ha, hb = h // 2, h - h // 2
    K12t, K12b = _get(K_ref, 0, h, ha, r, Q, T), _get(K_ref, ha, h, hb, r, Q, T)
    Ut = dot(Xa, K12t)
    Ub = dot(Xc, K12t) + dot(Xb, K12b)
    Sch = _get(K_ref, h, h, r, r, T, T) - dot_t(Ut, Ut) - dot_t(Ub, Ub)
    _put(L21_ref, 0, 0, r, ha, Ut.T)
    _put(L21_ref, 0, ha, r, hb, Ub.T)
    _put(S_ref, 0, 0, r, r, Sch)
    zero = jnp.zeros((Q, Q), jnp.float32)
    for r0, c0, nr, nc, v in ((0, 0, ha, ha, Xa), (0, ha, ha, hb, zero), (ha, 0, hb, ha, Xc), (ha, ha, hb, hb, Xb)):
        _put(X11_ref, r0, c0, nr, nc, v)


def _top_assemble_kernel(X11_ref, L21_ref, X22_ref, dK_ref, *out_refs, k, h, T, cols, x22=False,
                         dots=("ieee", False)):
    from jax.experimental import pallas as pl
    from jax.experimental.pallas import triton as plt

    r = k - h
    if x22:
        sig_ref, out_refs = out_refs[0], out_refs[1:]     # an input: σ's row
    st_ref = out_refs[-1]
    X11 = plt.load(X11_ref, mask=_mask2(h, h, T, T), other=0.0)
    iT = jax.lax.broadcasted_iota(jnp.int32, (T,), 0)
    eye = jax.lax.broadcasted_iota(jnp.int32, (T, T), 0) == jax.lax.broadcasted_iota(jnp.int32, (T, T), 1)
    zero = jnp.zeros((T, T), jnp.float32)
    d1 = plt.load(dK_ref.at[pl.ds(0, T)], mask=iT < h, other=1.0)
    if not x22:
        L21 = plt.load(L21_ref, mask=_mask2(r, h, T, T), other=0.0)
        X22 = plt.load(X22_ref, mask=_mask2(r, r, T, T), other=0.0)
        X21 = -_dot(_dot(X22, L21), X11)
        ok = _allf(_fin(X11)) * _allf(_fin(X21)) * _allf(_fin(X22))     # 1.0 iff every entry finite
        bad = ok < 0.5
        d2 = plt.load(dK_ref.at[pl.ds(h, T)], mask=iT < r, other=1.0)
        # the fallback diag(1 / dK) (admm._factor), block by block
        blocks = ((0, 0, h, h, jnp.where(bad, jnp.where(eye, 1.0 / d1[None, :], 0.0), X11)),
                  (0, h, h, r, zero),
                  (h, 0, r, h, jnp.where(bad, 0.0, X21)),
                  (h, h, r, r, jnp.where(bad, jnp.where(eye, 1.0 / d2[None, :], 0.0), X22)))
    else:
        # factor_halves: X22_ref holds the Schur complement (and sig_ref σ's row); X22 is made
        # here by _half_inv_chol, and X21 = −X22 L21 X11 by X22's row blocks:
        # X21_t = −Xa W_t, X21_b = −(Xc W_t + Xb W_b), W = L21 X11 split as X22's rows
        Q = T // 2
        ra, rb = r // 2, r - r // 2
        dot, dot_t = _halves_dots(*dots)
        sig = jnp.max(sig_ref[...])
        Xa, Xc, Xb = _half_inv_chol(lambda r0, c0, nr, nc: _get(X22_ref, r0, c0, nr, nc, Q, Q), r, sig, Q,
                                    dot, dot_t)
        Wt = dot(_get(L21_ref, 0, 0, ra, h, Q, T), X11)
        Wb = dot(_get(L21_ref, ra, 0, rb, h, Q, T), X11)
        X21t, X21b = -dot(Xa, Wt), -(dot(Xc, Wt) + dot(Xb, Wb))
        ok = (_allf(_fin(X11)) * _allf(_fin(X21t)) * _allf(_fin(X21b)) * _allf(_fin(Xa)) * _allf(_fin(Xc))
              * _allf(_fin(Xb)))
        bad = ok < 0.5
        iQ = jax.lax.broadcasted_iota(jnp.int32, (Q,), 0)
        eQ = jax.lax.broadcasted_iota(jnp.int32, (Q, Q), 0) == jax.lax.broadcasted_iota(jnp.int32, (Q, Q), 1)
        da = plt.load(dK_ref.at[pl.ds(h, Q)], mask=iQ < ra, other=1.0)
        db = plt.load(dK_ref.at[pl.ds(h + ra, Q)], mask=iQ < rb, other=1.0)
        zq = jnp.zeros((Q, Q), jnp.float32)
        zt = jnp.zeros((Q, T), jnp.float32)
        blocks = ((0, 0, h, h, jnp.where(bad, jnp.where(eye, 1.0 / d1[None, :], 0.0), X11)),
                  (0, h, h, r, zero),
                  (h, 0, ra, h, jnp.where(bad, zt, X21t)),
                  (h + ra, 0, rb, h, jnp.where(bad, zt, X21b)),
                  (h, h, ra, ra, jnp.where(bad, jnp.where(eQ, 1.0 / da[None, :], 0.0), Xa)),
                  (h, h + ra, ra, rb, zq),
                  (h + ra, h, rb, ra, jnp.where(bad, zq, Xc)),
                  (h + ra, h + ra, rb, rb, jnp.where(bad, jnp.where(eQ, 1.0 / db[None, :], 0.0), Xb)))
    for ref in out_refs[:-1]:
        for r0, c0, nr, nc, v in blocks:
            _put(ref, r0, c0, nr, nc, v)
    if cols > k:                                 # the padded copy: zero columns k .. cols - 1
        Lp_ref = out_refs[-2]
        c_loc = jax.lax.broadcasted_iota(jnp.int32, (T, T), 1)
        for c0 in range(cols - T, k - T, -T):    # tiles ending at cols, the block's edge
            for r0, nr in ((0, h), (h, r)):
                plt.store(Lp_ref.at[pl.ds(r0, T), pl.ds(c0, T)], zero,
                          mask=_mask2(nr, T, T, T) & (c_loc + c0 >= k))
    iS = jax.lax.broadcasted_iota(jnp.int32, st_ref.shape, 0)
    st_ref[...] = jnp.where(iS == 0, bad.astype(jnp.float32), 0.0)


def chol_top_schur(K, X11, interpret=None, warps=_SCALE_WARPS, sig=None, precision="ieee"):
    """Kernel A of the top level: (L21, K22 − L21 L21ᵀ) from K (B, k, k) and X11 = chol(K11)⁻¹
    (B, h, h), h = k // 2. warps: Triton warps per program (QPSettings.top_warps).
    X11 None (QPSettings.factor_halves; needs _halves_ok(k)): the kernel makes X11 = chol(K11 + σI)⁻¹
    itself, with sig (B,) the shift, and returns (L21, Schur complement, X11); precision: its
    products' ("ieee", or "x3": 3xTF32, emulated when interpreted)."""
    from jax.experimental import pallas as pl

    Bn, k = K.shape[0], K.shape[-1]
    h = k // 2
    T, KT = _pow2(max(h, k - h)), _pow2(k)
    f32 = jnp.float32
    interpret, vec, mat, kw = _program_specs(warps, interpret)
    x11 = X11 is None
    if x11 and (sig is None or not _halves_ok(k)):
        raise ValueError(f"chol_top_schur without X11 needs sig and 32 < k <= 64; got k={k}, sig={sig is not None}")
    if precision not in GEMM_PRECISIONS:
        raise ValueError(f"chol_top_schur: precision {precision!r}; allowed: {', '.join(GEMM_PRECISIONS)}")
    kernel = functools.partial(_top_schur_kernel, k=k, h=h, T=T, x11=x11, dots=(precision, bool(interpret)))
    second = (jnp.broadcast_to(sig.astype(f32)[:, None], (Bn, _NSTAT)) if x11 else X11.astype(f32))
    outs = pl.pallas_call(
        kernel,
        out_shape=(jax.ShapeDtypeStruct((Bn, k - h, h), f32), jax.ShapeDtypeStruct((Bn, k - h, k - h), f32))
                  + ((jax.ShapeDtypeStruct((Bn, h, h), f32),) if x11 else ()),
        grid=(Bn,),
        in_specs=[mat(KT, KT), vec(_NSTAT) if x11 else mat(T, T)],
        out_specs=(mat(T, T), mat(T, T)) + ((mat(T, T),) if x11 else ()),
        interpret=interpret,
        name="mjx_loco_qp_chol_top_a",
        **kw,
    )(K.astype(f32), second)
    return outs


def chol_top_assemble(X11, L21, X22, dK, cols=None, interpret=None, warps=_SCALE_WARPS, padded_only=False,
                      sig=None, precision="ieee"):
    """Kernel B of the top level: L⁻¹ (B, k, k) = [[X11, 0], [−X22 L21 X11, X22]], or diag(1/dK)
    where any entry is non-finite, and that flag (B,) bool. cols (> k): also L⁻¹ with zero columns
    up to `cols` (the loop kernel's tile), returned second. warps: as chol_top_schur's.
    padded_only (with cols > k): only the padded copy, returned alone (for callers that read
    nothing else: admm._factor with the Gram kernel; 95 MB fewer written per 16384 QPs at n 38).
    sig (B,) (QPSettings.factor_halves; needs _halves_ok(k)): X22 is then the Schur complement,
    and the kernel makes chol(X22 + σI)⁻¹ itself; precision: its products', as chol_top_schur's."""
    from jax.experimental import pallas as pl

    Bn, h = X11.shape[0], X11.shape[-1]
    r = X22.shape[-1]
    k = h + r
    T, KT = _pow2(max(h, r)), _pow2(k)
    f32 = jnp.float32
    padded = cols is not None and cols > k
    if padded_only and not padded:
        raise ValueError(f"chol_top_assemble: padded_only needs cols > k = {k}; got cols={cols!r}")
    interpret, vec, mat, kw = _program_specs(warps, interpret)
    x22 = sig is not None
    if x22 and not _halves_ok(k):
        raise ValueError(f"chol_top_assemble with sig needs 32 < k <= 64; got k={k}")
    if precision not in GEMM_PRECISIONS:
        raise ValueError(f"chol_top_assemble: precision {precision!r}; allowed: {', '.join(GEMM_PRECISIONS)}")
    kernel = functools.partial(_top_assemble_kernel, k=k, h=h, T=T, cols=int(cols or k), x22=x22,
                               dots=(precision, bool(interpret)))
    extra, especs = (((jnp.broadcast_to(sig.astype(f32)[:, None], (Bn, _NSTAT)),), [vec(_NSTAT)]) if x22
                     else ((), []))
    shapes = (([] if padded_only else [jax.ShapeDtypeStruct((Bn, k, k), f32)])
              + ([jax.ShapeDtypeStruct((Bn, k, cols), f32)] if padded else []))
    specs = ([] if padded_only else [mat(KT, KT)]) + ([mat(KT, _pow2(cols))] if padded else [])
    outs = pl.pallas_call(
        kernel,
        out_shape=tuple(shapes) + (jax.ShapeDtypeStruct((Bn, _NSTAT), f32),),
        grid=(Bn,),
        in_specs=[mat(T, T), mat(T, T), mat(T, T), vec(KT)] + especs,
        out_specs=tuple(specs) + (vec(_NSTAT),),
        interpret=interpret,
        name="mjx_loco_qp_chol_top_b",
        **kw,
    )(X11.astype(f32), L21.astype(f32), X22.astype(f32), dK.astype(f32), *extra)
    return outs[:-1], outs[-1][:, 0] > 0.5


# ------------------------------------------------------------------------------------------
# The factor's three products as per-QP kernels (QPSettings.factor_gemms="pallas" | "pallas_x3"):
# K0 = P̄ + Āᵀdiag(ρ)Ā with the conditioning guard's σ and dK (k_call), then L⁻¹Āᵀ and
# S = (L⁻¹Āᵀ)ᵀ(L⁻¹Āᵀ) (gram_call).
#
# Why (session 34, a CPU screen): in session 33's trace of the controller's
# warm solve (H100, 16384 QPs, n 38, m 42) these products take ~0.76 ms of the 2.41 ms of kernels:
# the cuBLAS gemms of K (204 µs), L⁻¹Āᵀ (238) and S (169), and K = P̄ + gemm with the guard's row
# sums (107), plus diag(ρ)Ā written by the scale kernel for K's gemm (~47). By bytes moved, one
# pass per QP that reads P̄, Ā and ρ and writes K0 has a floor of ~120 µs, one that reads L⁻¹ and Ā
# and writes L⁻¹Āᵀ and S ~230 µs. The products are float32 FMA work too: at the 64 × 64 tiles
# (n 38 and M 64 padded), K is 262k FMAs per QP, L⁻¹Āᵀ and S 524k: 4.3 and 8.6 GFMA per 16384 QPs,
# 128 and 256 µs at the H100's FP32 peak. Hence the "pallas_x3" form: the same dots as 3xTF32 on
# the tensor cores (wgmma: a·b ≈ hi·hi + hi·lo + lo·hi, with hi, lo the TF32 parts), whose
# accuracy in these products session 31 checked by emulation on the CPU (BENCHMARKS.md: cold
# 2.0e-5 / 1.5e-4, warm 8.2e-3 / 6.8e-2, as float32's). Plain TF32 would wreck the QP.
# Warps from ptxas's counts (experiments/triton_offline.py --kernels factor_gemms, sm_90a): at 4
# warps the IEEE forms got 32 registers and a ~7 kB stack (spills); at 8 warps 65 (K) and 80
# (Gram) registers with none. The 3xTF32 forms: K 130 registers at 8 warps, Gram 130 at 4.
# Off the GPU (Pallas' interpreter; XLA's CPU dot has no 3xTF32) "pallas_x3" emulates 3xTF32 in
# float32 (_tf32_split), so the CPU tests see its rounding.
#
# Timed on an H100 in session 35 (16384 controller QPs, streamed, alternated in one process;
# BENCHMARKS.md): "pallas" took 12.28 ms against 2.42 for XLA's products, far off the FMA count, and
# "pallas_x3" took 2.388. In pallas_x3's trace the K kernel took 422 µs, against XLA's 311 for the
# gemm and K0's fusion, and the Gram kernel 324 µs, against cuBLAS's 407 for its two gemms. So the
# controller runs only the Gram kernel ("pallas_x3_gram", through factor_gemms="auto"): 2.349
# against 2.439 ms for XLA's products.
# Session 36 (H100, BENCHMARKS.md): from Ā at its m rows the kernel writes the loop kernel's layout
# itself (gram_call's cols; QPSettings.pad_a_rows, narrow_cols): 325 -> 297 µs. Its time stayed at
# 297 µs when its writes shrank by a further ~105 MB, and the products in row blocks of L⁻¹ (310k
# multiply-adds a QP against 524k, smaller dots) took 404 µs: it is bound by its dots' pipeline,
# neither by HBM nor by the multiply-add count.

GEMM_PRECISIONS = ("ieee", "x3")
_K_WARPS = {"ieee": 8, "x3": 8}
_GRAM_WARPS = {"ieee": 8, "x3": 4}
# The scale kernel with K0 made in it (scale_call's k_out, QPSettings.factor_k_in_scale): ptxas
# (sm_90a) gave it 136 registers at 8 warps with 3xTF32 dots, 115 with IEEE ones, none spilled; at
# 4 warps 254 (3xTF32) and, with IEEE dots, 32 registers and a 7.5 kB stack, the spilling that made
# session 30's K-in-the-scale-kernel 3.6x slower (BENCHMARKS.md). The plain scale kernel: 168 at 4.
_SCALE_K_WARPS = {"ieee": 8, "x3": 8}


def _tf32_split(a):
    """(hi, lo): hi = a rounded to TF32 (10 mantissa bits, to nearest, ties away from zero, as PTX's
    cvt.rna.tf32.f32), lo = a − hi rounded the same way: Triton's 3xTF32 operand split, in float32."""
    def rna(v):
        bits = jax.lax.bitcast_convert_type(v, jnp.uint32)
        bits = (bits + jnp.uint32(0x1000)) & jnp.uint32(0xFFFFE000)
        return jnp.where(jnp.abs(v) < jnp.inf, jax.lax.bitcast_convert_type(bits, jnp.float32), v)
    hi = rna(a)
    return hi, rna(a - hi)


def _dot_p(a, b, ca, cb, precision, emulate):
    """In a kernel: a·b contracting a's axis ca with b's axis cb, at IEEE float32 or as 3xTF32
    (`emulate`: by _tf32_split and three IEEE dots, for the interpreter)."""
    dims = (((ca,), (cb,)), ((), ()))

    def dot(x, y, p):
        return jax.lax.dot_general(x, y, dims, precision=p, preferred_element_type=jnp.float32)
    if precision == "ieee":
        return dot(a, b, (HIGHEST, HIGHEST))
    if not emulate:
        return dot(a, b, jax.lax.DotAlgorithmPreset.TF32_TF32_F32_X3)
    (ah, al), (bh, bl) = _tf32_split(a), _tf32_split(b)
    ie = (HIGHEST, HIGHEST)
    return dot(ah, bl, ie) + dot(al, bh, ie) + dot(ah, bh, ie)


def _k_guard(K, sigma, max_cond):
    """In a kernel, on a K0 tile (zero past n): admm._k_matrix's guard, op for op: σ ≥ ‖K0‖∞ / max_cond,
    dK = √|diag K0 + σ| (≥ √σ). Returns (σ, dK)."""
    N = K.shape[-1]
    sig = jnp.maximum(sigma, jnp.max(jnp.sum(jnp.abs(K), axis=1)) / max_cond)
    sig = jnp.where(_fin(sig), sig, sigma)
    eye = jax.lax.broadcasted_iota(jnp.int32, (N, N), 0) == jax.lax.broadcasted_iota(jnp.int32, (N, N), 1)
    dK = jnp.sqrt(jnp.maximum(jnp.abs(jnp.sum(jnp.where(eye, K, 0.0), axis=1) + sig), sig))
    return sig, jnp.where(_fin(dK), dK, 1.0)


def _k_kernel(P_ref, A_ref, r_ref, K_ref, dK_ref, st_ref, *, n, m, rows, sigma, max_cond, precision, emulate):
    from jax.experimental.pallas import triton as plt

    N, M = P_ref.shape[-1], A_ref.shape[-2]
    iN = jax.lax.broadcasted_iota(jnp.int32, (N,), 0)
    iM = jax.lax.broadcasted_iota(jnp.int32, (M,), 0)
    P = plt.load(P_ref, mask=_mask2(n, n, N, N), other=0.0)
    A = plt.load(A_ref, mask=_mask2(rows, n, M, N), other=0.0)
    r = plt.load(r_ref, mask=iM < m, other=1.0)        # rows past m: ρ = 1 on zero rows of Ā (admm._factor)
    K = P + _dot_p(A, A * r[:, None], 0, 0, precision, emulate)
    sig, dK = _k_guard(K, sigma, max_cond)
    plt.store(K_ref, K, mask=_mask2(n, n, N, N))
    plt.store(dK_ref, dK, mask=iN < n)
    iS = jax.lax.broadcasted_iota(jnp.int32, st_ref.shape, 0)
    st_ref[...] = jnp.where(iS == 0, sig, 0.0)


def k_call(P, A, rho, sigma, max_cond, precision="ieee", interpret=None):
    """admm._k_matrix as one kernel per QP: (K0 (B,n,n), σ (B,), dK (B,n)) from P̄ (B,n,n), Ā (B,rows,n)
    (rows ≥ m: zero rows past m, fused.scale_call's pad_rows) and ρ per row (B,m). `precision`
    "ieee" (float32 FMA) or "x3" (3xTF32 on the tensor cores; emulated when interpreted)."""
    from jax.experimental import pallas as pl

    Bn, n = P.shape[0], P.shape[-1]
    rows, m = A.shape[-2], rho.shape[-1]
    N, M = _pow2(n), _pow2(rows)
    f32 = jnp.float32
    interpret, vec, mat, kw = _program_specs(_K_WARPS[precision], interpret)
    kernel = functools.partial(_k_kernel, n=n, m=m, rows=rows, sigma=float(sigma), max_cond=float(max_cond),
                               precision=precision, emulate=bool(interpret))
    K, dK, st = pl.pallas_call(
        kernel,
        out_shape=(jax.ShapeDtypeStruct((Bn, n, n), f32), jax.ShapeDtypeStruct((Bn, n), f32),
                   jax.ShapeDtypeStruct((Bn, _NSTAT), f32)),
        grid=(Bn,),
        in_specs=[mat(N, N), mat(M, N), vec(M)],
        out_specs=(mat(N, N), vec(N), vec(_NSTAT)),
        interpret=interpret,
        name="mjx_loco_qp_k",
        **kw,
    )(P.astype(f32), A.astype(f32), rho.astype(f32))
    return K, st[:, 0], dK


def _gram_kernel(L_ref, A_ref, Bt_ref, S_ref, *, n, rows, cols, precision, emulate):
    from jax.experimental.pallas import triton as plt

    N, M = L_ref.shape[-1], A_ref.shape[-2]
    L = plt.load(L_ref, mask=_mask2(n, n, N, N), other=0.0)
    A = plt.load(A_ref, mask=_mask2(rows, n, M, N), other=0.0)
    # Bt = L⁻¹Āᵀ, then S = Btᵀ Bt. ptxas (sm_90a, IEEE, 8 warps): 80 registers in this form, against
    # 255 and spills for C = Ā L⁻ᵀ, S = C Cᵀ with Bt = Cᵀ stored (docs/bench/cpu-s34/screen_variants.py).
    Bt = _dot_p(L, A, 1, 1, precision, emulate)
    S = _dot_p(Bt, Bt, 0, 0, precision, emulate)
    # columns rows .. cols - 1 (gram_call's cols) are zero in the tiles: Ā's masked rows read as 0
    plt.store(Bt_ref, Bt, mask=_mask2(n, cols, N, M))
    plt.store(S_ref, S, mask=_mask2(rows, cols, M, M))


def gram_call(L, A, precision="ieee", interpret=None, cols=None, warps=None):
    """admm._factor's Bt = L⁻¹Āᵀ (B,n,rows) and S = Btᵀ Bt (B,rows,rows) as one kernel per QP, from
    L⁻¹ (B,n,c), c ≥ n (columns past n, as in _Factor.Lp, are not read), and Ā (B,rows,n).
    cols (rows ≤ cols ≤ the tile width 2^⌈log2 rows⌉): Bt (B,n,cols) and S (B,rows,cols) with zero
    columns past rows, the loop kernel's layout (QPSettings.pad_a_rows=False), so Ā needs no zero
    rows for them and loop_call no pad pass. warps: Triton warps per program (QPSettings.gram_warps;
    None: _GRAM_WARPS[precision])."""
    from jax.experimental import pallas as pl

    Bn, n = L.shape[0], L.shape[1]
    rows = A.shape[-2]
    N, M = _pow2(n), _pow2(rows)
    cols = rows if cols is None else int(cols)
    if not rows <= cols <= M:
        raise ValueError(f"gram_call: cols={cols} must lie in [rows, tile] = [{rows}, {M}]")
    f32 = jnp.float32
    interpret, vec, mat, kw = _program_specs(_GRAM_WARPS[precision] if warps is None else int(warps), interpret)
    kernel = functools.partial(_gram_kernel, n=n, rows=rows, cols=cols, precision=precision,
                               emulate=bool(interpret))
    return pl.pallas_call(
        kernel,
        out_shape=(jax.ShapeDtypeStruct((Bn, n, cols), f32), jax.ShapeDtypeStruct((Bn, rows, cols), f32)),
        grid=(Bn,),
        in_specs=[mat(N, N), mat(M, N)],
        out_specs=(mat(N, M), mat(M, M)),
        interpret=interpret,
        name="mjx_loco_qp_gram",
        **kw,
    )(L.astype(f32), A.astype(f32))

