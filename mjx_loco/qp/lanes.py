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


def _chol_inv_columns(kval, n: int, emit):
    """Cholesky–Crout of K (entries from `kval(i, j)`, i >= j), then X = L⁻¹ column by column;
    `emit(i, j, v)` receives every entry of X (the upper triangle as zeros) as it is produced, so
    that only one column of X is live at a time. Returns the pivots' inverses 1/L[j,j]."""
    L = [[None] * n for _ in range(n)]
    dinv = [None] * n
    for j in range(n):                 # Cholesky–Crout, column j
        s = kval(j, j)
        for k in range(j):
            s = s - L[j][k] * L[j][k]
        d = jnp.sqrt(s)
        L[j][j] = d
        dinv[j] = 1.0 / d
        for i in range(j + 1, n):
            t = kval(i, j)
            for k in range(j):
                t = t - L[i][k] * L[j][k]
            L[i][j] = t * dinv[j]
    zero = jnp.zeros_like(dinv[0])
    for j in range(n):                 # X = L⁻¹, column j (only this column is live)
        X = {j: dinv[j]}
        emit(j, j, dinv[j])
        for i in range(j):
            emit(i, j, zero)
        for i in range(j + 1, n):
            t = L[i][j] * X[j]
            for k in range(j + 1, i):
                t = t + L[i][k] * X[k]
            X[i] = -t * dinv[i]
            emit(i, j, X[i])
    return dinv


def _kernel(k_ref, o_ref, *, n: int):
    col = lambda i, j: i * n + j       # noqa: E731  row of the (n·n, lanes) block holding entry (i, j)

    def emit(i, j, v):
        o_ref[col(i, j), :] = v

    _chol_inv_columns(lambda i, j: k_ref[col(i, j), :], n, emit)


def _lanes_call(K, lanes: int, interpret: bool):
    from jax.experimental import pallas as pl

    B, n, _ = K.shape
    Bp = -(-B // lanes) * lanes
    if Bp > B:   # identity padding keeps the padded lanes finite
        K = jnp.concatenate([K, jnp.broadcast_to(jnp.eye(n, dtype=K.dtype), (Bp - B, n, n))], axis=0)
    Kt = _T(K, Bp)                                              # (n·n, Bp): the batch on the lanes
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


class _LaneView:
    """ref[i, :] of one `lanes`-wide group of a wider block: ref[i, off:off + lanes]."""

    def __init__(self, ref, off, lanes):
        self.ref, self.off, self.lanes = ref, off, lanes

    def _idx(self, idx):
        from jax.experimental import pallas as pl
        return idx[0], pl.ds(self.off, self.lanes)

    def __getitem__(self, idx):
        return self.ref[self._idx(idx)]

    def __setitem__(self, idx, v):
        self.ref[self._idx(idx)] = v


def _grouped(kernel, groups: int, lanes: int):
    """A kernel over `groups` lane groups of `lanes` QPs each, one after the other in a loop.
    Why: every QP of a launch is resident at once when the grid is one group per program
    (16384 QPs are ~4 warps per SM), so the loop kernel's S (115 kB per group at m 42) does not
    stay in the L1 between iterations; fewer, longer programs keep fewer groups per SM."""
    if groups == 1:
        return kernel

    def run(*refs):
        def body(g, c):
            kernel(*(_LaneView(r, g * lanes, lanes) for r in refs))
            return c
        jax.lax.fori_loop(0, groups, body, 0)

    return run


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
                 zo_ref, yo_ref, ypo_ref, bo_ref, xo_ref, *, n, m, iters, prox_every, alpha):
    """S and L⁻¹ packed (lower triangles, _tri), Bt = L⁻¹Aᵀ row-major (n, m), every other operand
    one row per entry; writes z, y, y_prev, b and x̃ = K⁻¹(Aᵀ(ρz - y) - q_eff) of the last iterate."""
    from mjx_loco.qp.fused import _schedule

    rd = lambda ref, k: [ref[i, :] for i in range(k)]      # noqa: E731
    z, y, rho, ls, us = rd(z_ref, m), rd(y_ref, m), rd(rv_ref, m), rd(l_ref, m), rd(u_ref, m)
    qs, b = rd(qs_ref, n), rd(b_ref, n)
    sig = sig_ref[0, :]
    inv_rho = [1.0 / r for r in rho]

    def bt(k, j):                     # (L⁻¹Aᵀ)[k, j], Bt is (n, m) row-major
        return Bt_ref[k * m + j, :]

    def X(i, j):                      # L⁻¹[i, j], i >= j
        return X_ref[_tri(i, j), :]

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

    def xtilde(z, y, b):              # admm._x_from_w: x̃ = L⁻ᵀ (L⁻¹Aᵀ w - b), w = ρz - y
        w = [rho[j] * z[j] - y[j] for j in range(m)]
        t = []
        for k in range(n):
            s = -b[k]
            for j in range(m):
                s = s + bt(k, j) * w[j]
            t.append(s)
        xc = []
        for i in range(n):            # L⁻ᵀ t: column i of L⁻¹, entries k >= i
            s = X(i, i) * t[i]
            for k in range(i + 1, n):
                s = s + X(k, i) * t[k]
            xc.append(s)
        return xc

    def refresh(c):                   # admm._solve_flat's prox: x_c = x̃(ρz - y), new b and c
        z, y, yp, b, _ = c
        xc = xtilde(z, y, b)
        r = [qs[i] - sig * xc[i] for i in range(n)]
        bn = []
        for k in range(n):            # b = L⁻¹ (q - σ x_c)
            s = X(k, 0) * r[0]
            for i in range(1, k + 1):
                s = s + X(k, i) * r[i]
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
    for i, v in enumerate(xtilde(z, y, b)):
        xo_ref[i, :] = v


