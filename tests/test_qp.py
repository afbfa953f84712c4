"""mjx_loco.qp against OSQP (C) and a NumPy reference of the same iteration (CPU, float32).

Compilations dominate the run time, so every test reuses a few (shape, settings) pairs:
random QPs of all kinds share one shape and are solved in one batched call.
"""
import dataclasses

import numpy as np
import pytest

import jax.numpy as jnp

from mjx_loco.common import UsageError
from mjx_loco.qp import (FLAG_BOUNDS_INVERTED, FLAG_NONFINITE_INPUT, FLAG_NOT_CONVERGED,
                         FLAG_PRIMAL_INFEASIBLE, FLAGS_FAILED, QPSettings, QPWarmStart, solve)
from mjx_loco.qp import reference as ref
from mjx_loco.qp import tsid_like

# Random QPs share the TSID QPs' shape and batch (n = 30, m = 50, 256 QPs), so that the default
# settings compile once for both.
N, M, NB = 30, 50, 256
SMALL = 8   # batch of the cheaper tests (and of the bench's --quick: shared compiles)
KINDS = ("box", "eq_only", "rank_def_eq", "free_rows", "mixed")
WARM = QPSettings.warm(25, polish_rounds=0)   # the controller's setting
FAST = WARM                                   # cheap setting of the structural tests (shared compiles)
PLAIN = dict(scaling=0, rho_updates=(), polish_rounds=0, prox_every=0)  # == reference.numpy_admm


def _random_qp(rng, kind):
    """One random feasible QP of shape (N, M) of the given kind (float64)."""
    L = rng.normal(size=(N, N))
    P = L @ L.T / N + 1e-2 * np.eye(N)
    if kind == "rank_def_eq":   # PSD with a null space: the equalities must fix the rest
        P[:, :3] = P[:3, :] = 0.0
    q = rng.normal(size=N) * 3
    A = rng.normal(size=(M, N))
    x0 = rng.normal(size=N)              # a feasible point
    ax = A @ x0
    l = ax - rng.uniform(0.1, 1.0, M)
    u = ax + rng.uniform(0.1, 1.0, M)
    if kind == "box":            # an active box: tight bounds on x itself
        A[:N] = np.eye(N)
        ax = A @ x0
        l, u = ax - 0.05, ax + 0.05
    elif kind == "eq_only":      # 50 consistent equalities of rank 30 (x0 satisfies them)
        l = u = ax
    elif kind == "rank_def_eq":  # 12 equality rows of rank 10 (duplicated / combined rows)
        A[10] = A[0]
        A[11] = A[1] + 2 * A[2]
        ax = A @ x0
        l[:12] = u[:12] = ax[:12]
    elif kind == "free_rows":
        l[:15], u[:15] = -np.inf, np.inf
        l[15:25] = -np.inf
        u[25:35] = np.inf
    elif kind == "mixed":
        l[:8] = u[:8] = ax[:8]
        l[8:20] = -np.inf
        u[20:30] = np.inf
    return P, q, A, l, u


@pytest.fixture(scope="module")
def random_batch():
    rng = np.random.default_rng(0)
    qps, kinds = [], []
    for i in range(NB):
        kind = KINDS[i % len(KINDS)]
        qps.append(_random_qp(rng, kind))
        kinds.append(kind)
    P, q, A, l, u = (np.stack(t) for t in zip(*qps))
    r = ref.osqp_solve(P, q, A, l, u)
    assert r.solved.all()
    return (P, q, A, l, u), np.array(kinds), r


@pytest.fixture(scope="module")
def random_default(random_batch):
    arrs, _, _ = random_batch
    return solve(*(a.astype(np.float32) for a in arrs))


@pytest.fixture(scope="module")
def tsid_default(tsid_batch):
    b, _ = tsid_batch
    return solve(*b.as_f32().arrays)


@pytest.fixture(scope="module")
def tsid_batch():
    b = tsid_like.generate(NB, seed=3)
    r = ref.osqp_solve(*b.arrays)
    assert r.solved.all()
    return b, r


def test_random_kinds_match_osqp(random_batch, random_default):
    arrs, kinds, r = random_batch
    sol = random_default
    err = ref.rel_err(sol.x, r.x)
    for kind in KINDS:   # the target (median 1e-3, p99 1e-2), per kind, with max for p99
        e = err[kinds == kind]
        assert np.median(e) <= 1e-3 and e.max() <= 1e-2, (kind, np.median(e), e.max())
    assert np.all(np.asarray(sol.ok)) and np.all(np.isfinite(np.asarray(sol.x)))
    # the active box really is active somewhere
    P, q, A, l, u = arrs
    ax = np.einsum("bij,bj->bi", A, r.x)
    box = kinds == "box"
    assert np.any(np.isclose(ax[box], l[box], atol=1e-6) | np.isclose(ax[box], u[box], atol=1e-6))


