"""QPSettings.eq_rows: the first k rows (equalities) kept exactly in every x-update, the ADMM on the
other rows (admm._eliminate on XLA's loop, fused._loop_kernel_eq on the loop kernel).

What must hold: the equality rows are met to float32 rounding at any iteration count (the full
solve only approaches them as its ADMM converges); the converged solution and the equality rows'
duals are OSQP's; the loop kernel's form (interpreted here) is XLA's; dependent equality rows give a
finite, flagged solve; bad settings are one-line errors."""
import dataclasses

import numpy as np
import pytest

import jax
import jax.numpy as jnp

from mjx_loco.common import UsageError
from mjx_loco.qp import FLAG_FACTOR_FAILED, FLAG_NOT_CONVERGED, QPSettings, solve
from mjx_loco.qp import fused
from mjx_loco.qp import reference as ref

from test_qp_fused import _f32, _random_qps

K = 5                       # _random_qps(…, m=30) puts m // 6 = 5 equality rows first


def _eq_res(arrs, x, k=K):
    A, l = np.asarray(arrs[2], np.float64), np.asarray(arrs[3], np.float64)
    return np.abs(np.einsum("bij,bj->bi", A[:, :k], np.asarray(x, np.float64)) - l[:, :k]).max(-1)


@pytest.fixture(scope="module")
def random_case():
    arrs = _random_qps(np.random.default_rng(0), 6, 20, 30)
    return arrs, ref.osqp_solve(*arrs, eps=1e-9)


def test_equalities_hold_at_any_iteration_count(random_case):
    """At 3 iterations the full solve is far from its equality rows (its ρ_eq only penalises them);
    eq_rows meets them to float32 rounding, from the same cold start, with the same iterates elsewhere."""
    arrs, _ = random_case
    f = _f32(arrs)
    full = solve(*f, QPSettings.warm(3))
    elim = solve(*f, QPSettings.warm(3, eq_rows=K))
    assert _eq_res(arrs, full.x).min() > 1e-3
    assert _eq_res(arrs, elim.x).max() < 2e-5
    for v in (elim.x, elim.y, elim.z, elim.prim_res, elim.dual_res):
        assert np.isfinite(np.asarray(v)).all()


def test_converged_solution_and_duals_are_osqps(random_case):
    """300 iterations: where the full solve converged (flags 0: OSQP's eps test), eq_rows converged
    too, as close to OSQP's x and y as the full solve (same iterates on these well-conditioned QPs);
    its equality rows' y is the x-update's multiplier λ, so a wrong λ shows here."""
    arrs, r = random_case
    f = _f32(arrs)
    full = solve(*f, QPSettings.warm(300))
    elim = solve(*f, QPSettings.warm(300, eq_rows=K))
    ok = np.flatnonzero((np.asarray(full.flags) == 0) & r.solved)
    assert len(ok) >= 3
    np.testing.assert_array_equal(np.asarray(elim.flags)[ok], 0)
    e_x, f_x = ref.rel_err(elim.x, r.x)[ok], ref.rel_err(full.x, r.x)[ok]
    assert (e_x <= 1.5 * f_x + 1e-4).all() and np.median(e_x) < 3e-3, (e_x, f_x)
    e_y, f_y = ref.rel_err(elim.y, r.y)[ok], ref.rel_err(full.y, r.y)[ok]
    assert (e_y <= 2 * f_y + 1e-4).all(), (e_y, f_y)
    e_ye = ref.rel_err(np.asarray(elim.y)[:, :K], r.y[:, :K])[ok]
    f_ye = ref.rel_err(np.asarray(full.y)[:, :K], r.y[:, :K])[ok]
    assert (e_ye <= 2 * f_ye + 1e-4).all() and np.median(e_ye) < 3e-3, (e_ye, f_ye)


def test_warm_start_from_the_solution_stays(random_case):
    arrs, _ = random_case
    f = _f32(arrs)
    """Warm-started from its own converged solve (x, z, y with λ on the equality rows, ρ), 10 more
    iterations move x by no more than those solves' own residual level (OSQP's eps test passed),
    and far less than 10 iterations from a cold start are from it."""
    sol = solve(*f, QPSettings.warm(400, eq_rows=K))
    again = solve(*f, QPSettings.warm(10, eq_rows=K), warm=sol)
    cold = solve(*f, QPSettings.warm(10, eq_rows=K))
    ok = np.flatnonzero(np.asarray(sol.flags) == 0)
    assert len(ok) >= 3
    moved, cold_gap = ref.rel_err(again.x, np.asarray(sol.x))[ok], ref.rel_err(cold.x, np.asarray(sol.x))[ok]
    assert moved.max() < 1e-3 and (moved < 1e-2 * cold_gap).all(), (moved, cold_gap)


