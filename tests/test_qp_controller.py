"""The TSID controller's own QPs (mjx_loco.qp.controller_qps): shapes, OSQP feasibility, and the
cold default solver's accuracy on them (the issue's targets: median 1e-3, p99 1e-2)."""
import numpy as np
import pytest

from mjx_loco.control.tsid import TSIDConfig
from mjx_loco.qp import reference as ref
from mjx_loco.qp import solve, tsid_like
from mjx_loco.qp.controller_qps import STANCE_OF, context, controller_batch

NB = 16


@pytest.fixture(scope="module")
def batch():
    b = controller_batch(NB, seed=0)
    return b, ref.osqp_solve(*b.arrays, eps=1e-9)


def _check_shapes_and_stances(b, cfg):
    tm = context().tm
    n, m = tm.n_vars(cfg), tm.rows(cfg)
    per_point = 5 if cfg.normal_rows else 4
    assert (n, m) == (42, (70 if cfg.contact_mode == "hard" else 58) - (0 if cfg.normal_rows else 8))
    assert m == 6 + (12 if cfg.contact_mode == "hard" else 0) + per_point * tm.n_points + tm.info.nu
    assert b.P.shape == (NB, n, n) and b.q.shape == (NB, n) and b.A.shape == (NB, m, n)
    assert b.l.shape == b.u.shape == (NB, m)
    assert all(a.dtype == np.float64 for a in b.arrays)
    assert np.isfinite(b.P).all() and np.isfinite(b.q).all() and np.isfinite(b.A).all()
    assert not np.isnan(b.l).any() and not np.isnan(b.u).any() and np.isfinite(b.u).all()
    assert (b.l[np.isinf(b.l)] < 0).all() and np.all(b.l <= b.u)
    # double, left and right single support all present
    assert set(b.variant) == {tsid_like.VARIANTS.index(v) for v in ("double", "single_left", "single_right")}
    nu, P = tm.info.nu, tm.n_points
    per_foot = P // 2
    top = m - nu - (P if cfg.normal_rows else 0)          # the rows before: ..., pyramid (4 per point)
    pyr_l, pyr_u = b.l[:, top - 4 * P:top], b.u[:, top - 4 * P:top]
    assert (pyr_u == 0).all()
    for i, v in enumerate(b.variant):
        st = np.repeat(STANCE_OF[tsid_like.VARIANTS[v]], per_foot)
        if cfg.normal_rows:
            # only the pyramid's lower bounds are infinite; swing-foot points get f_n <= 0
            assert np.isinf(pyr_l[i]).all() and np.isinf(b.l[i]).sum() == 4 * P
            np.testing.assert_allclose(b.u[i, top:m - nu], st * cfg.f_max / cfg.force_scale, rtol=1e-6)
        else:
            # stance points: (+-t - mu n).f <= 0; swing points: the four sides at equality 0 (f = 0)
            st4 = np.repeat(st, 4) > 0
            assert np.isinf(pyr_l[i][st4]).all() and (pyr_l[i][~st4] == 0).all()
            assert np.isinf(b.l[i]).sum() == st4.sum()


def test_controller_qp_shapes_and_stances(batch):
    b, _ = batch
    cfg = TSIDConfig()
    assert not cfg.normal_rows                           # the default since session 7
    _check_shapes_and_stances(b, cfg)
    # P symmetric up to rounding: the controller's settings skip (P + Pᵀ)/2 (QPSettings.p_symmetric)
    P = b.arrays[0]
    assert np.abs(P - np.swapaxes(P, -1, -2)).max() <= 1e-6 * np.abs(P).max()
    from mjx_loco.control.tsid import controller_qp_settings
    assert controller_qp_settings().p_symmetric
    # same seed, same QPs
    b2 = controller_batch(NB, seed=0)
    for x, y in zip(b.arrays, b2.arrays):
        np.testing.assert_array_equal(x, y)


