"""L⁻¹ = chol(K)⁻¹ for a batch of small SPD matrices, one QP per GPU thread (Pallas, Triton).

Why: at the controller's size (n = 38) the factorisation is the largest stage of the warm solve.
XLA's blocked Cholesky-inverse recursion (admm.chol_inv_blocked) and the L⁻¹Aᵀ product took
107 ns per QP on an H100 at 16384 QPs (BENCHMARKS.md, session 13), against ~100 ns per QP for
the whole solve that issue #3's 10M QPs/s allows. Both earlier kernels gave each QP a program
and spread its matrix over the program's threads; their serial steps (a Cholesky column or a
substitution step needs the previous one) then cost a cross-thread reduction each, and they
were slower than XLA (session 13: 200-222 ns for the factor kernel).

Here the batch is the lane axis instead: K is transposed to (n·n, B), a program takes `lanes`
QPs (one warp per 32), and every thread runs one QP's whole scalar Cholesky and triangular
inverse. The serial chain is then an ordinary dependency chain inside a thread: nothing crosses
threads, every load and store is one coalesced row of `lanes` floats, and the arithmetic is
n³/3 ≈ 18k fused multiply-adds per QP for n = 38. The entries of L live in registers (the
compiler spills what does not fit to thread-local memory, which the L1 caches). The loops are
unrolled in Python over the static n, so the kernel is straight-line code.

Algebra: Cholesky–Crout by columns, L[j,j] = √(K[j,j] − Σ_k<j L[j,k]²),
L[i,j] = (K[i,j] − Σ_k<j L[i,k] L[j,k]) / L[j,j], then X = L⁻¹ column by column,
X[j,j] = 1/L[j,j], X[i,j] = −(Σ_{j≤k<i} L[i,k] X[k,j]) / L[i,i]. Only K's lower triangle is read.
A K that is not numerically positive definite gives a NaN pivot, so non-finite entries in X, as
admm.chol_inv_blocked does; admm._factor checks for them.

Under jax.vmap (the env solves one QP per env inside a vmapped step) the batch a call sees is
that env's, so the kernel's batching rule (jax.custom_batching.custom_vmap) folds the vmapped
axis into the lane axis: one kernel over every env's QP, not one per env.

Off the GPU the kernel runs in Pallas' interpreter (tests; slow at large n).
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

LANES = 32          # QPs per program (one warp)
_LANE_CHOICES = (32, 64, 128, 256)


def _kernel(k_ref, o_ref, *, n: int):
    col = lambda i, j: i * n + j       # noqa: E731  row of the (n·n, lanes) block holding entry (i, j)
    L = [[None] * n for _ in range(n)]
    dinv = [None] * n
    for j in range(n):                 # Cholesky–Crout, column j
        s = k_ref[col(j, j), :]
        for k in range(j):
            s = s - L[j][k] * L[j][k]
        d = jnp.sqrt(s)
        L[j][j] = d
        dinv[j] = 1.0 / d
        for i in range(j + 1, n):
            t = k_ref[col(i, j), :]
            for k in range(j):
                t = t - L[i][k] * L[j][k]
            L[i][j] = t * dinv[j]
    zero = jnp.zeros_like(dinv[0])
    for j in range(n):                 # X = L⁻¹, column j (only this column is live)
        X = {j: dinv[j]}
        o_ref[col(j, j), :] = dinv[j]
        for i in range(j):
            o_ref[col(i, j), :] = zero
        for i in range(j + 1, n):
            t = L[i][j] * X[j]
            for k in range(j + 1, i):
                t = t + L[i][k] * X[k]
            X[i] = -t * dinv[i]
            o_ref[col(i, j), :] = X[i]


def _lanes_call(K, lanes: int, interpret: bool):
    from jax.experimental import pallas as pl

    B, n, _ = K.shape
    K = K.astype(jnp.float32)
    Bp = -(-B // lanes) * lanes
    if Bp > B:   # identity padding keeps the padded lanes finite
        K = jnp.concatenate([K, jnp.broadcast_to(jnp.eye(n, dtype=K.dtype), (Bp - B, n, n))], axis=0)
    Kt = K.reshape(Bp, n * n).T                                 # (n·n, Bp): the batch on the lanes
    spec = pl.BlockSpec((n * n, lanes), lambda i: (0, i))
    kw = _compiler_kw(lanes, interpret)
    Xt = pl.pallas_call(
        functools.partial(_kernel, n=n),
        out_shape=jax.ShapeDtypeStruct((n * n, Bp), jnp.float32),
        grid=(Bp // lanes,),
        in_specs=[spec],
        out_specs=spec,
        interpret=interpret,
        name="mjx_loco_chol_inv_lanes",
        **kw,
    )(Kt)
    return Xt.T.reshape(Bp, n, n)[:B]


def _folded(fn):
    """fn on flat batches (every operand and result has the QP batch as axis 0), with a vmap rule
    that folds the vmapped axis into that batch: one kernel over every env's QPs. Unbatched
    operands are broadcast first."""

    @jax.custom_batching.custom_vmap
    def f(*args):
        return fn(*args)

    @f.def_vmap
    def rule(axis_size, in_batched, *args):
        args = [a if b else jnp.broadcast_to(a, (axis_size,) + a.shape) for a, b in zip(args, in_batched)]
        E, B = args[0].shape[:2]
        out = f(*(a.reshape((E * B,) + a.shape[2:]) for a in args))
        if isinstance(out, tuple):
            return tuple(o.reshape((E, B) + o.shape[1:]) for o in out), (True,) * len(out)
        return out.reshape((E, B) + out.shape[1:]), True

    return f


def _compiler_kw(lanes: int, interpret: bool) -> dict:
    if interpret:
        return {}
    from jax.experimental.pallas import triton as plt
    return {"compiler_params": plt.CompilerParams(num_warps=lanes // 32, num_stages=1)}


@functools.lru_cache(maxsize=None)
def _batched_fn(lanes: int, interpret: bool):
    """chol_inv on a flat batch (B, n, n)."""
    return _folded(lambda K: _lanes_call(K, lanes, interpret))


def chol_inv(K, lanes: int = LANES, interpret=None):
    """L⁻¹ (..., n, n) for L = chol(K), K (..., n, n) symmetric positive definite, float32.

    `lanes`: QPs per program (32, 64, 128 or 256; one Triton warp per 32). `interpret` None:
    compiled on a GPU, Pallas' interpreter elsewhere. A K that is not numerically SPD gives
    non-finite entries (the caller checks)."""
    if lanes not in _LANE_CHOICES:
        from mjx_loco.common import UsageError
        raise UsageError(f"lanes={lanes!r}; allowed: {', '.join(map(str, _LANE_CHOICES))}")
    if interpret is None:
        from mjx_loco._compat import on_gpu
        interpret = not on_gpu()
    K = jnp.asarray(K)
    lead, n = K.shape[:-2], K.shape[-1]
    out = _batched_fn(int(lanes), bool(interpret))(K.reshape((-1, n, n)))
    return out.reshape(lead + (n, n))


# ------------------------------------------------------------------------------------------
# The ADMM iterations with one QP per thread (QPSettings.loop="lanes").
#
# Why: the loop kernel (qp/fused.py loop_call) gives each QP a program whose threads share its
# S; each iteration's matvec then ends in a cross-thread reduction, and 50 iterations took
# 103 ns per QP on an H100 (session 10) although they are only ~88k FMAs. Here each thread runs
# its QP's iterations in scalar code: no reduction crosses threads. S (its lower triangle, m(m+1)/2
# floats) is read from memory in every iteration (it does not fit a thread's registers), so the
# bound is S's traffic: 3.6 kB per QP and iteration at m 42.

def _tri(i, j):                       # packed lower-triangle row of entry (i, j), i >= j
    return i * (i + 1) // 2 + j if i >= j else j * (j + 1) // 2 + i


def _loop_kernel(S_ref, Bt_ref, X_ref, qs_ref, b_ref, z_ref, y_ref, rv_ref, l_ref, u_ref, sig_ref,
                 zo_ref, yo_ref, ypo_ref, bo_ref, *, n, m, iters, prox_every, alpha):
    from mjx_loco.qp.fused import _schedule

    rd = lambda ref, k: [ref[i, :] for i in range(k)]      # noqa: E731
    z, y, rho, ls, us = rd(z_ref, m), rd(y_ref, m), rd(rv_ref, m), rd(l_ref, m), rd(u_ref, m)
    qs, b = rd(qs_ref, n), rd(b_ref, n)
    sig = sig_ref[0, :]
    inv_rho = [1.0 / r for r in rho]

    def bt(k, j):                     # (L⁻¹Aᵀ)[k, j], Bt is (n, m) row-major
        return Bt_ref[k * m + j, :]

    def cvec_of(b):                   # c = -(L⁻¹Aᵀ)ᵀ b
        out = []
        for j in range(m):
            t = bt(0, j) * b[0]
            for k in range(1, n):
                t = t + bt(k, j) * b[k]
            out.append(-t)
        return out

    def step(c):
        z, y, _yp, b, cv = c
        w = [rho[j] * z[j] - y[j] for j in range(m)]
        zn, yn = [], []
        for i in range(m):
            t = cv[i]
            for j in range(m):
                t = t + S_ref[_tri(i, j), :] * w[j]
            v = alpha * t + (1.0 - alpha) * z[i]
            zi = jnp.minimum(jnp.maximum(v + inv_rho[i] * y[i], ls[i]), us[i])
            zn.append(zi)
            yn.append(y[i] + rho[i] * (v - zi))
        return zn, yn, y, b, cv

    def run(k, c):
        return jax.lax.fori_loop(0, k, lambda _, c: step(c), c)

    def refresh(c):                   # admm._solve_flat's prox: x_c = x̃(ρz - y), new b and c
        z, y, yp, b, _ = c
        w = [rho[j] * z[j] - y[j] for j in range(m)]
        t = []
        for k in range(n):            # t = L⁻¹Aᵀ w - b
            s = -b[k]
            for j in range(m):
                s = s + bt(k, j) * w[j]
            t.append(s)
        xc = []
        for i in range(n):            # x_c = L⁻ᵀ t (L⁻¹ lower: entries k >= i of column i)
            s = X_ref[i * n + i, :] * t[i]
            for k in range(i + 1, n):
                s = s + X_ref[k * n + i, :] * t[k]
            xc.append(s)
        r = [qs[i] - sig * xc[i] for i in range(n)]
        bn = []
        for k in range(n):            # b = L⁻¹ (q - σ x_c)
            s = X_ref[k * n, :] * r[0]
            for i in range(1, k + 1):
                s = s + X_ref[k * n + i, :] * r[i]
            bn.append(s)
        return z, y, yp, bn, cvec_of(bn)

    carry = (z, y, list(y), b, cvec_of(b))
    z, y, y_prev, b, _ = _schedule(run, refresh, carry, iters, prox_every)
    for i in range(m):
        zo_ref[i, :] = z[i]
        yo_ref[i, :] = y[i]
        ypo_ref[i, :] = y_prev[i]
    for k in range(n):
        bo_ref[k, :] = b[k]


def _loop_lanes_call(S, Bt, Linv, qs, b, z, y, rho_vec, ls, us, sig, *, iters, prox_every, alpha, lanes,
                     interpret):
    from jax.experimental import pallas as pl

    Bn, n = qs.shape
    m = ls.shape[-1]
    f32 = jnp.float32
    Bp = -(-Bn // lanes) * lanes
    rows, cols = zip(*[(i, j) for i in range(m) for j in range(i + 1)])
    pad = lambda a, v=0.0: jnp.pad(a.astype(f32), [(0, Bp - Bn)] + [(0, 0)] * (a.ndim - 1),  # noqa: E731
                                   constant_values=v) if Bp > Bn else a.astype(f32)
    T = lambda a: pad(a).reshape(Bp, -1).T                          # noqa: E731  (k, Bp): batch on lanes
    # padded lanes: free rows (ρ = 1, bounds ±1), S = 0, so they stay finite
    args = (pad(S[:, jnp.asarray(rows), jnp.asarray(cols)]).T, T(Bt), T(Linv), T(qs), T(b), T(z), T(y),
            pad(rho_vec, 1.0).T, pad(ls, -1.0).T, pad(us, 1.0).T, pad(sig[:, None]).T)
    spec = lambda k: pl.BlockSpec((k, lanes), lambda i: (0, i))     # noqa: E731
    kw = _compiler_kw(lanes, interpret)
    kernel = functools.partial(_loop_kernel, n=n, m=m, iters=iters, prox_every=prox_every, alpha=alpha)
    zo, yo, ypo, bo = pl.pallas_call(
        kernel,
        out_shape=tuple(jax.ShapeDtypeStruct((k, Bp), f32) for k in (m, m, m, n)),
        grid=(Bp // lanes,),
        in_specs=[spec(a.shape[0]) for a in args],
        out_specs=tuple(spec(k) for k in (m, m, m, n)),
        interpret=interpret,
        name="mjx_loco_qp_loop_lanes",
        **kw,
    )(*args)
    return tuple(o.T[:Bn] for o in (zo, yo, ypo, bo))


@functools.lru_cache(maxsize=None)
def _loop_fn(iters: int, prox_every: int, alpha: float, lanes: int, interpret: bool):
    kw = dict(iters=iters, prox_every=prox_every, alpha=alpha, lanes=lanes, interpret=interpret)
    return _folded(lambda *args: _loop_lanes_call(*args, **kw))


def loop_call(S, Bt, Linv, qs, b, z, y, rho_vec, ls, us, sig, settings, lanes: int = LANES, interpret=None):
    """fused.loop_call's contract, one QP per thread: `settings.iters` ADMM iterations with the
    proximal refresh every `prox_every` (no ρ updates) on admm._factor's products, S (B,m,m),
    Bt = L⁻¹Aᵀ (B,n,m), Linv (B,n,n), scaled q (B,n), b (B,n), z, y, rho_vec, ls, us (B,m),
    σ (B,). Returns (z, y, y_prev, b)."""
    if interpret is None:
        from mjx_loco._compat import on_gpu
        interpret = not on_gpu()
    f = _loop_fn(int(settings.iters), int(settings.prox_every), float(settings.alpha), int(lanes), bool(interpret))
    return f(S, Bt, Linv, qs, b, z, y, rho_vec, ls, us, sig)
