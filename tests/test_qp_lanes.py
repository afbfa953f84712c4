"""qp/lanes.py: L⁻¹ from K with one QP per GPU thread (QPSettings.triangular="lanes").

On the CPU the kernel runs in Pallas' interpreter, so the numeric tests use small n; the
controller's size (n 38) is checked by lowering the compiled kernel for CUDA and verifying its
Triton module."""
import numpy as np
import pytest

import jax

from mjx_loco.common import UsageError
from mjx_loco.qp import QPSettings, lanes, solve


def _spd(rng, b, n):
    G = rng.normal(size=(b, n, n))
    return (G @ np.swapaxes(G, 1, 2) / n + 0.05 * np.eye(n)).astype(np.float32)


def test_chol_inv_matches_float64_and_pads_the_batch():
    """37 QPs (not a multiple of the 32 lanes): every one is L⁻¹ of float64's Cholesky, with an
    exactly zero upper triangle."""
    rng = np.random.default_rng(0)
    K = _spd(rng, 37, 9)
    X = np.asarray(lanes.chol_inv(K))
    ref = np.linalg.inv(np.linalg.cholesky(K.astype(np.float64)))
    assert X.shape == (37, 9, 9)
    assert np.abs(X - ref).max() / np.abs(ref).max() < 1e-5
    assert np.all(np.triu(X, 1) == 0.0)


def test_chol_inv_under_vmap_is_one_kernel_over_every_env():
    """Per-env calls under jax.vmap give the flat batch's result, through one pallas_call whose
    grid covers every env's QP (the custom_vmap rule folds the vmapped axis into the lanes)."""
    rng = np.random.default_rng(1)
    K = _spd(rng, 40, 6)
    one = lambda k: lanes.chol_inv(k[None])[0]     # noqa: E731
    np.testing.assert_array_equal(np.asarray(jax.jit(jax.vmap(one))(K)), np.asarray(lanes.chol_inv(K)))
    jaxpr = str(jax.make_jaxpr(jax.vmap(one))(K))
    assert jaxpr.count("pallas_call") == 1
    assert "GridMapping(grid=(2,)," in jaxpr      # 40 QPs -> 64 lanes = 2 programs of 32


def test_not_positive_definite_gives_non_finite_only_there():
    rng = np.random.default_rng(2)
    K = _spd(rng, 4, 7)
    K[1] = -K[1]
    X = np.asarray(lanes.chol_inv(K))
    assert not np.isfinite(X[1]).all()
    assert np.isfinite(X[[0, 2, 3]]).all()


def test_solver_with_lanes_equals_blocked_chol_and_flags_a_bad_factor():
    """QPSettings.triangular="lanes" in the warm solve: the same solution as "blocked_chol" on
    random QPs, and a non-convex P is flagged (the factor's non-finite check) with finite output."""
    from mjx_loco.qp.admm import FLAG_FACTOR_FAILED
    rng = np.random.default_rng(3)
    n, m, B = 10, 14, 5
    P = _spd(rng, B, n)
    P[4] = -10 * P[4]
    q = rng.normal(size=(B, n)).astype(np.float32)
    A = rng.normal(size=(B, m, n)).astype(np.float32)
    ax = np.einsum("bij,bj->bi", A, rng.normal(size=(B, n)))
    l, u = (ax - 1).astype(np.float32), (ax + 1).astype(np.float32)
    a = solve(P, q, A, l, u, QPSettings.warm(60, triangular="blocked_chol"))
    b = solve(P, q, A, l, u, QPSettings.warm(60, triangular="lanes"))
    xa, xb = np.asarray(a.x), np.asarray(b.x)
    assert np.abs(xa[:4] - xb[:4]).max() / max(1.0, np.abs(xa[:4]).max()) < 1e-4
    assert np.asarray(b.flags)[4] & FLAG_FACTOR_FAILED and np.isfinite(xb).all()
    np.testing.assert_array_equal(np.asarray(a.flags), np.asarray(b.flags))


def test_bad_settings():
    with pytest.raises(UsageError, match="lanes=48; allowed: 32, 64, 128, 256"):
        lanes.chol_inv(np.eye(3, dtype=np.float32)[None], lanes=48)
    with pytest.raises(UsageError, match="triangular='cuda'; allowed: trsm, blocked, blocked_chol, lanes, auto"):
        QPSettings.warm(triangular="cuda").validate()
    with jax.enable_x64(True):
        K = np.eye(4)[None].repeat(2, 0)
        with pytest.raises(UsageError, match="triangular='lanes' needs float32"):
            solve(K, np.zeros((2, 4)), np.eye(4)[None].repeat(2, 0), -np.ones((2, 4)), np.ones((2, 4)),
                  QPSettings.warm(5, triangular="lanes"))