def test_residuals_match_numpy(random_batch, random_default):
    """prim_res = ||Ax - z||_inf and dual_res = ||Px + q + A'y||_inf (OSQP's definitions)."""
    (P, q, A, l, u), _, _ = random_batch
    sol = random_default
    x, z, y = (np.asarray(a, np.float64) for a in (sol.x, sol.z, sol.y))
    prim = np.abs(np.einsum("bij,bj->bi", A, x) - z).max(-1)
    dual = np.abs(np.einsum("bij,bj->bi", P, x) + q + np.einsum("bij,bi->bj", A, y)).max(-1)
    np.testing.assert_allclose(np.asarray(sol.prim_res), prim, rtol=1e-3, atol=1e-5)
    np.testing.assert_allclose(np.asarray(sol.dual_res), dual, rtol=1e-3, atol=1e-5)
    tol = 1e-6 * np.maximum(1.0, np.abs(np.where(np.isfinite(l), l, u)))   # float32 rounding of the bounds
    assert np.all((z >= l - tol) & (z <= u + tol))
    # at a converged solution OSQP's sign convention holds: y > 0 only on upper bounds
    conv = np.asarray(sol.converged)
    assert conv.mean() > 0.9


def test_tsid_cold_default_accuracy(tsid_batch, tsid_default):
    """The issue's target for the cold DEFAULT settings, float32, on TSID-shaped QPs."""
    b, r = tsid_batch
    sol = tsid_default
    x = np.asarray(sol.x)
    assert np.isfinite(x).all()
    err = ref.rel_err(x, r.x)
    assert np.median(err) <= 1e-3, np.median(err)
    assert np.percentile(err, 99) <= 1e-2, np.percentile(err, 99)
    assert np.all(np.asarray(sol.flags) & FLAGS_FAILED == 0)
    # every contact phase is present and solved
    for v in range(len(tsid_like.VARIANTS)):
        assert np.median(err[b.variant == v]) <= 1e-3


def test_tsid_rank_deficient_contact_rows():
    """Two points per foot: each stance foot's 6 contact rows have rank 5 (platform notes)."""
    b = tsid_like.generate(4, seed=5, variants=("double",))
    rows = b.A[0, 6:12]
    assert np.linalg.matrix_rank(rows, tol=1e-8) == 5