def _single_stance_ms(n_qps):
    """One warm ms of the env's own QPs (closed chain, single stance: n 38, m 42, 14 leading
    equality rows; _controller_ms's protocol), with OSQP's solution at 1e-9."""
    from mjx_loco.control.tsid import TSIDConfig
    from mjx_loco.qp import QPWarmStart, controller_qps
    arrs = _f32(controller_qps.controller_batch(n_qps, seed=7, closed_chain=True,
                                                stance_mix=("single_left", "single_right"),
                                                cfg=TSIDConfig(single_stance=True)).arrays)
    sol = solve(*arrs, QPSettings.warm(200))
    warm = QPWarmStart(x=sol.x, z=sol.z, y=sol.y, rho=sol.rho, scale_d=sol.scale_d, scale_e=sol.scale_e,
                       scale_c=sol.scale_c)
    q = arrs[1] * (1 + 0.01 * np.random.default_rng(2).normal(size=arrs[1].shape)).astype(np.float32)
    arrs = (arrs[0], q) + tuple(arrs[2:])
    return arrs, warm, ref.osqp_solve(*(np.asarray(a, np.float64) for a in arrs), eps=1e-9)


def test_more_accurate_than_the_full_solve_on_the_controllers_qps():
    """The env's QPs at the controller's GPU program (scale, loop, residual and top-level kernels;
    interpreted here), one warm ms: eq_rows=14 on XLA's loop and on the loop kernel cuts the median
    error against OSQP (session 38's experiments/eq_elim.py on 128 QPs: 2.2e-4 against 6.7e-3).

    The two eq_rows forms order the elimination's products differently, and in float32 its rounding
    is ε·cond(S_ee)·‖x‖ (cond ~1e4 here): they differ by ~1e-3 of ‖x‖ from the first iteration on
    (eq_rows=0's loop kernel matches XLA's to 1e-6), so the kernel is held to XLA's form in the
    median. Both end with one step of iterative refinement on Ēx = b̄, without which the equality
    rows were met to ~2e-3 (session 39, 48 QPs: docs/bench/cpu-s39/screen_k_48_single*.txt; with it
    median 6e-6 kernel, 3e-6 XLA, as the full solve's 3e-6)."""
    from mjx_loco.control.tsid import controller_qp_settings
    arrs, warm, r = _single_stance_ms(16)
    st = dataclasses.replace(controller_qp_settings(), scale="pallas", residuals="pallas", loop="pallas",
                             triangular="blocked_chol", factor_top="pallas").validate()
    e = {}
    for name, s in (("full", st), ("kernel", dataclasses.replace(st, eq_rows=14).validate()),
                    ("xla", dataclasses.replace(st, eq_rows=14, loop="xla").validate())):
        sol = solve(*arrs, s, warm=warm)
        assert np.isfinite(np.asarray(sol.x)).all()
        e[name] = (np.median(ref.rel_err(sol.x, r.x)), np.median(_eq_res(arrs, sol.x, 14)))
    assert e["kernel"][0] < 0.2 * e["full"][0] and e["xla"][0] < 0.2 * e["full"][0], e
    assert e["kernel"][0] < 2 * e["xla"][0] + 1e-4, e
    assert e["kernel"][1] < 1e-4 and e["xla"][1] < 1e-4, e


def test_loop_kernel_flags_and_jaxpr():
    """On _gpu_program_ms's 4 QPs (QP 2: P = −1e3 I, the factor fails), the loop kernel with
    eq_rows=14 is in the program, and its failure flags and x are XLA's form's (to the
    elimination's float32 level, see above)."""
    from test_qp_fused import _gpu_program_ms, _same_flags_close_x
    arrs, warm, st = _gpu_program_ms()
    k = dataclasses.replace(st, eq_rows=14).validate()
    x = dataclasses.replace(k, loop="xla").validate()
    text = str(jax.make_jaxpr(lambda *a: solve(*a, k, warm=warm))(*arrs))
    assert "mjx_loco_qp_loop_eq" in text
    sk, sx = solve(*arrs, k, warm=warm), solve(*arrs, x, warm=warm)
    # FLAG_NOT_CONVERGED is OSQP's eps test on residuals that both forms leave near it (~1e-3):
    # rounding moves it; the failure flags must agree
    nc = lambda s: s.replace(flags=np.asarray(s.flags) & ~FLAG_NOT_CONVERGED)     # noqa: E731
    _same_flags_close_x(nc(sk), nc(sx), 2e-2)