def _packed(M):
    """(B, k, k) -> (B, k(k+1)/2): the lower triangle, rows in _tri order."""
    k = M.shape[-1]
    rows, cols = zip(*[(i, j) for i in range(k) for j in range(i + 1)])
    return M[:, jnp.asarray(rows), jnp.asarray(cols)]


def _T(a, Bp, v=0.0):
    """(B, ...) -> (entries, Bp) float32: the batch on the lane axis, padded lanes filled with v."""
    a = a.astype(jnp.float32)
    if Bp > a.shape[0]:
        a = jnp.pad(a, [(0, Bp - a.shape[0])] + [(0, 0)] * (a.ndim - 1), constant_values=v)
    return a.reshape(Bp, -1).T


def _loop_t(St, Btt, Xt, qst, bt, zt, yt, rvt, lst, ust, sigt, *, n, m, iters, prox_every, alpha, lanes, interpret,
            groups=1):
    """The loop kernel on lane-layout operands (entries, Bp); returns (z, y, y_prev, b, x̃) the same way.
    `groups`: lane groups per program, run one after the other (_grouped); Bp a multiple of
    lanes·groups."""
    from jax.experimental import pallas as pl

    Bp = qst.shape[-1]
    f32 = jnp.float32
    args = (St, Btt, Xt, qst, bt, zt, yt, rvt, lst, ust, sigt)
    w = lanes * groups
    spec = lambda k: pl.BlockSpec((k, w), lambda i: (0, i))     # noqa: E731
    kernel = _grouped(functools.partial(_loop_kernel, n=n, m=m, iters=iters, prox_every=prox_every, alpha=alpha),
                      groups, lanes)
    return pl.pallas_call(
        kernel,
        out_shape=tuple(jax.ShapeDtypeStruct((k, Bp), f32) for k in (m, m, m, n, n)),
        grid=(Bp // w,),
        in_specs=[spec(a.shape[0]) for a in args],
        out_specs=tuple(spec(k) for k in (m, m, m, n, n)),
        interpret=interpret,
        name="mjx_loco_qp_loop_lanes",
        **_compiler_kw(lanes, interpret),
    )(*args)


def _loop_lanes_call(S, Bt, Linv, qs, b, z, y, rho_vec, ls, us, sig, *, iters, prox_every, alpha, lanes,
                     interpret, groups=1):
    Bn, n = qs.shape
    m = ls.shape[-1]
    Bp = -(-Bn // (lanes * groups)) * lanes * groups
    # padded lanes: free rows (ρ = 1, bounds ±1), S = 0, so they stay finite
    out = _loop_t(_T(_packed(S), Bp), _T(Bt, Bp), _T(_packed(Linv), Bp), _T(qs, Bp), _T(b, Bp), _T(z, Bp),
                  _T(y, Bp), _T(rho_vec, Bp, 1.0), _T(ls, Bp, -1.0), _T(us, Bp, 1.0), _T(sig[:, None], Bp),
                  n=n, m=m, iters=iters, prox_every=prox_every, alpha=alpha, lanes=lanes, interpret=interpret,
                  groups=groups)
    return tuple(o.T[:Bn] for o in out[:4])


@functools.lru_cache(maxsize=None)
def _loop_fn(iters: int, prox_every: int, alpha: float, lanes: int, interpret: bool, groups: int = 1):
    kw = dict(iters=iters, prox_every=prox_every, alpha=alpha, lanes=lanes, interpret=interpret, groups=groups)
    return _folded(lambda *args: _loop_lanes_call(*args, **kw))


def _check_groups(groups):
    if not (isinstance(groups, int) and groups >= 1):
        from mjx_loco.common import UsageError
        raise UsageError(f"groups={groups!r}; must be an int >= 1")
    return groups


def loop_call(S, Bt, Linv, qs, b, z, y, rho_vec, ls, us, sig, settings, lanes: int = LANES, interpret=None,
              groups: int = 1):
    """fused.loop_call's contract, one QP per thread: `settings.iters` ADMM iterations with the
    proximal refresh every `prox_every` (no ρ updates) on admm._factor's products, S (B,m,m),
    Bt = L⁻¹Aᵀ (B,n,m), Linv (B,n,n), scaled q (B,n), b (B,n), z, y, rho_vec, ls, us (B,m),
    σ (B,). Returns (z, y, y_prev, b). `groups`: lane groups per program, one after the other."""
    if interpret is None:
        from mjx_loco._compat import on_gpu
        interpret = not on_gpu()
    f = _loop_fn(int(settings.iters), int(settings.prox_every), float(settings.alpha), int(lanes), bool(interpret),
                 _check_groups(groups))
    return f(S, Bt, Linv, qs, b, z, y, rho_vec, ls, us, sig)


# ------------------------------------------------------------------------------------------
# The whole factor and the iterations in lane layout (QPSettings.triangular="lanes" together
# with loop="lanes").
#
# Why: with only L⁻¹ in a lanes kernel, every product still crosses layouts: K goes to lane
# layout and L⁻¹ back, XLA forms L⁻¹Aᵀ and S, and the loop kernel moves S, L⁻¹Aᵀ and L⁻¹ to lane
# layout again. At the controller's size (n 38, m 42) those moves are ~1.5 kB... 6 kB per QP each,
# ~18 ns per QP of HBM traffic in all by the count (BENCHMARKS.md, session 16), next to the
# ~100 ns per QP that 10M QPs/s allows. Here one kernel takes P's lower triangle, A and ρ in lane
# layout, forms K (and σ, as admm._k_matrix) and writes L⁻¹ (packed), L⁻¹Aᵀ, S (packed) and
# b = L⁻¹(q - σx_c); the loop kernel reads them as they are and writes x̃, so nothing goes back
# to the batch-major layout but z, y, y_prev and x̃. (_factor_t without form_k takes K instead:
# the probe's stage row.)

def _gram(load, n_out, n_sum, store, block, weight=None):
    """G[i, j] = Σ_k w_k M[k, i] M[k, j] for j <= i < n_out, k < n_sum, one thread's QP: `load(k, i)`
    loads M[k, i] (i may be traced), `store(i, j, v)` stores G[i, j] (j may be traced). `block`
    columns i are held while a loop runs over the columns j below them (one load of M[k, j] serves
    `block` products); the block's own triangle is unrolled."""
    for i0 in range(0, n_out, block):
        rows = range(i0, min(i0 + block, n_out))
        raw = {i: [load(k, i) for k in range(n_sum)] for i in rows}
        held = raw if weight is None else {i: [w * v for w, v in zip(weight, raw[i])] for i in rows}

        def dot(i, cj, held=held):
            t = held[i][0] * cj[0]
            for k in range(1, n_sum):
                t = t + held[i][k] * cj[k]
            return t

        def body(j, c, rows=rows, dot=dot):
            cj = [load(k, j) for k in range(n_sum)]
            for i in rows:
                store(i, j, dot(i, cj))
            return c

        if i0:
            jax.lax.fori_loop(0, i0, body, 0)
        for i in rows:
            for j in range(i0, i + 1):
                store(i, j, dot(i, raw[j]))


def _factor_kernel(*refs, n, m, block, form_k, sigma=None, max_cond=None):
    """One thread's QP, one row per entry (packed = lower triangle in _tri order, A (m, n)
    row-major). Inputs: form_k False: K packed, A, the fallback diagonal dK (n), r = q - σx_c (n);
    form_k True: P packed, A, ρ (m), q (n), x_c (n), and K = P + σI + Aᵀdiag(ρ)A is formed here
    with σ and dK as admm._k_matrix does. Writes L⁻¹ packed, L⁻¹Aᵀ (n, m) row-major,
    S = (L⁻¹Aᵀ)ᵀ(L⁻¹Aᵀ) packed, b = L⁻¹ r and bad (1.0 where L⁻¹ had a non-finite entry; L⁻¹ is
    then diag(1/dK), as admm._factor replaces it); form_k True also σ (1) and K packed."""
    tri = lambda i, j: i * (i + 1) // 2 + j        # noqa: E731  (i >= j; j may be traced)
    if form_k:
        p_ref, a_ref, rv_ref, q_ref, xc_ref, x_ref, bt_ref, s_ref, b_ref, bad_ref, sig_ref, k_ref = refs
        rho = [rv_ref[k, :] for k in range(m)]

        def store_k(i, j, v):
            k_ref[tri(i, j), :] = p_ref[tri(i, j), :] + v

        _gram(lambda k, i: a_ref[k * n + i, :], n, m, store_k, block, weight=rho)
        rows = [None] * n              # Gershgorin: ‖K0‖∞ from the row sums of |K0|
        for i in range(n):
            for j in range(i + 1):
                v = jnp.abs(k_ref[_tri(i, j), :])
                rows[i] = v if rows[i] is None else rows[i] + v
                if j != i:
                    rows[j] = rows[j] + v
        kmax = rows[0]
        for v in rows[1:]:
            kmax = jnp.maximum(kmax, v)
        sig = jnp.maximum(sigma, kmax / max_cond)
        sig = jnp.where(jnp.isfinite(sig), sig, sigma)
        sig_ref[0, :] = sig

        def kval(i, j):
            v = k_ref[_tri(i, j), :]
            return v + sig if i == j else v

        dk = []
        for i in range(n):
            d = jnp.sqrt(jnp.maximum(jnp.abs(kval(i, i)), sig))
            dk.append(jnp.where(jnp.isfinite(d), d, 1.0))
        r = [q_ref[i, :] - sig * xc_ref[i, :] for i in range(n)]
    else:
        k_ref, a_ref, dk_ref, r_ref, x_ref, bt_ref, s_ref, b_ref, bad_ref = refs
        kval = lambda i, j: k_ref[_tri(i, j), :]    # noqa: E731
        dk = [dk_ref[i, :] for i in range(n)]
        r = [r_ref[i, :] for i in range(n)]
    ok = []

    def emit(i, j, v):
        if i >= j:
            x_ref[_tri(i, j), :] = v
            ok.append(jnp.isfinite(v))

    _chol_inv_columns(kval, n, emit)
    good = ok[0]
    for f in ok[1:]:
        good = good & f
    bad = jnp.logical_not(good)
    bad_ref[0, :] = bad.astype(jnp.float32)
    for i in range(n):                 # the fallback factor where this one failed
        for j in range(i + 1):
            fb = 1.0 / dk[i] if i == j else jnp.zeros_like(dk[i])
            x_ref[_tri(i, j), :] = jnp.where(bad, fb, x_ref[_tri(i, j), :])

    def X(i, j):
        return x_ref[_tri(i, j), :]

    for k in range(n):                 # b = L⁻¹ r
        s = X(k, 0) * r[0]
        for i in range(1, k + 1):
            s = s + X(k, i) * r[i]
        b_ref[k, :] = s
    # L⁻¹Aᵀ[i, k] = Σ_{j<=i} L⁻¹[i, j] A[k, j]: `block` rows of L⁻¹ held, a loop over A's rows k
    # (one load of A[k, j] serves `block` products)
    for i0 in range(0, n, block):
        rows = range(i0, min(i0 + block, n))
        xr = {i: [X(i, j) for j in range(i + 1)] for i in rows}

        def bt_body(k, c, rows=rows, xr=xr):
            a = [a_ref[k * n + j, :] for j in range(rows[-1] + 1)]
            for i in rows:
                t = xr[i][0] * a[0]
                for j in range(1, i + 1):
                    t = t + xr[i][j] * a[j]
                bt_ref[i * m + k, :] = t
            return c

        jax.lax.fori_loop(0, m, bt_body, 0)

    def store_s(i, j, v):
        s_ref[tri(i, j), :] = v

    # S[i, j] = Σ_k L⁻¹Aᵀ[k, i] L⁻¹Aᵀ[k, j]
    _gram(lambda k, i: bt_ref[k * m + i, :], m, n, store_s, block)


FACTOR_BLOCK = 4      # rows of L⁻¹ (columns of L⁻¹Aᵀ) a thread holds per pass in _factor_kernel


def _factor_t(*ops, n, m, lanes, interpret, block=FACTOR_BLOCK, form_k=False, sigma=None, max_cond=None):
    """_factor_kernel on lane-layout operands (entries, Bp): (K packed, A, dK, r), or with form_k
    (P packed, A, ρ, q, x_c). Returns (L⁻¹ packed, L⁻¹Aᵀ, S packed, b, bad) and with form_k also
    (σ, K packed)."""
    from jax.experimental import pallas as pl

    Bp = ops[0].shape[-1]
    f32 = jnp.float32
    nt, mt = n * (n + 1) // 2, m * (m + 1) // 2
    spec = lambda k: pl.BlockSpec((k, lanes), lambda i: (0, i))     # noqa: E731
    outs = (nt, n * m, mt, n, 1) + ((1, nt) if form_k else ())
    kw = dict(sigma=float(sigma), max_cond=float(max_cond)) if form_k else {}
    return pl.pallas_call(
        functools.partial(_factor_kernel, n=n, m=m, block=block, form_k=form_k, **kw),
        out_shape=tuple(jax.ShapeDtypeStruct((k, Bp), f32) for k in outs),
        grid=(Bp // lanes,),
        in_specs=[spec(a.shape[0]) for a in ops],
        out_specs=tuple(spec(k) for k in outs),
        interpret=interpret,
        name="mjx_loco_qp_factor_lanes",
        **_compiler_kw(lanes, interpret),
    )(*ops)


def _core_flat(P, A, rho_vec, qs, xc, z, y, ls, us, *, iters, prox_every, alpha, lanes, interpret, groups, sigma,
               max_cond):
    Bn, n = qs.shape
    m = ls.shape[-1]
    Bp = -(-Bn // (lanes * groups)) * lanes * groups
    # padded lanes: P = 0 and A = 0 give K = σI, ρ = 1, bounds ±1 (free rows): finite throughout
    Xt, Btt, St, bt, badt, sigt, _ = _factor_t(
        _T(_packed(P), Bp), _T(A, Bp), _T(rho_vec, Bp, 1.0), _T(qs, Bp), _T(xc, Bp), n=n, m=m, lanes=lanes,
        interpret=interpret, form_k=True, sigma=sigma, max_cond=max_cond)
    out = _loop_t(St, Btt, Xt, _T(qs, Bp), bt, _T(z, Bp), _T(y, Bp), _T(rho_vec, Bp, 1.0), _T(ls, Bp, -1.0),
                  _T(us, Bp, 1.0), sigt, n=n, m=m, iters=iters, prox_every=prox_every,
                  alpha=alpha, lanes=lanes, interpret=interpret, groups=groups)
    zo, yo, ypo, _, xo = (o.T[:Bn] for o in out)
    return zo, yo, ypo, xo, badt[0, :Bn] > 0.5


@functools.lru_cache(maxsize=None)
def _core_fn(iters: int, prox_every: int, alpha: float, lanes: int, interpret: bool, groups: int, sigma: float,
             max_cond: float):
    kw = dict(iters=iters, prox_every=prox_every, alpha=alpha, lanes=lanes, interpret=interpret, groups=groups,
              sigma=sigma, max_cond=max_cond)
    return _folded(lambda *args: _core_flat(*args, **kw))


def factor_and_loop(P, A, rho_vec, qs, xc, z, y, ls, us, settings, max_cond: float, lanes: int = LANES,
                    interpret=None, groups: int = 1):
    """admm._solve_flat's factorisation and iterations in two lanes kernels (the layout is kept
    between them), on the scaled QP: P (B,n,n) symmetric, A (B,m,n), ρ (B,m), q (B,n), the
    proximal centre x_c (B,n), z, y, ls, us (B,m). K = P + σI + Aᵀdiag(ρ)A is formed in the
    factor kernel, σ raised per QP to ‖K‖∞/max_cond as admm._k_matrix does (σ_min =
    settings.sigma). Returns (z, y, y_prev, x̃, bad): the last iterates,
    x̃ = K⁻¹(Aᵀ(ρz - y) - q + σx_c) as admm._x_from_w, and bad (B,) where the factor failed and
    diag(1/√diag K) stood in for L⁻¹. `groups`: the loop kernel's lane groups per program
    (loop_call)."""
    if interpret is None:
        from mjx_loco._compat import on_gpu
        interpret = not on_gpu()
    f = _core_fn(int(settings.iters), int(settings.prox_every), float(settings.alpha), int(lanes), bool(interpret),
                 _check_groups(groups), float(settings.sigma), float(max_cond))
    return f(P, A, rho_vec, qs, xc, z, y, ls, us)