def test_kernel_lowers_to_triton_at_the_controllers_size(lower_triton):
    """n 38 (the closed chain's single-stance QP) compiled for CUDA, as the env calls it (under
    jax.vmap): Pallas' Triton lowering rules run and MLIR verifies the module."""
    one = lambda K: lanes.chol_inv(K[None], interpret=False)[0]     # noqa: E731
    assert lower_triton(one, [(64, 38, 38)]) == [True]


# --- QPSettings.loop="lanes": the iterations with one QP per thread ---------------------------

def _loop_inputs(rng, B, n, m):
    P = _spd(rng, B, n)
    A = rng.normal(size=(B, m, n)).astype(np.float32)
    rv = np.full((B, m), 0.1, np.float32)
    rv[:, :2] = 100.0                                   # two equality rows
    K = P + np.einsum("bki,bk,bkj->bij", A, rv, A) + 1e-3 * np.eye(n)
    Li = np.linalg.inv(np.linalg.cholesky(K)).astype(np.float32)
    Bt = np.einsum("bij,bkj->bik", Li, A).astype(np.float32)
    S = np.einsum("bki,bkj->bij", Bt, Bt).astype(np.float32)
    qs = rng.normal(size=(B, n)).astype(np.float32)
    b = np.einsum("bij,bj->bi", Li, qs).astype(np.float32)
    z, y = (rng.normal(size=(B, m)).astype(np.float32) for _ in range(2))
    ax = rng.normal(size=(B, m))
    ls, us = (ax - 1).astype(np.float32), (ax + 1).astype(np.float32)
    ls[:, :2] = us[:, :2]
    return S, Bt, Li, qs, b, z, y, rv, ls, us, np.full((B,), 1e-3, np.float32)


def test_loop_matches_the_loop_kernel_and_vmap_folds():
    """13 iterations with refreshes every 5 (two refreshes, an odd last segment) on 40 QPs: the
    same (z, y, y_prev, b) as qp/fused.py's loop kernel, and per-env calls under jax.vmap equal
    the flat batch. A dropped refresh or a wrong packed index of S moves z by far more."""
    from mjx_loco.qp import fused
    args = _loop_inputs(np.random.default_rng(5), 40, 6, 9)
    st = QPSettings.warm(13, prox_every=5, loop="pallas")
    ref = fused.loop_call(*args, st)
    out = lanes.loop_call(*args, st)
    for r, o in zip(ref, out):
        assert np.abs(np.asarray(r) - np.asarray(o)).max() <= 1e-5 * max(1.0, np.abs(np.asarray(r)).max())
    one = lambda *a: [o[0] for o in lanes.loop_call(*(x[None] for x in a), st)]    # noqa: E731
    for o, v in zip(out, jax.jit(jax.vmap(one))(*args)):
        np.testing.assert_array_equal(np.asarray(o), np.asarray(v))
    # two lane groups per program, one after the other: the same numbers (a wrong group offset
    # would mix QPs) up to rounding (the interpreter's XLA ops see other shapes); 40 QPs pad to
    # one program of 64
    for o, v in zip(out, lanes.loop_call(*args, st, groups=2)):
        np.testing.assert_allclose(np.asarray(v), np.asarray(o), rtol=1e-5, atol=1e-6)
    with pytest.raises(UsageError, match="groups=0; must be an int >= 1"):
        lanes.loop_call(*args, st, groups=0)