def test_controller_qp_shapes_with_normal_rows():
    cfg = TSIDConfig(normal_rows=True)
    b = controller_batch(NB, seed=0, cfg=cfg)
    _check_shapes_and_stances(b, cfg)
    assert ref.osqp_solve(*b.arrays, eps=1e-9).solved.all()


def test_controller_qps_feasible_for_osqp(batch):
    b, r = batch
    assert r.solved.all(), r.status
    ax = np.einsum("bij,bj->bi", b.A, r.x)
    assert np.all(ax >= b.l - 1e-6) and np.all(ax <= b.u + 1e-6)


def test_cold_default_accuracy_on_controller_qps():
    """The issue's targets for the solver's cold DEFAULT settings, float32, on the QPs the
    controller actually solves (default TSIDConfig, a third in each stance), against OSQP at
    1e-9: median <= 1e-3 and p99 <= 1e-2 over 192 QPs, 0 non-finite. (On this draw p99 was
    1.1e-2 at 800 iterations, and above 1e-2 at 400, the default until session 3:
    single-support QPs converge slowly.)"""
    b = controller_batch(192, seed=1)
    r = ref.osqp_solve(*b.arrays, eps=1e-9)
    assert r.solved.all(), r.status
    sol = solve(*b.as_f32().arrays)
    x = np.asarray(sol.x)
    assert np.isfinite(x).all()
    err = ref.rel_err(x, r.x)
    assert np.median(err) <= 1e-3 and np.percentile(err, 99) <= 1e-2, (np.median(err), np.percentile(err, 99))


@pytest.mark.parametrize("closed", [False, True])
def test_single_stance_form_is_the_same_qp(closed):
    """TSIDConfig.single_stance (only the stance foot's forces, no swing-foot equality rows) has
    the both-feet QP's solution (OSQP at eps 1e-9 on both): same qdd, the stance foot's forces,
    loop forces and objective, with n - 12 variables and m - 16 rows; the env's tsid_step output
    scatters the forces back to all points. Double support is refused for it."""
    from mjx_loco.common import UsageError

    mix = ("single_left", "single_right")
    both, single = TSIDConfig(), TSIDConfig(single_stance=True)
    tm = context(closed).tm
    assert (tm.n_vars(single), tm.rows(single)) == (tm.n_vars(both) - 12, tm.rows(both) - 16)
    assert tm.rows(TSIDConfig(single_stance=True, contact_mode="hard")) == tm.rows(TSIDConfig(contact_mode="hard")) - 22
    b0 = controller_batch(8, seed=3, closed_chain=closed, stance_mix=mix, cfg=both)
    b1 = controller_batch(8, seed=3, closed_chain=closed, stance_mix=mix, cfg=single)
    assert b1.q.shape == (8, tm.n_vars(single)) and b1.l.shape == (8, tm.rows(single))
    x0 = ref.osqp_solve(*b0.arrays, eps=1e-9).x
    x1 = ref.osqp_solve(*b1.arrays, eps=1e-9).x
    nv = tm.nv
    f0 = x0[:, nv:nv + 24].reshape(-1, 2, 4, 3)
    st = np.array([0 if tsid_like.VARIANTS[v] == "single_left" else 1 for v in b0.variant])
    assert set(st) == {0, 1}
    scale = max(1.0, np.abs(x0).max())
    np.testing.assert_allclose(x1[:, :nv], x0[:, :nv], atol=1e-6 * scale)
    np.testing.assert_allclose(x1[:, nv:nv + 12], f0[np.arange(8), st].reshape(8, 12), atol=1e-6 * scale)
    np.testing.assert_allclose(x1[:, nv + 12:], x0[:, nv + 24:], atol=1e-6 * scale)
    assert np.abs(f0[np.arange(8), 1 - st]).max() < 1e-6 * scale      # the both-feet form's swing forces
    with pytest.raises(UsageError, match="single_stance needs one stance foot"):
        controller_batch(4, cfg=single)
