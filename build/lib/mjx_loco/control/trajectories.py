"""Swing-foot trajectories of section III-D, and the touchdown latch.

Pure jax, jit/vmap-able; every function works on one env (vmap for a batch).

x, y: minimum jerk (quintic, zero velocity and acceleration at both ends) from the foot position
      latched at the last touchdown, p0, to the landing target pT:
          s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5,  tau = t / T,  p = p0 + (pT - p0) s.
z:    a degree-4 Bezier curve with the five control points [z0, z0, P2, zT, zT] (paper: "five
      control points, with its maximum value corresponding to the height of the swing foot").
      Repeating the end points gives zero vertical velocity at lift-off and touchdown. The
      middle point P2 is solved so that the curve's maximum is exactly
          z_apex = max(z0, zT) + h_sw,
      i.e. the clearance h_sw is measured above the higher of the two ends (over a stair edge
      when stepping up). With a = P2 - z0, b = P2 - zT the curve is
          z(tau) = P2 - a (1-tau)^3 (1+3 tau) - b tau^3 (4 - 3 tau),
          z'(tau) = 12 tau (1-tau) [a (1-tau) - b tau],
      so the interior maximum sits at tau* = a / (a + b) and equals
          z* = P2 - ab/(a+b) - (ab)^2/(a+b)^3.
      z*(P2) is increasing and convex (a max of affine functions of P2, slope
      6 tau*^2 (1-tau*)^2), so Newton started where z* >= z_apex converges monotonically; a fixed
      number of iterations reaches float precision (symmetric case: P2 = z0 + 8 h_sw / 3).
      z'' at the ends is 12 a / T^2 and 12 b / T^2 (not zero: five control points leave no
      freedom for that once the peak is fixed).

Step duration T = 0.4 s (fixed, paper). For t > T the foot holds the target (zero velocity),
optionally still descending at `overrun_speed` to find a late ground contact.

Targets may change at every policy tick (33 Hz); the trajectory is re-evaluated from the
latched start p0 each call, so only p0 (and the phase time) is state.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

STEP_DURATION = 0.4  # T, seconds (paper section III-D)


@dataclasses.dataclass(frozen=True)
class SwingConfig:
    step_duration: float = STEP_DURATION
    min_clearance: float = 1e-3     # h_sw is clipped below at this (m); 0 would make the apex an end point
    overrun_speed: float = 0.0      # m/s downward after t > T while no touchdown was detected
    newton_iters: int = 12
    # touchdown latch (see GaitState): swing ends on contact once t >= early_touchdown_frac * T
    # (contact right after lift-off is ignored), or without contact at t >= T + max_overrun. With
    # max_overrun > 0 and overrun_speed > 0 a foot that has not found the ground by T (e.g. stepping
    # down) keeps descending for up to max_overrun s instead of becoming a stance foot in the air.
    early_touchdown_frac: float = 0.5
    max_overrun: float = 0.0        # s


def min_jerk(t: jax.Array, p0: jax.Array, pT: jax.Array, T: float):
    """Minimum-jerk interpolation p0 -> pT over [0, T]; t is clipped to [0, T].

    p0, pT: (..., k). Returns position, velocity, acceleration with the shape of p0.
    """
    tau = jnp.clip(t / T, 0.0, 1.0)
    inside = (t >= 0.0) & (t <= T)
    s = tau**3 * (10.0 - 15.0 * tau + 6.0 * tau**2)
    ds = 30.0 * tau**2 * (1.0 - tau) ** 2 / T
    dds = 60.0 * tau * (1.0 - tau) * (1.0 - 2.0 * tau) / T**2
    dp = pT - p0
    ds = jnp.where(inside, ds, 0.0)
    dds = jnp.where(inside, dds, 0.0)
    return p0 + dp * s[..., None], dp * ds[..., None], dp * dds[..., None]


def bezier_middle_point(z0: jax.Array, zT: jax.Array, clearance: jax.Array, iters: int = 12,
                        min_clearance: float = 1e-3) -> jax.Array:
    """P2 of the control points [z0, z0, P2, zT, zT] whose curve peaks at max(z0, zT) + clearance."""
    h = jnp.maximum(clearance, min_clearance)
    apex = jnp.maximum(z0, zT) + h
    # start where z(0.5) = 0.3125 (z0 + zT) + 0.375 P2 >= apex, hence z* >= apex (right of the root)
    p2 = (apex - 0.3125 * (z0 + zT)) / 0.375

    def body(_, p2):
        a, b = p2 - z0, p2 - zT
        s = a + b
        zs = p2 - a * b / s - (a * b) ** 2 / s**3
        ts = a / s
        slope = 6.0 * ts**2 * (1.0 - ts) ** 2
        return p2 - (zs - apex) / slope

    return jax.lax.fori_loop(0, iters, body, p2)


def bezier_z(t: jax.Array, z0: jax.Array, zT: jax.Array, p2: jax.Array, T: float):
    """Degree-4 Bezier [z0, z0, p2, zT, zT] at phase t in [0, T]: (z, dz/dt, d2z/dt2)."""
    tau = jnp.clip(t / T, 0.0, 1.0)
    inside = (t >= 0.0) & (t <= T)
    a, b = p2 - z0, p2 - zT
    u = 1.0 - tau
    z = p2 - a * u**3 * (1.0 + 3.0 * tau) - b * tau**3 * (4.0 - 3.0 * tau)
    dz = 12.0 * tau * u * (a * u - b * tau) / T
    ddz = 12.0 * (a * u * (1.0 - 3.0 * tau) - b * tau * (2.0 - 3.0 * tau)) / T**2
    return z, jnp.where(inside, dz, 0.0), jnp.where(inside, ddz, 0.0)


def swing_trajectory(t: jax.Array, start: jax.Array, target: jax.Array, clearance: jax.Array,
                     cfg: SwingConfig = SwingConfig()):
    """Swing-foot reference at phase time t (section III-D).

    start:  (3,) foot position latched at the last touchdown (same frame as target, e.g. world).
    target: (3,) landing point (may change every policy tick).
    clearance: () h_sw, apex height above max(start_z, target_z).
    Returns (pos (3,), vel (3,), acc (3,)).
    """
    T = cfg.step_duration
    pxy, vxy, axy = min_jerk(t, start[:2], target[:2], T)
    p2 = bezier_middle_point(start[2], target[2], clearance, cfg.newton_iters, cfg.min_clearance)
    z, dz, ddz = bezier_z(t, start[2], target[2], p2, T)
    late = jnp.maximum(t - T, 0.0)
    z = z - cfg.overrun_speed * late
    dz = jnp.where(t > T, -cfg.overrun_speed, dz)
    pos = jnp.concatenate([pxy, z[None]])
    vel = jnp.concatenate([vxy, dz[None]])
    acc = jnp.concatenate([axy, ddz[None]])
    return pos, vel, acc


@struct.dataclass
class GaitState:
    """Walking-phase state the env carries between physics steps (one env).

    stance:      () int32, 0 = left foot is the stance foot, 1 = right.
    t_phase:     () seconds since the last touchdown (swing phase time t of section III-D).
    swing_start: (3,) swing-foot position latched at the last touchdown (world frame).
    stance_pos:  (3,) stance-foot position latched at the last touchdown (world frame).
    steps:       () int32, number of touchdowns so far.
    """
    stance: jax.Array
    t_phase: jax.Array
    swing_start: jax.Array
    stance_pos: jax.Array
    steps: jax.Array

    @staticmethod
    def init(stance: int, foot_pos: jax.Array) -> "GaitState":
        """foot_pos: (2, 3) current (left, right) sole-centre positions."""
        stance = jnp.asarray(stance, jnp.int32)
        return GaitState(stance=stance, t_phase=jnp.zeros(()), swing_start=foot_pos[1 - stance],
                         stance_pos=foot_pos[stance], steps=jnp.zeros((), jnp.int32))


def update_gait(g: GaitState, foot_pos: jax.Array, swing_contact: jax.Array, dt: float,
                cfg: SwingConfig = SwingConfig()) -> tuple[GaitState, jax.Array]:
    """Advance the phase by dt; at touchdown swap stance/swing and latch the feet (section III-D).

    Touchdown: the swing foot touches the ground (swing_contact, bool) after early_touchdown_frac * T,
    or the phase ends without contact (t >= T + max_overrun; max_overrun = 0: at T).
    foot_pos: (2, 3) current sole-centre positions.
    Returns (new state, touchdown flag).
    """
    t = g.t_phase + dt
    T = cfg.step_duration
    touchdown = (t >= T + cfg.max_overrun) | (swing_contact & (t >= cfg.early_touchdown_frac * T))
    new_stance = jnp.where(touchdown, 1 - g.stance, g.stance)
    g2 = GaitState(
        stance=new_stance,
        t_phase=jnp.where(touchdown, 0.0, t),
        # the old swing foot becomes the stance foot; the old stance foot starts swinging from here
        swing_start=jnp.where(touchdown, foot_pos[g.stance], g.swing_start),
        stance_pos=jnp.where(touchdown, foot_pos[1 - g.stance], g.stance_pos),
        steps=g.steps + touchdown.astype(jnp.int32),
    )
    return g2, touchdown