def test_solver_with_the_lanes_loop_equals_xla():
    """Both lanes options (lanes.factor_and_loop: K, the factor and the iterations in lanes
    kernels) against XLA's solver: the same x on convex QPs, and a non-convex P (QP 4) flagged
    with finite output, as XLA flags it."""
    from mjx_loco.qp.admm import FLAG_FACTOR_FAILED
    rng = np.random.default_rng(6)
    n, m, B = 7, 10, 5
    P = _spd(rng, B, n)
    P[4] = -10 * P[4]
    q = rng.normal(size=(B, n)).astype(np.float32)
    A = rng.normal(size=(B, m, n)).astype(np.float32)
    ax = np.einsum("bij,bj->bi", A, rng.normal(size=(B, n)))
    l, u = (ax - 1).astype(np.float32), (ax + 1).astype(np.float32)
    a = solve(P, q, A, l, u, QPSettings.warm(30, prox_every=10))
    b = solve(P, q, A, l, u, QPSettings.warm(30, prox_every=10, loop="lanes", triangular="lanes"))
    xa, xb = np.asarray(a.x), np.asarray(b.x)
    assert np.abs(xa[:4] - xb[:4]).max() / max(1.0, np.abs(xa[:4]).max()) < 1e-4
    assert np.asarray(b.flags)[4] & FLAG_FACTOR_FAILED and np.isfinite(xb).all()
    np.testing.assert_array_equal(np.asarray(a.flags), np.asarray(b.flags))
    with pytest.raises(UsageError, match="QPSettings.loop='lanes' runs no ρ update"):
        QPSettings(loop="lanes").validate()


def test_loop_kernel_lowers_to_triton(lower_triton):
    """The loop kernel compiled for CUDA under jax.vmap (small n, m: the op types, which the
    lowering rules see, do not depend on the size)."""
    st = QPSettings.warm(20, loop="lanes", prox_every=7)
    n, m, B = 8, 11, 64

    def one(*a):
        return [o[0] for o in lanes.loop_call(*(x[None] for x in a), st, interpret=False)]

    def grouped(*a):   # two lane groups per program: the loop over groups with dynamic lane offsets
        return [o[0] for o in lanes.loop_call(*(x[None] for x in a), st, interpret=False, groups=2)]

    shapes = [(B, m, m), (B, n, m), (B, n, n), (B, n), (B, n), (B, m), (B, m), (B, m), (B, m), (B, m), (B,)]
    assert lower_triton(one, shapes) == [True]
    assert lower_triton(grouped, shapes) == [True, True]


# --- the factor and the iterations in one layout (lanes.factor_and_loop) ----------------------

def test_factor_kernel_matches_float64_and_replaces_a_failed_factor():
    """35 QPs (a padded batch of 64 lanes, two programs), n 9, m 11 with block 4 (a partial last
    block of L⁻¹'s rows and of S's columns): L⁻¹, L⁻¹Aᵀ, S and b against float64; QP 3 is not
    positive definite and gets diag(1/dK) with its products, and only it is flagged."""
    rng = np.random.default_rng(7)
    B, n, m = 35, 9, 11
    K = _spd(rng, B, n)
    K[3] = -K[3]
    A = rng.normal(size=(B, m, n)).astype(np.float32)
    dK = rng.uniform(0.5, 2.0, size=(B, n)).astype(np.float32)
    r = rng.normal(size=(B, n)).astype(np.float32)
    Bp = 64
    T = lambda a: lanes._T(np.asarray(a), Bp)     # noqa: E731
    Xt, Btt, St, bt, badt = lanes._factor_t(T(lanes._packed(K)), T(A), T(dK), T(r), n=n, m=m, lanes=32,
                                            interpret=True)
    rows, cols = np.tril_indices(n)
    X = np.zeros((B, n, n))
    X[:, rows, cols] = np.asarray(Xt).T[:B]
    ref = np.linalg.inv(np.linalg.cholesky(np.where(np.arange(B)[:, None, None] == 3, np.eye(n), K).astype(np.float64)))
    ref[3] = np.diag(1.0 / dK[3])
    Bt_ref = ref @ np.swapaxes(A, 1, 2)
    S = np.zeros((B, m, m))
    mr, mc = np.tril_indices(m)
    S[:, mr, mc] = np.asarray(St).T[:B]
    S[:, mc, mr] = np.asarray(St).T[:B]
    rel = lambda a, b: np.abs(a - b).max() / np.abs(b).max()      # noqa: E731
    assert rel(X, ref) < 1e-5
    assert rel(np.asarray(Btt).T[:B].reshape(B, n, m), Bt_ref) < 1e-5
    assert rel(S, np.swapaxes(Bt_ref, 1, 2) @ Bt_ref) < 1e-5
    assert rel(np.asarray(bt).T[:B], np.einsum("bij,bj->bi", ref, r)) < 1e-5
    np.testing.assert_array_equal(np.asarray(badt)[0, :B] > 0.5, np.arange(B) == 3)


