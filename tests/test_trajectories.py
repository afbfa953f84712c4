"""Swing trajectories (section III-D): boundary conditions, apex height, derivative consistency."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_loco.control.trajectories import (GaitState, SwingConfig, bezier_middle_point, min_jerk,
                                           swing_trajectory, update_gait)

CFG = SwingConfig()
T = CFG.step_duration
CASES = [  # start, target, clearance
    ((0.0, 0.1, 0.0), (0.3, 0.12, 0.0), 0.08),
    ((0.1, -0.1, 0.0), (0.35, -0.05, 0.15), 0.05),    # step up 15 cm
    ((0.0, 0.0, 0.2), (0.25, 0.02, 0.0), 0.05),       # step down
    ((0.0, 0.0, 0.0), (-0.1, 0.3, -0.05), 0.02),
]

traj = jax.jit(lambda t, s, g, h: swing_trajectory(t, s, g, h, CFG))


@pytest.mark.parametrize("start,target,h", CASES)
def test_boundary_conditions(start, target, h):
    s, g = jnp.array(start), jnp.array(target)
    p0, v0, a0 = traj(0.0, s, g, h)
    p1, v1, a1 = traj(T, s, g, h)
    np.testing.assert_allclose(p0, start, atol=1e-6)
    np.testing.assert_allclose(p1, target, atol=1e-6)
    np.testing.assert_allclose(v0, 0.0, atol=1e-6)
    np.testing.assert_allclose(v1, 0.0, atol=1e-6)
    # x, y minimum jerk: zero acceleration at both ends
    np.testing.assert_allclose(a0[:2], 0.0, atol=1e-6)
    np.testing.assert_allclose(a1[:2], 0.0, atol=1e-5)
    # z Bezier [z0, z0, P2, zT, zT]: z''(0) = 12 (P2 - z0) / T^2, z''(T) = 12 (P2 - zT) / T^2
    p2 = float(bezier_middle_point(jnp.float32(start[2]), jnp.float32(target[2]), jnp.float32(h)))
    np.testing.assert_allclose(a0[2], 12 * (p2 - start[2]) / T**2, rtol=1e-5)
    np.testing.assert_allclose(a1[2], 12 * (p2 - target[2]) / T**2, rtol=1e-5)
    # after the phase: hold the target
    p2_, v2_, a2_ = traj(T + 0.05, s, g, h)
    np.testing.assert_allclose(p2_, target, atol=1e-6)
    np.testing.assert_allclose(v2_, 0.0, atol=0)


@pytest.mark.parametrize("start,target,h", CASES)
def test_apex_equals_clearance(start, target, h):
    ts = jnp.linspace(0.0, T, 20001)
    pos, _, _ = jax.vmap(traj, in_axes=(0, None, None, None))(ts, jnp.array(start), jnp.array(target), h)
    apex = float(pos[:, 2].max())
    assert abs(apex - (max(start[2], target[2]) + h)) < 2e-6
    # the peak is interior and the curve never dips below both ends
    assert 0 < int(pos[:, 2].argmax()) < len(ts) - 1
    assert float(pos[:, 2].min()) >= min(start[2], target[2]) - 1e-6


def test_symmetric_closed_form():
    # equal end heights: P2 = z0 + 8 h / 3 and the apex at mid-swing
    p2 = bezier_middle_point(jnp.float32(0.1), jnp.float32(0.1), jnp.float32(0.06))
    np.testing.assert_allclose(p2, 0.1 + 8 * 0.06 / 3, rtol=1e-6)
    pos, vel, _ = traj(T / 2, jnp.zeros(3).at[2].set(0.1), jnp.array([0.2, 0.0, 0.1]), 0.06)
    np.testing.assert_allclose(pos[2], 0.16, atol=1e-6)
    np.testing.assert_allclose(vel[2], 0.0, atol=1e-5)


@pytest.mark.parametrize("start,target,h", CASES[:2])
def test_derivatives_match_autodiff(start, target, h):
    s, g = jnp.array(start), jnp.array(target)
    pos = lambda t: swing_trajectory(t, s, g, h, CFG)[0]
    for t in (0.013, 0.1, 0.2, 0.31, 0.397):
        _, vel, acc = swing_trajectory(jnp.float32(t), s, g, h, CFG)
        np.testing.assert_allclose(jax.jacfwd(pos)(jnp.float32(t)), vel, rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(jax.jacfwd(jax.jacfwd(pos))(jnp.float32(t)), acc, rtol=1e-3, atol=1e-3)


def test_min_jerk_batched_and_retarget():
    # vmap over envs, and re-evaluation with a new target keeps the latched start
    p0 = jnp.zeros((5, 2))
    pT = jnp.arange(10.0).reshape(5, 2)
    p, v, a = jax.vmap(min_jerk, in_axes=(None, 0, 0, None))(T / 2, p0, pT, T)
    np.testing.assert_allclose(p, pT / 2, rtol=1e-6)      # s(1/2) = 1/2
    np.testing.assert_allclose(v, pT * 1.875 / T, rtol=1e-5)
    q1, _, _ = traj(0.0, jnp.zeros(3), jnp.array([0.3, 0.0, 0.0]), 0.05)
    q2, _, _ = traj(0.0, jnp.zeros(3), jnp.array([0.5, 0.1, 0.1]), 0.05)
    np.testing.assert_allclose(q1, q2, atol=1e-7)


def test_gait_latch():
    feet = jnp.array([[0.0, 0.1, 0.0], [0.0, -0.1, 0.0]])
    g = GaitState.init(0, feet)
    upd = jax.jit(lambda g, f, c: update_gait(g, f, c, 0.001, CFG))
    # contact right after lift-off is ignored
    g, td = upd(g, feet, jnp.bool_(True))
    assert not bool(td) and int(g.stance) == 0
    for _ in range(int(0.3 / 0.001)):
        g, td = upd(g, feet, jnp.bool_(False))
    assert not bool(td)
    moved = feet.at[1].set(jnp.array([0.3, -0.1, 0.0]))
    g, td = upd(g, moved, jnp.bool_(True))       # early touchdown after 0.3 s > 0.5 T
    assert bool(td) and int(g.stance) == 1 and int(g.steps) == 1
    np.testing.assert_allclose(g.stance_pos, moved[1])
    np.testing.assert_allclose(g.swing_start, moved[0])
    assert float(g.t_phase) == 0.0