@pytest.mark.parametrize("loop", ["xla", "pallas"])
def test_dependent_equality_rows_are_flagged_finite(random_case, loop):
    """An equality row repeated (QP 2), or repeated times 1.0001 (QP 3, dependent at float32's
    precision): S_ee is singular, those solves are flagged FLAG_FACTOR_FAILED (fused.EQ_PIVOT_MIN) and
    finite everywhere; the other QPs are unaffected."""
    arrs, _ = random_case
    P, q, A, l, u = (np.array(a) for a in arrs)
    A[2, 1], l[2, 1], u[2, 1] = A[2, 0], l[2, 0], u[2, 0]
    A[3, 1], l[3, 1], u[3, 1] = A[3, 0] * 1.0001, l[3, 0] * 1.0001, u[3, 0] * 1.0001
    st = QPSettings.warm(30, prox_every=10, eq_rows=K, loop=loop)
    sol = solve(*_f32((P, q, A, l, u)), st)
    flags = np.asarray(sol.flags)
    assert (flags[2:4] & FLAG_FACTOR_FAILED).all(), flags
    assert not (np.delete(flags, [2, 3]) & FLAG_FACTOR_FAILED).any(), flags
    for v in (sol.x, sol.y, sol.z, sol.prim_res, sol.dual_res):
        assert np.isfinite(np.asarray(v)).all()


def test_settings_errors():
    with pytest.raises(UsageError, match="QPSettings.eq_rows=-1; must be an int >= 0"):
        QPSettings.warm(eq_rows=-1).validate()
    with pytest.raises(UsageError, match="QPSettings.eq_rows=4 needs the warm setting"):
        QPSettings(eq_rows=4).validate()              # the cold default re-estimates ρ and polishes
    with pytest.raises(UsageError, match="runs on the XLA backend"):
        QPSettings.warm(eq_rows=4, backend="pallas").validate()
    assert QPSettings.warm(eq_rows=4).with_backend("pallas").eq_rows == 0
    assert QPSettings.warm(eq_rows=4).with_backend("auto").eq_rows == 4
    arrs = _f32(_random_qps(np.random.default_rng(1), 2, 6, 12))
    with pytest.raises(UsageError, match="QPSettings.eq_rows=7: more equality rows than this QP's m=12 rows or "
                                         "n=6 variables"):
        solve(*arrs, QPSettings.warm(eq_rows=7))
    with pytest.raises(ValueError, match="k=14 equality rows and 40 others, S has 42 rows"):
        z = jnp.zeros((1, 40))
        fused.loop_call(jnp.zeros((1, 42, 42)), jnp.zeros((1, 38, 42)), jnp.zeros((1, 38, 38)), jnp.zeros((1, 38)),
                        jnp.zeros((1, 38)), z, z, z, z, z, jnp.ones(1), QPSettings.warm(50),
                        eq=(14, jnp.zeros((1, 14)), jnp.zeros((1, 42, 38))))


@pytest.mark.parametrize("n,m", [(38, 42), (50, 58)])
def test_loop_kernel_lowers_to_triton(n, m, lower_triton):
    """fused._loop_kernel_eq lowers for CUDA at the closed chain's single-stance size (14 + 28 rows:
    the 32-row tile fits the 64 block) and both-feet size (14 + 44: a 128 block holds the 64 tile)."""
    st = QPSettings.warm(50, loop="pallas", matvec="symmetric")
    k = 14

    def one(S, Bt, Li, qs, xc, z, y, rv, ls, us, sig, b, A):
        out = fused.loop_call(S[None], Bt[None], Li[None], qs[None], xc[None], z[None], y[None], rv[None],
                              ls[None], us[None], sig[None], st, interpret=False, eq=(k, b[None], A[None]))
        return [o[0] for o in out]

    B, mi = 3, m - k
    shapes = [(B, m, m), (B, n, m), (B, n, n), (B, n), (B, n), (B, mi), (B, mi), (B, mi), (B, mi), (B, mi), (B,),
              (B, k), (B, m, n)]
    assert lower_triton(one, shapes) == [True]