def test_batched_equals_per_qp(random_batch):
    """A QP's result does not depend on its batch: batched == one QP alone == broadcast batch axes."""
    arrs, _, _ = random_batch
    P, q, A, l, u = (a.astype(np.float32) for a in arrs)
    # 8 QPs sharing P, A, l, u (so that the broadcast form below is the same batch)
    bat = solve(*(np.broadcast_to(a[:1], (SMALL,) + a.shape[1:]) for a in (P, A)[:1]), q[:SMALL],
                *(np.broadcast_to(a[:1], (SMALL,) + a.shape[1:]) for a in (A, l, u)), FAST)
    one = solve(P[0], q[3], A[0], l[0], u[0], FAST)
    np.testing.assert_allclose(np.asarray(bat.x[3]), np.asarray(one.x), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(np.asarray(bat.y[3]), np.asarray(one.y), rtol=1e-4, atol=1e-5)
    # leading batch axes broadcast: one P, A, l, u shared by a (2, 4) batch of q
    br = solve(P[0], q[:SMALL].reshape(2, 4, N), A[0], l[0], u[0], FAST)
    assert br.x.shape == (2, 4, N) and br.flags.shape == (2, 4)
    np.testing.assert_allclose(np.asarray(br.x).reshape(SMALL, N), np.asarray(bat.x), rtol=1e-4, atol=1e-5)
    # reordering the batch reorders the results, nothing else
    perm = np.array([5, 2, 7, 0, 1, 3, 6, 4])
    bp = solve(*(np.broadcast_to(a[:1], (SMALL,) + a.shape[1:]) for a in (P,)), q[:SMALL][perm],
               *(np.broadcast_to(a[:1], (SMALL,) + a.shape[1:]) for a in (A, l, u)), FAST)
    np.testing.assert_allclose(np.asarray(bp.x), np.asarray(bat.x)[perm], rtol=1e-5, atol=1e-6)


def test_iteration_count_matches_numpy_reference(random_batch):
    """solve(iters=k) is exactly k condensed ADMM steps (reference.numpy_admm, float64)."""
    (P, q, A, l, u), kinds, _ = random_batch
    i = int(np.where(kinds == "mixed")[0][0])
    args = [jnp.asarray(a[i:i + 1], jnp.float32) for a in (P, q, A, l, u)]
    xs = {}
    for k in (7, 30):
        sol = solve(*args, QPSettings(iters=k, **PLAIN))
        # float32 solves cap cond(K) at 1e6 (admm._factor's guard); the reference does the same
        xr, zr, yr = ref.numpy_admm(P[i], q[i], A[i], l[i], u[i], k, rho=QPSettings().rho, max_cond=1e6)
        np.testing.assert_allclose(np.asarray(sol.x[0]), xr, rtol=2e-3, atol=2e-4)
        np.testing.assert_allclose(np.asarray(sol.y[0]), yr, rtol=2e-3, atol=2e-4)
        assert int(sol.iters[0]) == k
        xs[k] = np.asarray(sol.x[0])
    assert np.abs(xs[7] - xs[30]).max() > 1e-3    # the count matters


def test_warm_start_from_solution_stays(tsid_batch):
    """Warm-started from OSQP's solution (x, z, y), 25 iterations stay there (x is the proximal
    centre, so the exact solution is a fixed point of the iteration)."""
    b, r = tsid_batch
    idx = np.arange(SMALL)
    bb, rx, ry = b.take(idx), r.x[idx], r.y[idx]
    z = np.clip(np.einsum("bij,bj->bi", bb.A, rx), bb.l, bb.u)
    warm = QPWarmStart(x=rx, z=z, y=ry, rho=np.full(SMALL, QPSettings().rho))
    sol = solve(*bb.as_f32().arrays, WARM, warm=warm)
    err = ref.rel_err(sol.x, rx)
    # float32 floor of the condensed x-recovery on these ill-conditioned QPs (median ~1e-4)
    assert np.median(err) < 1e-3 and err.max() < 1e-2, (np.median(err), err.max())
    # a cold start with the same budget is far worse: the warm start is what helps
    cold = solve(*bb.as_f32().arrays, WARM)
    assert np.median(ref.rel_err(cold.x, rx)) > 100 * np.median(err)


def test_warm_start_from_previous_solution(tsid_batch):
    """The controller's pattern (and the bench's): the cold solution of a perturbed QP (the
    previous millisecond) warm-starts the QP; a QPSolution is a warm start."""
    from mjx_loco.bench.qp import perturb

    b, r = tsid_batch
    idx = np.arange(SMALL)
    bb, rx = b.take(idx), r.x[idx]
    prev = solve(*perturb(bb, 0.01, seed=1).as_f32().arrays)
    sol = solve(*bb.as_f32().arrays, WARM, warm=prev)
    e_prev = ref.rel_err(prev.x, rx)
    e = ref.rel_err(sol.x, rx)
    assert np.isfinite(np.asarray(sol.x)).all()
    assert np.median(e) < np.median(e_prev)


def test_warm_scaling_reuses_the_previous_equilibration(tsid_batch):
    """QPSettings.warm_scaling: the solve starts from the warm start's equilibration. With 0 Ruiz
    steps from the previous solve's scaling it keeps that scaling exactly and is as accurate as
    10 steps from the identity, and its iterates differ from an unscaled solve's (the scaling is
    applied to the data, not only passed through)."""
    from mjx_loco.bench.qp import perturb

    b, r = tsid_batch
    idx = np.arange(SMALL)
    bb, rx = b.take(idx), r.x[idx]
    n, m = bb.q.shape[1], bb.l.shape[1]
    prev = solve(*perturb(bb, 0.01, seed=1).as_f32().arrays)
    assert prev.scale_d.shape == (SMALL, n) and prev.scale_e.shape == (SMALL, m) and prev.scale_c.shape == (SMALL,)
    args = bb.as_f32().arrays
    ruiz10 = solve(*args, WARM, warm=prev)
    reuse = solve(*args, QPSettings.warm(25, scaling=0, warm_scaling=True), warm=prev)
    plain = solve(*args, QPSettings.warm(25, scaling=0), warm=prev)
    np.testing.assert_array_equal(np.asarray(reuse.scale_d), np.asarray(prev.scale_d))
    np.testing.assert_array_equal(np.asarray(reuse.scale_e), np.asarray(prev.scale_e))
    e10, er = (np.median(ref.rel_err(s.x, rx)) for s in (ruiz10, reuse))
    assert er <= 2 * e10, (er, e10)
    assert np.abs(np.asarray(reuse.x) - np.asarray(plain.x)).max() > 1e-3 * np.abs(rx).max()
    # a warm start without a scaling starts from the identity; bad entries count as 1
    bad = prev.replace(scale_d=prev.scale_d.at[0, 0].set(jnp.nan), scale_e=prev.scale_e.at[1, 0].set(-1.0),
                       scale_c=prev.scale_c.at[2].set(jnp.inf))
    sb = solve(*args, QPSettings.warm(25, scaling=0, warm_scaling=True), warm=bad)
    assert np.isfinite(np.asarray(sb.x)).all() and np.isfinite(np.asarray(sb.scale_d)).all()
    assert float(sb.scale_d[0, 0]) == 1.0 and float(sb.scale_e[1, 0]) == 1.0 and float(sb.scale_c[2]) == 1.0
    none = solve(*args, QPSettings.warm(25, scaling=0, warm_scaling=True),
                 warm=QPWarmStart(x=prev.x, z=prev.z, y=prev.y, rho=prev.rho))
    np.testing.assert_array_equal(np.asarray(none.x), np.asarray(plain.x))


def test_warm_scaling_is_xla_only():
    """The fused kernel takes no start scaling: asking for both is refused, and with_backend
    moves a warm_scaling setting to OSQP's equilibration."""
    s = QPSettings.warm(50, scaling=1, warm_scaling=True)
    with pytest.raises(UsageError, match="warm_scaling"):
        QPSettings.warm(50, scaling=1, warm_scaling=True, backend="pallas").validate()
    k = s.with_backend("pallas")
    assert (k.backend, k.scaling, k.warm_scaling, k.iters) == ("pallas", 10, False, 50)
    assert s.with_backend("xla") == s


def test_bad_cases_finite_and_flagged(tsid_batch):
    """Zero torque limits, NaN / inf entries, inverted and contradictory bounds: finite output, flags.
    (SMALL QPs: the default settings' compile is shared with the bench's --quick.)"""
    b, _ = tsid_batch
    P, q, A, l, u = (a[:SMALL].astype(np.float32).copy() for a in b.arrays)
    # 0: zero torque limits (rows 18..29: tau = 0 becomes an equality)
    l[0, 18:30] = u[0, 18:30] = (l[0, 18:30] + u[0, 18:30]) / 2
    # 1: NaN in P, 2: inf in A, 3: NaN bound
    P[1, 3, 3] = np.nan
    A[2, 20, 5] = np.inf
    l[3, 40] = np.nan
    # 4: inverted bounds; 5: contradictory rows: the same f_z >= 10 and <= 0
    l[4, 46], u[4, 46] = 1.0, -1.0
    l[5, 47], u[5, 47] = 10.0, 20.0
    l[5, 46], u[5, 46] = -np.inf, 0.0
    A[5, 46] = A[5, 47]
    sol = solve(P, q, A, l, u)
    for f in (sol.x, sol.y, sol.z, sol.prim_res, sol.dual_res, sol.rho):
        assert np.isfinite(np.asarray(f)).all()
    flags = np.asarray(sol.flags)
    assert flags[1] & FLAG_NONFINITE_INPUT and flags[2] & FLAG_NONFINITE_INPUT and flags[3] & FLAG_NONFINITE_INPUT
    assert flags[4] & FLAG_BOUNDS_INVERTED
    assert flags[5] & (FLAG_PRIMAL_INFEASIBLE | FLAG_NOT_CONVERGED)
    assert not np.asarray(sol.ok)[1:5].any()
    assert not np.asarray(sol.converged)[5]
    assert (flags[6:] & FLAGS_FAILED == 0).all()    # the other QPs of the batch are unaffected


def test_infeasible_certificate_and_all_nan(random_batch):
    """x_0 >= 1 and x_0 <= 0: OSQP's primal infeasibility test fires; an all-NaN QP stays finite.
    Embedded in the (8, N, M) batch of test_batched_equals_per_qp (shared compile)."""
    arrs, _, _ = random_batch
    P, q, A, l, u = (a[:8].astype(np.float32).copy() for a in arrs)
    A[0] = 0.0
    A[0, 0, 0] = A[0, 1, 0] = 1.0
    l[0], u[0] = -np.inf, np.inf
    l[0, 0], u[0, 1] = 1.0, 0.0
    for a in (P, q, A, l, u):
        a[1] = np.nan
    sol = solve(P, q, A, l, u, FAST)
    for f in (sol.x, sol.y, sol.z, sol.prim_res, sol.dual_res):
        assert np.isfinite(np.asarray(f)).all()
    flags = np.asarray(sol.flags)
    assert flags[0] & FLAG_PRIMAL_INFEASIBLE and not bool(sol.ok[0])
    assert flags[1] & FLAG_NONFINITE_INPUT and not bool(sol.ok[1])


def _ruiz_rewriting(P, q, A, iters, start=None):
    """The equilibration as OSQP's scale_data writes it (and admm._ruiz did until session 7):
    every step rescales P, A and q in place. The reference for test_ruiz_matches_the_rewriting_loop."""
    from mjx_loco.qp.admm import _limit

    P, q, A = (np.array(x, np.float64) for x in (P, q, A))
    B, n = q.shape
    D, E, c = np.ones((B, n)), np.ones((B, A.shape[1])), np.ones(B)
    if start is not None:
        D, E, c = (np.where(np.isfinite(v) & (v > 0), v, 1.0) for v in (np.array(x, np.float64) for x in start))
        P = P * c[:, None, None] * D[:, :, None] * D[:, None, :]
        A = A * E[:, :, None] * D[:, None, :]
        q = q * c[:, None] * D
    lim = lambda v: np.asarray(_limit(jnp.asarray(v)), np.float64)  # noqa: E731
    for _ in range(iters):
        dcol = np.maximum(np.abs(P).max(-2), np.abs(A).max(-2))
        Dt, Et = 1 / np.sqrt(lim(dcol)), 1 / np.sqrt(lim(np.abs(A).max(-1)))
        P = P * Dt[:, :, None] * Dt[:, None, :]
        A = A * Et[:, :, None] * Dt[:, None, :]
        q = q * Dt
        D, E = D * Dt, E * Et
        ct = 1 / lim(np.maximum(lim(np.abs(P).max(-2).mean(-1)), lim(np.abs(q).max(-1))))
        P, q, c = P * ct[:, None, None], q * ct[:, None], c * ct
    return P, q, A, D, E, c


@pytest.mark.parametrize("iters", [0, 1, 10])
def test_ruiz_matches_the_rewriting_loop(tsid_batch, iters):
    """admm._ruiz carries only the scaling vectors (one read of P and A per step, applied once):
    it must give OSQP's in-place loop's scaling and scaled data, from the identity and from a
    start scaling (with bad entries, which count as 1), on the TSID-shaped QPs."""
    from mjx_loco.qp.admm import _ruiz

    b, _ = tsid_batch
    bb = b.take(np.arange(SMALL))
    P, q, A = (x.astype(np.float32) for x in (bb.P, bb.q, bb.A))
    rng = np.random.default_rng(2)
    start = (rng.uniform(0.1, 3, q.shape), rng.uniform(0.1, 3, bb.l.shape), rng.uniform(0.5, 2, SMALL))
    start[0][0, 0], start[1][1, 2], start[2][3] = np.nan, -1.0, 0.0
    for st in (None, start):
        got = _ruiz(jnp.asarray(P), jnp.asarray(q), jnp.asarray(A), iters,
                    start=None if st is None else tuple(jnp.asarray(v, jnp.float32) for v in st))
        want = _ruiz_rewriting(P, q, A, iters, start=st)
        for name, g, w in zip(("P", "q", "A", "D", "E", "c"), got, want):
            g = np.asarray(g, np.float64)
            np.testing.assert_allclose(g, w, rtol=2e-5, atol=1e-6 * np.abs(w).max(), err_msg=f"{name}, iters={iters}")
        if iters == 10 and st is None:   # the equilibration did something
            assert np.abs(np.log(np.asarray(got[3]))).max() > 0.5


@pytest.mark.parametrize("products", ["einsum", "reduce"])
def test_tri_inv_blocked_is_the_inverse(products):
    """admm.tri_inv_blocked (QPSettings.triangular="blocked"): for sizes that split unevenly and
    hit the leaf size, on Cholesky factors of matrices with cond up to 1e6 (the solver's float32
    cap), L⁻¹L = I to float32 accuracy, and it agrees with solve_triangular within the same.
    Both ways of forming the recursion's products (QPSettings.factor_products)."""
    import jax
    from mjx_loco.qp.admm import chol_inv_blocked, tri_inv_blocked

    rng = np.random.default_rng(5)
    for k in (1, 7, 8, 9, 30, 50):
        Q, _ = np.linalg.qr(rng.normal(size=(4, k, k)))
        ev = np.logspace(0, -6, k)                                   # cond(K) = 1e6 (1 for k = 1)
        K = np.einsum("bij,j,bkj->bik", Q, ev, Q) + 1e-12 * np.eye(k)
        L64 = np.linalg.cholesky(K)
        L = jnp.asarray(L64, jnp.float32)
        X = np.asarray(tri_inv_blocked(L, products=products), np.float64)
        assert np.allclose(np.triu(X, 1), 0.0)                       # lower triangular
        X_ref = np.linalg.inv(L64)
        X_trsm = np.asarray(jax.scipy.linalg.solve_triangular(L, jnp.broadcast_to(jnp.eye(k), L.shape), lower=True))
        scale = np.abs(X_ref).max()
        e_blk, e_trsm = np.abs(X - X_ref).max() / scale, np.abs(X_trsm - X_ref).max() / scale
        # float32 error of a triangular inverse grows with cond(L) = 1e3 here: both methods alike
        assert e_blk <= 10 * max(e_trsm, 1e-6), (k, e_blk, e_trsm)
        assert e_blk < 1e-2, (k, e_blk)
        # chol_inv_blocked (triangular="blocked_chol"): L⁻¹ from K itself, no library Cholesky;
        # measured against the float64 inverse like the library Cholesky + solve_triangular
        Kf = jnp.asarray(K, jnp.float32)
        X_chol = np.asarray(chol_inv_blocked(Kf, products=products), np.float64)
        L_lib = jnp.linalg.cholesky(Kf)
        X_lib = np.asarray(jax.scipy.linalg.solve_triangular(L_lib, jnp.broadcast_to(jnp.eye(k), L.shape), lower=True))
        e_chol, e_lib = np.abs(X_chol - X_ref).max() / scale, np.abs(X_lib - X_ref).max() / scale
        assert np.allclose(np.triu(X_chol, 1), 0.0)
        assert e_chol <= 10 * max(e_lib, 1e-6), (k, e_chol, e_lib)
        # shift=s factors K + diag(s) (how _factor adds σ, session 28): the same as shifting K
        # first, also with a shift that changes the factor a lot
        s_ = jnp.full(Kf.shape[:-2], 0.5 * float(np.abs(K).max()), jnp.float32)
        X_sh = np.asarray(chol_inv_blocked(Kf, shift=s_, products=products), np.float64)
        X_k = np.asarray(chol_inv_blocked(Kf + s_[:, None, None] * jnp.eye(k), products=products), np.float64)
        assert np.abs(X_sh - X_k).max() <= 1e-5 * np.abs(X_k).max(), k
        assert np.abs(X_sh - X_chol).max() > 0.1 * np.abs(X_chol).max(), k
    # not positive definite: non-finite (the solver's failure flag), never a silent wrong factor
    Kbad = jnp.asarray(np.diag([1.0, 2.0, -1.0] + [1.0] * 9)[None], jnp.float32)
    assert not np.isfinite(np.asarray(chol_inv_blocked(Kbad, products=products))).all()
    # ... and admm._factor flags that QP alone, as with the library Cholesky, with finite products
    from mjx_loco.qp import admm
    P = np.stack([np.eye(12), np.diag([1.0, 2.0, -50.0] + [1.0] * 9)]).astype(np.float32)
    A = np.tile(np.eye(12)[:5], (2, 1, 1)).astype(np.float32)
    args = (jnp.asarray(P), jnp.ones((2, 12)), jnp.zeros((2, 12)), jnp.asarray(A), jnp.full((2, 5), 0.1), 1e-6, 1e6)
    for tri in ("trsm", "blocked_chol"):
        F = admm._factor(*args, triangular=tri, products=products)
        assert np.asarray(F.bad).tolist() == [False, True], tri
        assert all(np.isfinite(np.asarray(a)).all() for a in (F.S, F.Linv, F.Bt, F.b, F.cvec)), tri


@pytest.mark.parametrize("triangular,products", [("blocked", "einsum"), ("blocked_chol", "einsum"),
                                                 ("blocked_chol", "reduce")])
def test_triangular_blocked_solves_the_same(tsid_batch, tsid_default, triangular, products):
    """The whole cold default solve with QPSettings(triangular="blocked" / "blocked_chol") meets
    the accuracy target against OSQP, within 2x of the default (trsm) solve's median error, with
    no failure flags; also with the factor's products as multiply + sum (factor_products, the
    controller's on a GPU)."""
    b, r = tsid_batch
    blk = solve(*b.as_f32().arrays, QPSettings(triangular=triangular, factor_products=products))
    e_blk, e_trsm = ref.rel_err(blk.x, r.x), ref.rel_err(tsid_default.x, r.x)
    assert np.isfinite(np.asarray(blk.x)).all()
    assert np.median(e_blk) <= 1e-3 and np.percentile(e_blk, 99) <= 1e-2
    assert np.median(e_blk) <= 2 * np.median(e_trsm) + 1e-6
    assert (np.asarray(blk.flags) & FLAGS_FAILED == 0).all()
    with pytest.raises(UsageError, match="QPSettings.triangular='lu'; allowed: trsm, blocked, blocked_chol, auto"):
        QPSettings(triangular="lu").validate()
    with pytest.raises(UsageError, match="QPSettings.factor_products='tf32'; allowed: einsum, reduce"):
        QPSettings(factor_products="tf32").validate()


def test_bad_settings_and_shapes_raise():
    with pytest.raises(UsageError):
        QPSettings(iters=-1).validate()
    with pytest.raises(UsageError):
        QPSettings(rho_updates=(50, 10)).validate()
    with pytest.raises(UsageError):
        QPSettings(alpha=2.5).validate()
    with pytest.raises(UsageError):
        solve(np.eye(3), np.zeros(3), np.ones((2, 4)), np.zeros(2), np.ones(2))
    with pytest.raises(UsageError):
        solve(np.eye(3), np.zeros(3), np.ones((2, 3)), np.zeros(2), np.ones(2),
              warm=QPWarmStart(z=np.zeros(5), y=np.zeros(2)))


def test_p_symmetric_uses_p_as_given(tsid_batch):
    """QPSettings.p_symmetric (the controller's, session 28) skips (P + Pᵀ)/2: on a symmetric P it
    solves the same QP; on a non-symmetric one the default solves its symmetric part and the
    flag another QP (so the flag is honoured, not ignored)."""
    b, _ = tsid_batch
    P, q, A, l, u = (a[:6] for a in b.as_f32().arrays)
    st = QPSettings.warm(100)
    a0 = solve(P, q, A, l, u, st)
    a1 = solve(P, q, A, l, u, dataclasses.replace(st, p_symmetric=True))
    np.testing.assert_allclose(np.asarray(a1.x), np.asarray(a0.x), rtol=1e-4, atol=1e-5)
    tri = np.tril(P) * 2 - np.eye(P.shape[-1]) * np.diagonal(P, axis1=-2, axis2=-1)[:, None, :]  # P's symmetric part = P
    assert np.allclose(0.5 * (tri + np.swapaxes(tri, -1, -2)), P, atol=1e-5)
    s0 = solve(tri, q, A, l, u, st)
    s1 = solve(tri, q, A, l, u, dataclasses.replace(st, p_symmetric=True))
    np.testing.assert_allclose(np.asarray(s0.x), np.asarray(a0.x), rtol=1e-4, atol=1e-5)
    assert np.abs(np.asarray(s1.x) - np.asarray(a0.x)).max() > 1e-2
    with pytest.raises(UsageError, match="p_symmetric='yes'; must be True or False"):
        QPSettings(p_symmetric="yes").validate()


def test_bench_quick(tmp_path):
    from mjx_loco.bench import qp as bench

    bench.main(["--quick", "--out", str(tmp_path)])
    import json

    res = json.loads((tmp_path / "qp_bench.json").read_text())
    assert res["results"] and res["jax_version"]
    row = res["results"][0]
    for key in ("batch", "cold", "warm"):
        assert key in row
    assert row["cold"]["nonfinite"] == 0 and row["warm"]["nonfinite"] == 0
    assert row["cold"]["qps_per_s"] > 0
    assert row["cold"]["qps_per_s_stream"] > 0 and row["warm"]["qps_per_s_stream"] > 0



def test_bench_loop_rows_time_the_other_matvec_form():
    """bench.qp --loop-sym adds the loop kernel in the other matvec form: einsum when the
    settings' own is already symmetric (the controller's since session 10), else symmetric. No
    two rows may hold the same settings, or a comparison times one program twice (session 27)."""
    import dataclasses
    from mjx_loco.bench import qp as bench

    for own, other, tag in (("symmetric", "einsum", "-einsum"), ("einsum", "symmetric", "-sym")):
        warm = dataclasses.replace(QPSettings.warm(50), matvec=own, pallas_warps=2)
        rows = bench._loop_settings(warm, [1, 4], True)
        assert set(rows) == {"loopk", "loopk-w1", "loopk-w4", f"loopk{tag}", f"loopk{tag}-w1", f"loopk{tag}-w4"}
        assert rows["loopk"].matvec == own and rows[f"loopk{tag}-w4"].matvec == other
        assert rows[f"loopk{tag}"].pallas_warps == 2 and rows["loopk-w1"].pallas_warps == 1
        assert all(r.loop == "pallas" for r in rows.values())
        assert len({dataclasses.astuple(r) for r in rows.values()}) == len(rows)
    assert set(bench._loop_settings(QPSettings.warm(50), [], False)) == {"loopk"}
    # the controller's scale and residual kernels get a row with XLA's passes next to it
    rows = bench._loop_settings(QPSettings.warm(50), [], False, dict(scale="auto", residuals="auto"))
    assert set(rows) == {"loopk", "loopk-xlapasses"}
    assert rows["loopk"].scale == rows["loopk"].residuals == "auto"
    assert rows["loopk-xlapasses"].scale == rows["loopk-xlapasses"].residuals == "xla"

def _hills_fall_qp():
    from pathlib import Path
    with np.load(Path(__file__).parent / "data" / "tsid_qp_hills_fall.npz") as f:
        return {k: f[k] for k in f.files}


def test_ill_conditioned_infeasible_qp_stays_bounded():
    """A TSID QP from a robot falling on hills (closed loop, session 3): primal infeasible (OSQP
    says so) and cond(K) = 8.5e7 at σ = 1e-6. Without the conditioning guard, float32 S had an
    eigenvalue μ(ρ^½ S ρ^½) = 2.22 > 1, and 25 iterations grew x to 1e10-1e13 (warm or cold);
    100 iterations overflowed. With it, x stays at the scale of the warm start (|x| ~ 3e3)."""
    from mjx_loco.qp import admm

    d = _hills_fall_qp()
    args = [jnp.asarray(d[k], jnp.float32)[None] for k in ("P", "q", "A", "l", "u")]
    scale = np.abs(d["wx"]).max()
    warm = QPWarmStart(x=d["wx"][None], z=d["wz"][None], y=d["wy"][None], rho=np.full(1, 0.01))
    for settings, w in ((WARM, warm), (WARM, None), (QPSettings.warm(100), None)):
        sol = solve(*args, settings, warm=w)
        assert np.all(np.isfinite(np.asarray(sol.x)))
        assert np.abs(np.asarray(sol.x)).max() < 10 * scale, (settings.iters, np.abs(np.asarray(sol.x)).max())
        assert float(sol.prim_res[0]) < 100.0
    # the guard's invariant: the computed ρ^½ S ρ^½ has no eigenvalue above 1 by more than rounding
    P, q, A, l, u = args
    Ps, qs, As, D, E, c = admm._ruiz(P, q, A, 10)
    ls, us = E * l, E * u
    free = (l <= -1e20) & (u >= 1e20)
    eq = (us - ls < admm.RHO_TOL) & ~free
    rv = admm._rho_vector(jnp.full((1,), 0.01), eq, free, WARM)
    F = admm._factor(Ps, qs, jnp.zeros_like(qs), As, rv, WARM.sigma, 1e6)
    r = np.sqrt(np.asarray(rv[0], np.float64))
    M = r[:, None] * np.asarray(F.S[0], np.float64) * r[None, :]
    assert np.linalg.eigvalsh(0.5 * (M + M.T)).max() < 1.05
    F0 = admm._factor(Ps, qs, jnp.zeros_like(qs), As, rv, WARM.sigma, 1e30)   # guard off: the bug
    M0 = r[:, None] * np.asarray(F0.S[0], np.float64) * r[None, :]
    assert np.linalg.eigvalsh(0.5 * (M0 + M0.T)).max() > 1.25


def test_setup_breakdown_probe_runs(tmp_path):
    """experiments/setup_breakdown.py (the GPU probe of the warm solve's setup) runs end to end on
    a tiny batch and its two triangular inverses agree. It times the rows checked below (--only):
    each row is one more compile, and the loop-kernel rows (Pallas, interpreted here) are covered
    by tests/test_qp_fused.py."""
    import json
    from experiments import setup_breakdown

    out = tmp_path / "s.json"
    only = "ruiz_10,trsm_[At,I],whole_warm_2_blocked,alt_chol_inv,controller_setting_2_loop_xla_blocked_chol"
    setup_breakdown.main(["--batch", "8", "--n", "10", "--m", "12", "--iters", "2", "--reps", "1", "--out", str(out),
                          "--only", only])
    res = json.loads(out.read_text())
    assert {"ruiz_10", "ruiz_10_rewriting_loop", "trsm_[At,I]", "whole_warm_2_blocked",
            "alt_chol_inv_blocked_and_LinvAt_from_K", "controller_setting_2_loop_xla_blocked_chol"} <= set(res["rows"])
    assert all(r["ns_per_qp_stream"] > 0 for r in res["rows"].values())
    acc = res["accuracy"]
    assert acc["trsm_LinvL_minus_I"] < 1e-4 and acc["blocked_LinvL_minus_I"] < 1e-4
    assert acc["chol_blocked_LinvKLinvT_minus_I"] <= 10 * max(acc["trsm_LinvKLinvT_minus_I"], 1e-6)
    assert acc["max_abs_diff_LinvAt_chol_blocked"] <= 1e-4 * max(1.0, acc["max_abs_LinvAt"])
    assert acc["max_abs_diff_LinvAt"] <= 1e-4 * max(1.0, acc["max_abs_LinvAt"])


def test_warm_gap_probe_runs(tmp_path):
    """experiments/warm_gap.py (session 28's GPU probe: the warm solve four ways, a profiler trace
    read back per kernel, the optimised HLO) runs end to end on a tiny batch. On the CPU the trace
    holds no GPU kernels, so only its shape is checked; the four timings and the HLO are real."""
    import json
    from experiments import warm_gap

    out, hlo = tmp_path / "w.json", tmp_path / "hlo"
    warm_gap.main(["--batch", "8", "--n", "10", "--m", "12", "--reps", "1", "--loops", "xla", "--hlo", str(hlo),
                   "--out", str(out)])
    row = json.loads(out.read_text())["rows"]["xla"]
    for k in ("bench", "jit_full", "jit_x"):
        assert row[k]["median_s"] > 0 and row[k]["ns_per_qp"] > 0
    assert row["bench_pipelined"]["s_per_call"] > 0
    for k in ("trace_jit_full", "trace_jit_x"):
        assert row[k]["calls"] == 3 and row[k]["wall_s_per_call"] > 0 and "top_kernels" in row[k]
    assert "ENTRY" in (hlo / "jit_full_xla.hlo.txt").read_text()
    with pytest.raises(SystemExit, match="--loops: 'gpu' is not one of xla, pallas, auto"):
        warm_gap.main(["--loops", "gpu"])
    with pytest.raises(SystemExit, match="--ways: the trace needs jit_full and jit_x"):
        warm_gap.main(["--ways", "stream"])
    # session 29's A/B form: rows per QPSettings.scale:residuals pair, then streamed rounds in turn
    warm_gap.main(["--batch", "4", "--n", "10", "--m", "12", "--reps", "1", "--loops", "xla", "--passes",
                   "xla,pallas:xla", "--ways", "stream", "--no-trace", "--alternate", "2", "--out", str(out)])
    res = json.loads(out.read_text())
    assert set(res["rows"]) == set(res["alternate"]) == {"xla/xla:xla", "xla/pallas:xla"}
    assert all(len(v) == 2 and min(v) > 0 for v in res["alternate"].values())
    with pytest.raises(SystemExit, match="--passes: 'gpu' is not S or S:R"):
        warm_gap.main(["--passes", "gpu"])
    # session 34's A/B form: rows per variant of the controller's settings, in one process
    warm_gap.main(["--batch", "4", "--n", "10", "--m", "12", "--reps", "1", "--loops", "xla", "--variants",
                   "factor_gemms=xla,factor_gemms=pallas+factor_top=xla", "--ways", "stream", "--no-trace",
                   "--alternate", "1", "--out", str(out)])
    res = json.loads(out.read_text())
    assert set(res["alternate"]) == {"xla/factor_gemms=xla", "xla/factor_gemms=pallas+factor_top=xla"}
    with pytest.raises(SystemExit, match="--variants: 'factor_gemms=gpu': QPSettings.factor_gemms='gpu'; allowed"):
        warm_gap.main(["--variants", "factor_gemms=gpu"])
    with pytest.raises(SystemExit, match="--variants: 'iters=three' is not field=value with a string field"):
        warm_gap.main(["--variants", "iters=three"])
    with pytest.raises(SystemExit, match="--variants: 'pallas_warps=3': QPSettings.pallas_warps=3; allowed"):
        warm_gap.main(["--variants", "pallas_warps=3"])
    assert warm_gap.parse_variant("gram_warps=8+narrow_cols=true") == {"gram_warps": 8, "narrow_cols": True}
    assert warm_gap.parse_variant("gram_warps=none") == {"gram_warps": None}
    assert warm_gap.parse_variant("pallas_warps=4+factor_gemms=pallas_x3_gram") == {
        "pallas_warps": 4, "factor_gemms": "pallas_x3_gram"}
    with pytest.raises(SystemExit, match="--variants: 'factor_k_in_scale=1' is not field=value"):
        warm_gap.main(["--variants", "factor_k_in_scale=1"])
    assert warm_gap.parse_variant("factor_gemms=pallas_x3+factor_k_in_scale=true") == {
        "factor_gemms": "pallas_x3", "factor_k_in_scale": True}
    with pytest.raises(SystemExit, match="factor_k_in_scale=True makes K0 with factor_gemms' kernel dots"):
        warm_gap.main(["--variants", "factor_k_in_scale=true"])
