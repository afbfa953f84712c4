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


def test_solver_with_the_lanes_loop_equals_xla():
    rng = np.random.default_rng(6)
    n, m, B = 7, 10, 4
    P = _spd(rng, B, n)
    q = rng.normal(size=(B, n)).astype(np.float32)
    A = rng.normal(size=(B, m, n)).astype(np.float32)
    ax = np.einsum("bij,bj->bi", A, rng.normal(size=(B, n)))
    l, u = (ax - 1).astype(np.float32), (ax + 1).astype(np.float32)
    a = solve(P, q, A, l, u, QPSettings.warm(30, prox_every=10))
    b = solve(P, q, A, l, u, QPSettings.warm(30, prox_every=10, loop="lanes", triangular="lanes"))
    assert np.abs(np.asarray(a.x) - np.asarray(b.x)).max() / max(1.0, np.abs(np.asarray(a.x)).max()) < 1e-4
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

    shapes = [(B, m, m), (B, n, m), (B, n, n), (B, n), (B, n), (B, m), (B, m), (B, m), (B, m), (B, m), (B,)]
    assert lower_triton(one, shapes) == [True]