def test_factor_kernel_forms_K_as_the_xla_factor_does():
    """form_k: K = P + σI + Aᵀdiag(ρ)A with σ raised to ‖K‖∞/max_cond (admm._k_matrix) inside the
    kernel. 33 QPs, n 7, m 10; max_cond 50 raises σ on every QP, so a wrong Gershgorin sum moves
    σ, K and every product. Compared with admm._k_matrix's σ and K and float64's L⁻¹, S, b."""
    from mjx_loco.qp import admm
    rng = np.random.default_rng(9)
    B, n, m = 33, 7, 10
    P = _spd(rng, B, n)
    A = rng.normal(size=(B, m, n)).astype(np.float32)
    rv = rng.uniform(0.01, 10.0, size=(B, m)).astype(np.float32)
    q, xc = (rng.normal(size=(B, n)).astype(np.float32) for _ in range(2))
    K, sig, _ = admm._k_matrix(P, A, rv, 1e-6, 50.0)
    K, sig = np.asarray(K, np.float64), np.asarray(sig)
    assert np.all(sig > 1e-3)                       # max_cond binds
    T = lambda a, v=0.0: lanes._T(np.asarray(a), 64, v)     # noqa: E731
    Xt, Btt, St, bt, badt, sigt, Kt = lanes._factor_t(
        T(lanes._packed(P)), T(A), T(rv, 1.0), T(q), T(xc), n=n, m=m, lanes=32, interpret=True, form_k=True,
        sigma=1e-6, max_cond=50.0)
    rel = lambda a, b: np.abs(a - b).max() / np.abs(b).max()      # noqa: E731
    assert rel(np.asarray(sigt)[0, :B], sig) < 1e-5
    rows, cols = np.tril_indices(n)
    assert rel(np.asarray(Kt).T[:B], K[:, rows, cols] - np.where(rows == cols, sig[:, None], 0.0)) < 1e-5
    ref = np.linalg.inv(np.linalg.cholesky(K))
    Bt_ref = ref @ np.swapaxes(A, 1, 2)
    mr, mc = np.tril_indices(m)
    assert rel(np.asarray(Xt).T[:B], ref[:, rows, cols]) < 1e-5
    assert rel(np.asarray(St).T[:B], (np.swapaxes(Bt_ref, 1, 2) @ Bt_ref)[:, mr, mc]) < 1e-5
    assert rel(np.asarray(bt).T[:B], np.einsum("bij,bj->bi", ref, q - sig[:, None] * xc)) < 1e-5
    assert not np.any(np.asarray(badt)[0, :B] > 0.5)


def _core_inputs(rng, B, n, m):
    S, Bt, Li, qs, b, z, y, rv, ls, us, sig = _loop_inputs(rng, B, n, m)
    P = _spd(rng, B, n)
    A = rng.normal(size=(B, m, n)).astype(np.float32)
    xc = rng.normal(size=(B, n)).astype(np.float32)
    return P, A, rv, qs, xc, z, y, ls, us


def test_factor_and_loop_under_vmap_is_two_kernels_over_every_env():
    args = _core_inputs(np.random.default_rng(8), 40, 5, 7)
    st = QPSettings.warm(9, prox_every=4, loop="lanes", triangular="lanes")
    flat = lanes.factor_and_loop(*args, st, 1e6)
    one = lambda *a: [o[0] for o in lanes.factor_and_loop(*(x[None] for x in a), st, 1e6)]    # noqa: E731
    for o, v in zip(flat, jax.jit(jax.vmap(one))(*args)):
        np.testing.assert_array_equal(np.asarray(o), np.asarray(v))
    jaxpr = str(jax.make_jaxpr(jax.vmap(one))(*args))
    assert jaxpr.count("pallas_call") == 2
    assert jaxpr.count("GridMapping(grid=(2,),") == 2


def test_factor_and_loop_kernels_lower_to_triton(lower_triton):
    """factor_and_loop compiled for CUDA under jax.vmap: the factor kernel (K formed inside, loops
    with dynamic row indices; n 9, m 11: partial blocks of 4) and the loop kernel with its x̃ output lower, and
    MLIR verifies both modules. The op types do not depend on the size; the Cholesky at the
    controller's n 38 is test_kernel_lowers_to_triton_at_the_controllers_size's."""
    st = QPSettings.warm(20, loop="lanes", triangular="lanes", prox_every=7)
    n, m, B = 9, 11, 64

    def one(*a):
        return [o[0] for o in lanes.factor_and_loop(*(x[None] for x in a), st, 1e6, interpret=False)]

    shapes = [(B, n, n), (B, m, n), (B, m), (B, n), (B, n), (B, m), (B, m), (B, m), (B, m)]
    assert lower_triton(one, shapes) == [True, True]
