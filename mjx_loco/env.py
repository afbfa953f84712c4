"""The batched MJX environment of paper section III (A/B/C/F): a Digit-like biped on per-env terrain.

    env = LocoEnv(EnvConfig(terrain_obs="map"))
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(key, n_envs))
    state = jax.jit(jax.vmap(env.step))(state, actions)          # actions (n_envs, 6)

One policy step (33 Hz, paper III-F) = `n_substeps` = 30 physics steps of 1 ms. Each physics step
evaluates the swing trajectory (III-D) from the latched start to the current landing target, runs the
low-level controller (the TSID of III-E: one warm-started QP) and `mjx.step`.

Terrain (III-F): `reset` draws a family from `families` with `family_weights`, generates the terrain
(`mjx_loco.terrain`), and keeps its heights in metres in `info["heights"]` (ny, nx). The physics sees it
as this env's MuJoCo heightfield: `step` rebuilds `hfield_data` from the heights and runs mjx.step on
`model.replace(hfield_data=...)`; under `jax.vmap` that model leaf is batched, every other leaf shared.

Frames. "World" is the terrain frame of docs/HELPERS.md (z up, robot facing +x at reset). The
stance-foot frame of III-B: origin at the stance foot's sole-centre site, axes yaw-aligned with that foot
(roll and pitch dropped). The commanded velocity (v_x^d, v_y^d) is in the heading frame; the heading is
the world +x axis (yaw 0), which the TSID's orientation task tracks.

Gait (III-D). A step lasts T = 0.4 s. Stance and swing switch at touchdown: when the swing foot's vertical
contact force exceeds `touchdown_force` once t >= swing.early_touchdown_frac * T (early contact, e.g. on a
step up, or contact at the end of the phase), or, with no contact, at t >= T + swing.max_overrun (late
touchdown: the foot keeps descending at swing.overrun_speed after T, e.g. when stepping down blind). At every touchdown the new swing foot's
position is latched as the start of its trajectory and the new stance foot's position as the stance
hold target. If a touchdown falls inside a policy step, the new swing foot's target is its own start
(lift in place) until the next policy tick gives a landing point.

Action (III-C) a = (p_X, p_Y, p_Z, h_sw, xdot_off, ydot_off), clipped to [action_low, action_high]:
- (p_X, p_Y): landing point of the swing foot relative to the base, in the base's yaw frame. It is turned
  into a world target at every policy tick (target = base xy now + R(yaw) p), so as the swing ends it is
  the landing point relative to the base at the end of the swing, as the paper words it.
- p_Z: landing height relative to the stance foot's sole (our reading: relative to the base would tie the
  landing height to the untracked base height; relative to the stance foot 0 means "same level").
- h_sw: swing clearance, the apex of the 5-point Bezier z trajectory (see mjx_loco.control.trajectories).
- (xdot_off, ydot_off): offsets added to the commanded base velocity that the TSID tracks (heading frame).

Observation (III-B), all in the stance-foot frame, in this order (see `obs_layout`):
  x_b = (x, y, xdot, ydot) base relative to the stance foot (4), h_b base height over it (1),
  e_vbar = vbar - v^d (2) with vbar the base velocity averaged over the last ~T (13 policy steps),
  v_x^d, v_y^d (2), p_sw (3) and v_sw (3) swing foot position and velocity, terrain features z (m),
  a_{t-1} (6): the action that produced this state (the "last policy action" at the next decision).
Terrain features (`terrain_obs`): the local 20 x 40 height map (mjx_loco.heightmap: heights relative to
the base, yaw-aligned, at the base) passed through `terrain_encoder`:
  'latent'  encoder = the VAE's mu (policy A); needs an encoder (or `vae_checkpoint`);
  'map'     the raw 800 cells (policy D), encoder = identity unless one is given;
  'blind'   policy C: the encoder applied to the map of flat ground, a constant (every cell
            `blind_map_height` = -0.92 m, flat ground under the nominal base height); with no encoder
            that is 800 constant cells;
  'none'    no terrain part.

Reward (eqs. (9)-(11)): r = w . [r_vx, r_vy, r_swx, r_swy, r_swz, r_swh, r_swf, r_a], each term
exp(-s * ||measured - desired||^2) with s = `reward_scales` (paper: 1, except r_swf whose force is in
newtons; see `reward_terms` for what is measured). Every term is logged as metrics["reward/<name>"].

Termination (III-F): |roll| or |pitch| of the base > 1 rad, base height over the stance foot < 0.4 m, or a
non-finite state (counted in metrics["nan_terminations"]; that env's obs and reward are zeroed, the other
envs are untouched). Truncation after 300 policy steps (9 s): done = 1 and info["truncation"] = 1.

Kinematic quantities read from `data` (site positions, body velocities, contact forces) are those of the
last mjx.step's forward pass, i.e. of the state 1 ms before `data.qpos`; base pose and velocity come from
qpos/qvel directly.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Callable, NamedTuple, Optional

import flax.struct
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jax import lax
from mujoco import mjx

from mjx_loco import heightmap as hmap
from mjx_loco import robot as R
from mjx_loco import terrain as T
from mjx_loco.control import trajectories as traj
from mjx_loco.control import tsid as tsid_lib
from mjx_loco.qp import QPSettings
from mjx_loco.qp.admm import BACKENDS as QP_BACKENDS, MATVECS as QP_MATVECS, TRIANGULAR as QP_TRIANGULAR
from mjx_loco.common import check, choice

TERM_NAMES = ("vx", "vy", "swx", "swy", "swz", "swh", "swf", "a")   # eq. (9), in the order of w
TERRAIN_OBS = ("latent", "map", "blind", "none")
CONTROLLERS = ("tsid", "pd")
ACTION_NAMES = ("p_x", "p_y", "p_z", "h_sw", "xdot_off", "ydot_off")


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Environment settings; defaults are the paper's (section III) where it gives a value."""
    # timing, paper III-F: policy at 33 Hz over a 1 kHz controller, 300 steps = 9 s
    n_substeps: int = 30
    episode_length: int = 300
    # T = 0.4 s fixed step (III-D, IV-C). Late touchdown: a swing foot with no ground contact at T keeps
    # descending at 0.4 m/s for up to 0.2 s (8 cm) before it is declared the stance foot anyway; without
    # it a blind step down (hills, slopes) made a stance foot of a foot still 5-10 cm in the air.
    swing: traj.SwingConfig = traj.SwingConfig(overrun_speed=0.4, max_overrun=0.2)
    # terrain, paper III-F: a family drawn per episode from the training set
    terrain: T.TerrainConfig = T.TerrainConfig()
    families: tuple = T.TRAIN_FAMILIES
    family_weights: tuple = (1.0, 1.0, 1.0, 1.0, 1.0)   # the paper gives none: uniform
    heightmap: hmap.HeightMapConfig = hmap.HeightMapConfig()
    terrain_obs: str = "latent"
    vae_checkpoint: str = ""                    # used when terrain_obs is latent/blind and no encoder is passed
    map_history: int = 1                        # height maps stacked for a history-aware encoder (II-D)
    blind_map_height: float = -0.92             # every cell of the flat-ground map (policy C), m rel. base
    # commands, sampled per episode (III-F). vx: 0..0.6 m/s brackets the 0.5 m/s evaluation speed;
    # vy: +-0.1 m/s keeps a 9 s episode (plus the map's 0.5 m half width) inside the 4 m wide terrain.
    vx_range: tuple = (0.0, 0.6)
    vy_range: tuple = (-0.1, 0.1)
    # initial state: normal about the double-support crouch (III-F); the paper gives no spread
    nominal_height: float = R.CROUCH_HEIGHT     # pelvis over the soles at reset (0.92 m)
    init_joint_std: float = 0.02                # rad, every leg joint
    init_base_xy_std: float = 0.02              # m
    init_yaw_std: float = 0.05                  # rad
    init_qvel_std: float = 0.05                 # m/s and rad/s, every dof
    random_first_stance: bool = True            # first stance foot drawn at random (else left)
    # action a = (p_X, p_Y, p_Z, h_sw, xdot_off, ydot_off) bounds (III-C; the paper gives none)
    action_low: tuple = (-0.3, -0.35, -0.3, 0.02, -0.3, -0.3)
    action_high: tuple = (0.6, 0.35, 0.3, 0.3, 0.3, 0.3)
    # reward, eqs. (9)-(11)
    reward_weights: tuple = (0.2, 0.1, 0.075, 0.075, 0.15, 0.2, 0.15, 0.1)
    reward_scales: tuple = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1e-4, 1.0)  # r_swf: exp(-(|F| / 100 N)^2)
    foothold_y_offset: float = 0.1              # p_y_off = +-0.1 (III-G)
    clearance_target: float = 0.05              # 5 cm above the terrain (III-G)
    # termination (III-F)
    max_tilt: float = 1.0                       # rad, |roll| or |pitch|
    min_base_height: float = 0.4                # m, base over the stance foot
    # gait switching (see module doc): early touchdown after swing.early_touchdown_frac * T
    touchdown_force: float = 50.0               # N, vertical force on the swing foot that counts as contact
    # low level
    controller: str = "tsid"                    # 'tsid' (III-E) or 'pd' (joint PD to the crouch: standing)
    # The closed-chain robot (toe rods closed by MJCF connect equalities) is the default: by the
    # issue's rule it is, unless it costs more than 30 % of throughput. It cost 20 % on an H100
    # (0.796x the open chain's controlled env at 4096 envs, docs/bench/h100-s3/bench_env.json)
    # and walked as well (98.9 % of 1024 flat envs, docs/results/walk_full_closed_h100.json).
    closed_chain: bool = True
    pd_kp: float = 300.0
    pd_kd: float = 10.0
    # single_stance: the gait has exactly one stance foot at every ms (Gait.phase.stance, one-hot
    # to the TSID), so the QP carries only that foot's forces: the same solution as the both-feet
    # form (tests/test_qp_controller.py), with n 50 -> 38 and m 58 -> 42 on the closed chain.
    tsid: tsid_lib.TSIDConfig = tsid_lib.TSIDConfig(single_stance=True)
    qp: QPSettings = tsid_lib.controller_qp_settings()   # per-ms solve, warm-started from the previous ms
    qp_reset: QPSettings = tsid_lib.reset_qp_settings()  # the cold solve at reset (the first warm start)
    # The solve of the first ms after each policy tick, where the new action moves the swing and
    # velocity references; None = `qp`. At 50 iterations that ms's mean primal residual was 8.9e-3
    # against 1.1e-3 for the others (8 flat CPU envs, 3 s, `python -m experiments.residual_trace`,
    # docs/results/residual_trace_flat_tick0_cpu.json), and the policy-step mean residual sat at
    # the 1e-3 target (9.95e-4, 16 flat envs, 9 s,
    # docs/results/walk_flat16_closed_soft_cpu.json). 150 iterations there gave 6.9e-4
    # (docs/results/walk_flat16_closed_soft_tick150_cpu.json) for (150 + 29 * 50) / (30 * 50) = 1.07x
    # the QP iterations. Set it with `with_qp(tick_iters=...)`, which keeps its other settings = `qp`
    # except the equilibration: the tick solve runs OSQP's full one (control.tsid.tick_qp_settings).
    qp_tick: Optional[QPSettings] = tsid_lib.tick_qp_settings(tsid_lib.controller_qp_settings(), 150)

    def validate(self) -> "EnvConfig":
        choice("terrain_obs", self.terrain_obs, TERRAIN_OBS)
        choice("controller", self.controller, CONTROLLERS)
        check(self.n_substeps >= 1, f"n_substeps {self.n_substeps} must be >= 1")
        check(self.episode_length >= 1, f"episode_length {self.episode_length} must be >= 1")
        check(self.swing.step_duration > 0, f"swing.step_duration {self.swing.step_duration} must be > 0")
        check(len(self.families) >= 1, "families is empty; name at least one of " + ", ".join(T.FAMILIES))
        for f in self.families:
            check(f in T.FAMILIES, f"unknown terrain family {f!r}; allowed: {', '.join(T.FAMILIES)}")
        check(len(self.family_weights) == len(self.families) and all(w >= 0 for w in self.family_weights)
              and sum(self.family_weights) > 0,
              f"family_weights {self.family_weights} must be {len(self.families)} non-negative numbers, not all 0")
        check(len(self.action_low) == 6 and len(self.action_high) == 6
              and all(lo <= hi for lo, hi in zip(self.action_low, self.action_high)),
              f"action bounds must be 6 pairs with low <= high, got {self.action_low} / {self.action_high}")
        check(len(self.reward_weights) == 8 and len(self.reward_scales) == 8,
              "reward_weights and reward_scales need 8 entries (eq. (9))")
        check(self.vx_range[0] <= self.vx_range[1] and self.vy_range[0] <= self.vy_range[1],
              f"command ranges must be (low, high), got vx {self.vx_range} vy {self.vy_range}")
        check(self.map_history >= 1, f"map_history {self.map_history} must be >= 1")
        return self

    def with_qp(self, iters: Optional[int] = None, backend: Optional[str] = None,
                tick_iters: Optional[int] = None, ruiz: Optional[int] = None,
                warm_scaling: Optional[bool] = None, triangular: Optional[str] = None,
                loop: Optional[str] = None, warps: Optional[int] = None,
                matvec: Optional[str] = None, eq_rows: Optional[int] = None) -> "EnvConfig":
        """A copy with the per-ms solve's settings changed; the tick solve (`qp_tick`) follows
        `qp` in everything but its iteration count and equilibration (tsid.tick_qp_settings).
        tick_iters = 0 drops the separate tick solve (that ms then uses `qp`). ruiz / warm_scaling /
        triangular / loop / warps / matvec set QPSettings.scaling / .warm_scaling / .triangular /
        .loop / .pallas_warps (Triton warps per program of the QP kernels) / .matvec; eq_rows sets
        QPSettings.eq_rows (the QP's leading equalities kept exactly; at most
        TSIDModel.eq_rows(cfg.tsid), which LocoEnv checks: 14 on the closed chain's default QP).
        One-line UsageError on bad values."""
        check(iters is None or (isinstance(iters, int) and iters >= 0), f"qp iters {iters!r} must be an int >= 0")
        check(tick_iters is None or (isinstance(tick_iters, int) and tick_iters >= 0),
              f"qp tick iters {tick_iters!r} must be an int >= 0 (0 = as every ms)")
        check(backend is None or backend in QP_BACKENDS, f"unknown qp backend {backend!r}; allowed: {', '.join(QP_BACKENDS)}")
        check(ruiz is None or (isinstance(ruiz, int) and ruiz >= 0), f"qp ruiz steps {ruiz!r} must be an int >= 0")
        check(eq_rows is None or (isinstance(eq_rows, int) and eq_rows >= 0),
              f"qp eq_rows {eq_rows!r} must be an int >= 0")
        check(not (warm_scaling and backend in ("pallas", "auto")),
              f"qp warm scaling is XLA-only; got backend {backend!r} (the fused kernel equilibrates from the identity)")
        qp = self.qp
        sc = {k: v for k, v in (("iters", iters), ("scaling", ruiz), ("warm_scaling", warm_scaling),
                                ("triangular", triangular), ("loop", loop), ("pallas_warps", warps),
                                ("matvec", matvec), ("eq_rows", eq_rows))
              if v is not None}
        if sc:
            qp = dataclasses.replace(qp, **sc).validate()
        if backend is not None:
            qp = qp.with_backend(backend)
        tick = self.qp_tick if tick_iters is None else (None if tick_iters == 0 else tick_iters)
        if tick is not None:
            tick = tsid_lib.tick_qp_settings(qp, tick if isinstance(tick, int) else tick.iters)
        return dataclasses.replace(self, qp=qp, qp_tick=tick)

    def with_tsid(self, **changes) -> "EnvConfig":
        """A copy with TSIDConfig fields changed (e.g. contact_mode="hard", normal_rows=True);
        TSIDConfig checks them (UsageError)."""
        return dataclasses.replace(self, tsid=dataclasses.replace(self.tsid, **changes))

    @property
    def policy_dt(self) -> float:
        return self.n_substeps * 0.001   # the model's timestep is checked to be 1 ms

    @property
    def step_duration(self) -> float:
        return self.swing.step_duration

    @property
    def vbar_window(self) -> int:
        """Policy steps averaged into vbar: the last step duration T (13 x 30 ms = 0.39 s)."""
        return max(1, int(round(self.step_duration / self.policy_dt)))


# ---------------------------------------------------------------- state

@flax.struct.dataclass
class Gait:
    """Walking phase of one env (III-D). Positions in the world frame (m)."""
    phase: traj.GaitState    # stance side, phase time, latched swing start / stance position, steps
    target: jax.Array        # (3,) landing target of the swing foot (set at each policy tick)
    clearance: jax.Array     # () h_sw of the current action
    z_max: jax.Array         # () highest swing-foot sole height this swing, relative to the stance sole

    @property
    def stance(self) -> jax.Array:
        return self.phase.stance


@flax.struct.dataclass
class State:
    data: mjx.Data
    obs: jax.Array
    reward: jax.Array
    done: jax.Array
    metrics: dict
    info: dict


@flax.struct.dataclass
class Refs:
    """Task-space references for the low-level controller at one physics step (world frame)."""
    stance: jax.Array        # () int32, 0 left / 1 right
    swing_pos: jax.Array     # (3,) swing-foot sole
    swing_vel: jax.Array     # (3,)
    swing_acc: jax.Array     # (3,)
    stance_pos: jax.Array    # (3,) stance-foot sole hold target
    base_vel: jax.Array      # (3,) desired base linear velocity (z = 0)
    yaw: jax.Array           # () desired heading (roll, pitch 0)
    base_height: jax.Array   # () nominal pelvis height over the stance sole (for controllers that use it)


# ---------------------------------------------------------------- small maths

def quat_to_rpy(q: jax.Array) -> jax.Array:
    """Unit quaternion (w, x, y, z) -> (roll, pitch, yaw), ZYX convention (rad)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    roll = jnp.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = jnp.arcsin(jnp.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return jnp.stack([roll, pitch, yaw])


def yaw_of_mat(xmat: jax.Array) -> jax.Array:
    """Heading of a rotation matrix (3, 3) (or its flat (9,) form): angle of its x axis in the xy plane."""
    m = xmat.reshape(3, 3)
    return jnp.arctan2(m[1, 0], m[0, 0])


def rotate_z(v: jax.Array, yaw: jax.Array) -> jax.Array:
    """Rotate a 2- or 3-vector (...) about z by yaw (local -> world for +yaw)."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    x, y = c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]
    return jnp.concatenate([jnp.stack([x, y], -1), v[..., 2:]], -1)


def to_yaw_frame(v: jax.Array, yaw: jax.Array) -> jax.Array:
    """World vector -> the yaw-aligned frame of heading yaw."""
    return rotate_z(v, -yaw)


def exp_kernel(err: jax.Array, scale: float) -> jax.Array:
    """exp(-scale * ||err||^2), eqs. (10)-(11); err (..., k) or scalar."""
    err = jnp.atleast_1d(err)
    return jnp.exp(-scale * jnp.sum(err * err, axis=-1))


def reward_terms(*, vbar: jax.Array, command: jax.Array, land_rel: jax.Array, foothold: jax.Array,
                 z_max: jax.Array, clearance_ref: jax.Array, swing_force_sq: jax.Array,
                 action: jax.Array, prev_action: jax.Array, scales) -> dict:
    """The 8 terms of eq. (9), each in [0, 1]. All positions in the stance-foot frame (m).

    vbar (2,)          base velocity averaged over the last step, vs the command (2,)       -> r_vx, r_vy
    land_rel (3,)      commanded landing point of the swing foot (action target), vs the
    foothold (3,)      heuristic foothold (v_x^d T, v_y^d T +- 0.1, terrain height there)   -> r_swx/y/z
    z_max ()           highest swing-foot height reached this swing, vs clearance_ref () =
                       terrain under the swing foot + 5 cm                                  -> r_swh
    swing_force_sq ()  mean over the policy step of ||F_swing||^2 (N^2), vs 0              -> r_swf
    action, prev_action (6,)                                                                 -> r_a, eq. (10)
    """
    s = scales
    return {
        "vx": exp_kernel(vbar[0] - command[0], s[0]),
        "vy": exp_kernel(vbar[1] - command[1], s[1]),
        "swx": exp_kernel(land_rel[0] - foothold[0], s[2]),
        "swy": exp_kernel(land_rel[1] - foothold[1], s[3]),
        "swz": exp_kernel(land_rel[2] - foothold[2], s[4]),
        "swh": exp_kernel(z_max - clearance_ref, s[5]),
        "swf": jnp.exp(-s[6] * swing_force_sq),
        "a": exp_kernel(action - prev_action, s[7]),
    }


def weighted_reward(terms: dict, weights) -> jax.Array:
    """Eq. (9): w^T [r_vx, ..., r_a]."""
    return sum(w * terms[n] for w, n in zip(weights, TERM_NAMES))


def foothold_target(command: jax.Array, stance: jax.Array, step_duration: float, y_offset: float) -> jax.Array:
    """Heuristic foothold (x, y) in the stance-foot frame (III-G).

    The paper prints p_x = v_x^d / T; we read it as v_x^d * T, the distance the base covers in one step
    (the /T is dimensionally a velocity divided by a time, not a length). The lateral offset puts the swing
    foot on its own side: +0.1 (to the left) when the right foot is the stance foot, -0.1 otherwise.
    """
    side = jnp.where(stance == 1, 1.0, -1.0)   # swing foot is the left one when the right one stands
    return jnp.stack([command[0] * step_duration, command[1] * step_duration + side * y_offset])


def is_terminated(rpy: jax.Array, base_height_over_stance: jax.Array, max_tilt: float, min_height: float):
    """III-F: |roll| or |pitch| > max_tilt, or base height over the stance foot < min_height."""
    return (jnp.abs(rpy[0]) > max_tilt) | (jnp.abs(rpy[1]) > max_tilt) | (base_height_over_stance < min_height)


# ---------------------------------------------------------------- controllers

class PDController:
    """Joint PD to the crouch keyframe: a standing controller for tests and the bare-physics baseline.

    Controller slot protocol (also TSIDController): `init(mx, d) -> cstate` on forward-passed data, and
    `__call__(mx, d, refs, cstate) -> (tau (nu,), cstate, metrics)` on data after the position and
    velocity stages of the current physics step (tsid.controlled_step). `metrics0()` gives the zero
    metrics; names ending in `_max` are maxed over a policy step, the others averaged.
    """

    def __init__(self, info: R.RobotInfo, kp: float, kd: float):
        self.q_adr = np.array(info.leg_qpos_adr)
        self.dof = np.array(info.leg_dofs)
        self.q_ref = np.array(info.key_crouch)[self.q_adr]
        self.lim = np.array(info.torque_limits)   # leg joint k is actuator k (robot.ACTUATOR_NAMES)
        self.kp, self.kd = kp, kd

    def init(self, mx, d, refs=None):
        return ()

    def metrics0(self) -> dict:
        return {}

    def __call__(self, mx, d, refs, cstate):
        q, qd = d.qpos[self.q_adr], d.qvel[self.dof]
        tau = self.kp * (self.q_ref - q) - self.kd * qd
        return jnp.clip(tau, -self.lim, self.lim), cstate, {}


class TickSolve(NamedTuple):
    """The controller's `settings` argument inside LocoEnv.step when EnvConfig.qp_tick is set:
    solve with `settings` where `first` (a traced bool: the first ms of the policy step), else
    with the per-ms settings."""
    settings: QPSettings
    first: jax.Array


class TSIDController:
    """The TSID of III-E (mjx_loco.control.tsid) in the env's controller slot; cstate = the last QP
    solution (the warm start of the next millisecond)."""

    def __init__(self, cfg: "EnvConfig", m: mujoco.MjModel, info: R.RobotInfo):
        self.tm = tsid_lib.make_tsid_model(m, info)
        self.tcfg, self.qp, self.qp_reset = cfg.tsid, cfg.qp, cfg.qp_reset
        most = self.tm.eq_rows(cfg.tsid)
        for name, st in (("qp", cfg.qp), ("qp_tick", cfg.qp_tick)):
            # rows past the leading equalities must never be taken as equalities (l = u read as b̄)
            check(st is None or st.eq_rows <= most,
                  f"EnvConfig.{name}.eq_rows={getattr(st, 'eq_rows', 0)}: this QP has {most} leading equality rows "
                  f"of full rank (TSIDModel.eq_rows); allowed 0..{most}")
        self.base = tsid_lib.TSIDRefs.standing(info, cfg.nominal_height)
        self.solve_fn = None   # None: mjx_loco.qp.solve; the benchmark swaps in a no-op to time assembly

    def refs(self, r: Refs) -> tsid_lib.TSIDRefs:
        onehot = jax.nn.one_hot(r.stance, 2)                          # (2,) 1 on the stance foot
        sw = (1.0 - onehot)[:, None]
        return self.base.replace(
            heading=r.yaw,
            base_pos=jnp.array([0.0, 0.0, 1.0]) * (r.stance_pos[2] + r.base_height),
            base_vel=r.base_vel,
            foot_pos=sw * r.swing_pos + (1 - sw) * r.stance_pos,
            foot_vel=sw * r.swing_vel, foot_acc=sw * r.swing_acc,
            foot_yaw=jnp.full((2,), r.yaw))

    def _solve(self, mx, d, refs, warm, settings):
        stance = jax.nn.one_hot(refs.stance, 2)
        solve = self.solve_fn
        if isinstance(settings, TickSolve):
            solve, settings = self._tick_solve(settings), None
        return tsid_lib.tsid_step(self.tm, self.tcfg, mx, d, self.refs(refs), stance, warm=warm,
                                  qp_settings=settings, solve_fn=solve)

    def _tick_solve(self, ts: TickSolve) -> Callable:
        """The policy tick's settings on the first ms, `self.qp` on the others, chosen by a lax.cond
        around the QP solve only (LocoEnv.step says why)."""
        base = self.solve_fn if self.solve_fn is not None else tsid_lib._default_solve()
        per_ms = self.qp

        def solve(P, q, A, l, u, warm=None, settings=None):
            return lax.cond(ts.first, lambda *a: base(*a, warm=warm, settings=ts.settings),
                            lambda *a: base(*a, warm=warm, settings=per_ms), P, q, A, l, u)
        return solve

    def init(self, mx, d, refs=None):
        return self._solve(mx, d, refs, None, self.qp_reset)[1]

    def metrics0(self) -> dict:
        z = jnp.zeros(())
        return {"qp/prim_res": z, "qp/dual_res": z, "qp/prim_res_max": z, "qp/dual_res_max": z,
                "qp/viol_max": z, "qp/dyn_res_max": z, "qp/failed": z, "qp/not_converged": z}

    def __call__(self, mx, d, refs, cstate, settings=None):
        tau, sol, out = self._solve(mx, d, refs, cstate, self.qp if settings is None else settings)
        return tau, sol, {"qp/prim_res": out.prim_res, "qp/dual_res": out.dual_res,
                          "qp/prim_res_max": out.prim_res, "qp/dual_res_max": out.dual_res,
                          "qp/viol_max": out.viol, "qp/dyn_res_max": out.dyn_res,
                          "qp/failed": (~sol.ok).astype(jnp.float32),
                          "qp/not_converged": (~sol.converged).astype(jnp.float32)}


def _make_controller(cfg: "EnvConfig", m: mujoco.MjModel, info: R.RobotInfo):
    if cfg.controller == "pd":
        return PDController(info, cfg.pd_kp, cfg.pd_kd)
    return TSIDController(cfg, m, info)


# ---------------------------------------------------------------- the environment

def _terrain_hfield_spec(tcfg: T.TerrainConfig) -> R.HFieldSpec:
    """The robot's HFieldSpec for the terrain grid, in terrain.to_hfield_data's fixed z range."""
    return R.HFieldSpec(nrow=tcfg.ny, ncol=tcfg.nx, x0=tcfg.x0, y0=tcfg.y0, res=tcfg.res,
                        z_min=tcfg.z_min, z_range=tcfg.z_max - tcfg.z_min, base=tcfg.hfield_base)


def vae_encoder(path: str) -> tuple[Callable, int]:
    """(maps -> mu, history) from a VAE checkpoint (mjx_loco.vae.checkpoint). maps: (20, 40) or (n, 20, 40)."""
    from mjx_loco.vae import checkpoint as ckpt

    vcfg, params = ckpt.load(path)

    def encode(maps):
        return ckpt.encode(params, vcfg, maps[None])[0]

    return encode, vcfg.history


class LocoEnv:
    """Pure, jit- and vmap-able `reset(key) -> State` and `step(state, action) -> State` (one env)."""

    def __init__(self, config: EnvConfig = EnvConfig(), terrain_encoder: Optional[Callable] = None):
        cfg = config.validate()
        self.cfg = cfg
        self.tcfg = cfg.terrain
        T.check_config(self.tcfg)
        self.m = R.load_model(_terrain_hfield_spec(self.tcfg), closed_chain=cfg.closed_chain)
        check(abs(self.m.opt.timestep - 0.001) < 1e-12,
              f"model timestep {self.m.opt.timestep} s; the env needs 1 ms physics steps (paper III-F)")
        self.info = R.robot_info(self.m)
        self.mx = mjx.put_model(self.m)
        check(self.m.nhfield == 1, "the env expects exactly one hfield (the terrain)")

        # ids, looked up once (style: never inside step)
        inf = self.info
        self.foot_sites = np.array(inf.foot_sites)
        self.foot_bodies = np.array(inf.foot_bodies)
        self.leg_q = np.array(inf.leg_qpos_adr)
        self._key = np.array(R.standing_qpos(inf, cfg.nominal_height))
        self._family_ids = np.array([T.family_id(f) for f in cfg.families], np.int32)
        w = np.asarray(cfg.family_weights, np.float64)
        self._family_logits = np.log(np.maximum(w / w.sum(), 1e-30)).astype(np.float32)
        self._act_lo = np.asarray(cfg.action_low, np.float32)
        self._act_hi = np.asarray(cfg.action_high, np.float32)
        self._sphere_r = R.SPHERE_RADIUS
        self._contacts = _FootContacts(self.m, self.mx, inf)
        self._root = int(self.m.body_rootid[inf.foot_bodies[0]])     # cvel/cdof are about its subtree com
        self._pd = PDController(inf, cfg.pd_kp, cfg.pd_kd)           # bare-physics baseline

        self.controller = _make_controller(cfg, self.m, inf)

        # terrain features
        self.encoder, self.map_history = self._setup_encoder(terrain_encoder)
        hm = cfg.heightmap
        self._map_shape = (self.map_history, hm.rows, hm.cols) if self.map_history > 1 else (hm.rows, hm.cols)
        if cfg.terrain_obs == "none":
            self.feature_size = 0
        else:
            out = jax.eval_shape(self.encoder, jax.ShapeDtypeStruct(self._map_shape, jnp.float32))
            check(out.ndim == 1, f"terrain encoder must map one map {self._map_shape} to a vector, got {out.shape}")
            self.feature_size = int(out.shape[0])
        self._flat_map = np.full(self._map_shape, cfg.blind_map_height, np.float32)
        self.obs_size = 21 + self.feature_size

    # ------------------------------------------------------------ setup helpers

    def _setup_encoder(self, enc):
        cfg = self.cfg
        history = cfg.map_history
        if enc is None and cfg.terrain_obs in ("latent", "blind") and cfg.vae_checkpoint:
            enc, history = vae_encoder(cfg.vae_checkpoint)
        if enc is None:
            check(cfg.terrain_obs != "latent",
                  "terrain_obs 'latent' needs a terrain encoder or vae_checkpoint=<VAE run dir>")
            enc = lambda maps: maps.reshape(-1)   # 'map' (policy D) and encoder-less 'blind'
        return enc, history

    def obs_layout(self) -> dict:
        """name -> slice into the observation vector (III-B order)."""
        sizes = [("x_b", 4), ("h_b", 1), ("e_vbar", 2), ("command", 2), ("p_sw", 3), ("v_sw", 3),
                 ("terrain", self.feature_size), ("prev_action", 6)]
        out, i = {}, 0
        for n, k in sizes:
            out[n] = slice(i, i + k)
            i += k
        return out

    @property
    def action_low(self) -> np.ndarray:
        return self._act_lo.copy()

    @property
    def action_high(self) -> np.ndarray:
        return self._act_hi.copy()

    def clip_action(self, a: jax.Array) -> jax.Array:
        return jnp.clip(a, self._act_lo, self._act_hi)

    @functools.cached_property
    def batched_reset_on_terrain(self) -> Callable:
        """jax.jit(jax.vmap(self.reset_on_terrain)), made once per env: callers that share an env
        (the walk demo and a test session, say) share its compiled programs, one per batch size."""
        return jax.jit(jax.vmap(self.reset_on_terrain))

    @functools.cached_property
    def batched_step(self) -> Callable:
        """jax.jit(jax.vmap(self.step)), made once per env (see batched_reset_on_terrain)."""
        return jax.jit(jax.vmap(self.step))

    def model_for(self, heights: jax.Array):
        """This env's MJX model: the shared model with the terrain's heights as hfield data."""
        return self.mx.replace(hfield_data=T.to_hfield_data(heights, self.tcfg))

    # ------------------------------------------------------------ reset

    def sample_terrain(self, key: jax.Array):
        """(heights (ny, nx), family id into terrain.FAMILIES) drawn from the family mix."""
        kf, kt = jax.random.split(key)
        idx = jax.random.categorical(kf, jnp.asarray(self._family_logits))
        fam = jnp.asarray(self._family_ids)[idx]
        if len(self._family_ids) == 1:
            return T.generate(kt, int(self._family_ids[0]), self.tcfg), fam
        return T.generate(kt, fam, self.tcfg), fam

    def reset(self, key: jax.Array) -> State:
        kt, kr = jax.random.split(key)
        heights, fam = self.sample_terrain(kt)
        return self.reset_on_terrain(kr, heights, fam)

    def reset_on_terrain(self, key: jax.Array, heights: jax.Array, family: jax.Array) -> State:
        """Reset on a given terrain (heights (ny, nx), family id): new command and initial state."""
        cfg = self.cfg
        k = jax.random.split(key, 8)
        mx = self.model_for(heights)
        command = jnp.stack([jax.random.uniform(k[0], (), minval=cfg.vx_range[0], maxval=cfg.vx_range[1]),
                             jax.random.uniform(k[1], (), minval=cfg.vy_range[0], maxval=cfg.vy_range[1])])
        # initial pose: the crouch, noisy (III-F), then lowered/raised so the lowest foot sphere rests
        # on the terrain under it (double support on uneven ground: the other foot may hover)
        q = jnp.asarray(self._key, jnp.float32)
        q = q.at[self.leg_q].add(cfg.init_joint_std * jax.random.normal(k[2], (12,)))
        q = q.at[0:2].add(cfg.init_base_xy_std * jax.random.normal(k[3], (2,)))
        yaw = cfg.init_yaw_std * jax.random.normal(k[4], ())
        q = q.at[3:7].set(jnp.stack([jnp.cos(yaw / 2), 0.0, 0.0, jnp.sin(yaw / 2)]))
        qd = cfg.init_qvel_std * jax.random.normal(k[5], (self.m.nv,))
        # Two passes of the position stage in a loop: the first finds the gap under the feet at the
        # drawn pose, the second runs at the shifted pose and is kept. One fwd_position in the
        # program instead of kinematics + mjx.forward: the jitted reset took 42 s against 52 s to
        # lower, compile and run on the CPU (6 envs, jax 0.10.2; compiled alone, kinematics took 7 s,
        # forward 23.5 s, fwd_position + fwd_velocity 18.6 s). The state is the same (qpos, qvel and
        # site positions equal; the cold QP's x within 6e-5 of its scale, float rounding on an
        # ill-conditioned QP). Nothing reads the acceleration stage's outputs from a reset state: the
        # controller needs positions and velocities (tsid.controlled_step), and mjx.step starts
        # with its own forward pass.
        def place(_, carry):
            q, _d = carry
            dd = mjx.fwd_position(mx, d.replace(qpos=q))
            centres = dd.geom_xpos[self._contacts.sphere_geoms]        # (8, 3)
            ground = hmap.sample_points(heights, self.tcfg, centres[:, :2])
            gap = jnp.min(centres[:, 2] - self._sphere_r - ground)
            return q.at[2].add(-gap), dd

        d = mjx.make_data(mx).replace(qpos=q, qvel=qd)
        (_, d) = lax.fori_loop(0, 2, place, (q, d))
        q = d.qpos
        d = mjx.fwd_velocity(mx, d)

        stance = (jax.random.bernoulli(k[6]).astype(jnp.int32) if cfg.random_first_stance
                  else jnp.zeros((), jnp.int32))
        feet = d.site_xpos[self.foot_sites]                            # (2, 3)
        gait = Gait(phase=traj.GaitState.init(stance, feet), target=feet[1 - stance],
                    clearance=jnp.asarray(cfg.action_low[3], jnp.float32), z_max=jnp.zeros(()))
        cstate = self.controller.init(mx, d, self._references(gait, jnp.concatenate([command, jnp.zeros(1)])))
        K = cfg.vbar_window
        info = {
            "heights": heights,
            "family": jnp.asarray(family, jnp.int32),
            "command": command,
            "gait": gait,
            "ctrl": cstate,
            "prev_action": jnp.zeros(6),
            "base_hist": jnp.broadcast_to(d.qpos[0:2], (K + 1, 2)),
            "step": jnp.zeros((), jnp.int32),
            "truncation": jnp.zeros(()),
        }
        if self.map_history > 1:
            m0 = self._local_map(d, heights)
            info["map_hist"] = jnp.broadcast_to(m0, (self.map_history,) + m0.shape)
        metrics = self._zero_metrics()
        obs = self._observe(d, info)
        return State(data=d, obs=obs, reward=jnp.zeros(()), done=jnp.zeros(()), metrics=metrics, info=info)

    # ------------------------------------------------------------ step

    def step(self, state: State, action: jax.Array) -> State:
        cfg = self.cfg
        a = self.clip_action(jnp.asarray(action, jnp.float32))
        info = dict(state.info)
        mx = self.model_for(info["heights"])
        d0 = state.data
        gait = self._apply_action(d0, info["gait"], a)
        command = info["command"]
        base_vel_ref = jnp.concatenate([command + a[4:6], jnp.zeros(1)])   # heading frame = world (yaw 0)

        tick = cfg.qp_tick if cfg.controller == "tsid" else None

        def substep(carry, first):
            d, g, cst, acc = carry
            refs = self._references(g, base_vel_ref)
            d, (cst, cinfo) = tsid_lib.controlled_step(
                mx, d, lambda dd: self._control(mx, dd, refs, cst, None if tick is None else TickSolve(tick, first)))
            forces = self._contacts.foot_forces(d)                    # (2, 3) world, N
            f_sw = forces[1 - g.stance]
            g, touched = self._advance_gait(d, g, forces)
            acc = {
                "swing_force_sq": acc["swing_force_sq"] + jnp.sum(f_sw * f_sw),
                "touchdowns": acc["touchdowns"] + touched.astype(jnp.float32),
                **{k: jnp.maximum(acc[k], cinfo[k]) if k.endswith("_max") else acc[k] + cinfo[k]
                   for k in acc if k not in ("swing_force_sq", "touchdowns")},
            }
            return (d, g, cst, acc), None

        acc0 = {"swing_force_sq": jnp.zeros(()), "touchdowns": jnp.zeros(()), **self.controller.metrics0()}
        # The tick solve (EnvConfig.qp_tick) runs on the first ms only. It is a lax.cond on the scan
        # index around the QP solve alone, not a peeled first substep: peeling copied the whole
        # physics + TSID body into the program. The step's XLA compile on the CPU (B = 8, jax 0.10.2,
        # /tmp timing script of session 14): 38 s without a tick solve, 55 s peeled, 43 s with the
        # cond. The index is not batched under vmap, so the cond stays a branch (one per ms).
        first = jnp.arange(cfg.n_substeps) == 0
        (d, gait, cstate, acc), _ = lax.scan(substep, (d0, gait, info["ctrl"], acc0), first)
        n = float(cfg.n_substeps)

        info["gait"], info["ctrl"] = gait, cstate
        info["step"] = info["step"] + 1
        info["base_hist"] = jnp.concatenate([info["base_hist"][1:], d.qpos[None, 0:2]], 0)
        if self.map_history > 1:
            info["map_hist"] = jnp.concatenate([info["map_hist"][1:], self._local_map(d, info["heights"])[None]], 0)

        obs = self._observe(d, {**info, "prev_action": a})
        terms = self._reward_terms(d, info, gait, a, state.info["prev_action"], acc["swing_force_sq"] / n)
        reward = weighted_reward(terms, cfg.reward_weights)

        # termination and NaN guard (III-F): a non-finite state, observation or reward ends the episode
        finite = (jnp.all(jnp.isfinite(d.qpos)) & jnp.all(jnp.isfinite(d.qvel)) & jnp.all(jnp.isfinite(obs))
                  & jnp.isfinite(reward))
        rpy = quat_to_rpy(d.qpos[3:7])
        stance_z = d.site_xpos[self.foot_sites][gait.stance][2]
        h_b = d.qpos[2] - stance_z
        term = is_terminated(rpy, h_b, cfg.max_tilt, cfg.min_base_height) | ~finite
        trunc = (info["step"] >= cfg.episode_length) & ~term
        done = term | trunc
        info["truncation"] = trunc.astype(jnp.float32)
        obs = jnp.where(finite, obs, 0.0)
        reward = jnp.where(finite, reward, 0.0)
        terms = {k: jnp.where(finite, v, 0.0) for k, v in terms.items()}
        info["prev_action"] = a

        vbar = self._vbar(info)
        metrics = {
            **{f"reward/{k}": v for k, v in terms.items()},
            "nan_terminations": (~finite).astype(jnp.float32),
            "terminated": term.astype(jnp.float32),
            "touchdowns": acc["touchdowns"],
            "vx": jnp.where(finite, vbar[0], 0.0),
            "vy": jnp.where(finite, vbar[1], 0.0),
            **{k: v if k.endswith("_max") else v / n for k, v in acc.items() if k not in ("swing_force_sq", "touchdowns")},
        }
        return State(data=d, obs=obs, reward=reward, done=done.astype(jnp.float32), metrics=metrics, info=info)

    # ------------------------------------------------------------ gait

    def _apply_action(self, d, g: Gait, a) -> Gait:
        """Policy tick: landing target from the action (see module doc), latched until the next tick."""
        base = d.qpos[0:3]
        yaw = quat_to_rpy(d.qpos[3:7])[2]
        xy = base[0:2] + rotate_z(a[0:2], yaw)
        z = g.phase.stance_pos[2] + a[2]
        return g.replace(target=jnp.concatenate([xy, z[None]]), clearance=a[3])

    def _control(self, mx, d, refs, cst, settings=None):
        tau, cst, cinfo = (self.controller(mx, d, refs, cst) if settings is None
                           else self.controller(mx, d, refs, cst, settings))
        return tau, (cst, cinfo)

    def _references(self, g: Gait, base_vel) -> Refs:
        ph = g.phase
        p, v, acc = traj.swing_trajectory(ph.t_phase, ph.swing_start, g.target, g.clearance, self.cfg.swing)
        return Refs(stance=ph.stance, swing_pos=p, swing_vel=v, swing_acc=acc, stance_pos=ph.stance_pos,
                    base_vel=base_vel, yaw=jnp.zeros(()), base_height=jnp.asarray(self.cfg.nominal_height))

    def _advance_gait(self, d, g: Gait, forces):
        """Advance the phase by 1 ms; at touchdown switch stance, latch the feet (traj.update_gait) and
        point the new swing foot's target at its own start until the next policy tick."""
        feet = d.site_xpos[self.foot_sites]                            # (2, 3)
        sw = 1 - g.stance
        contact = forces[sw, 2] > self.cfg.touchdown_force            # vertical force on the swing foot
        phase, touched = traj.update_gait(g.phase, feet, contact, 0.001, self.cfg.swing)
        z_rel = feet[sw, 2] - g.phase.stance_pos[2]
        g = Gait(phase=phase,
                 target=jnp.where(touched, phase.swing_start, g.target),
                 clearance=g.clearance,
                 z_max=jnp.where(touched, 0.0, jnp.maximum(g.z_max, z_rel)))
        return g, touched

    # ------------------------------------------------------------ observation and reward

    def _stance_frame(self, d, stance):
        sites = self.foot_sites
        p = d.site_xpos[sites][stance]
        yaw = yaw_of_mat(d.site_xmat[sites][stance])
        return p, yaw

    def _foot_velocity(self, d, k):
        """World linear velocity (3,) of foot k's sole site, from the body's cvel (com-based)."""
        b = jnp.asarray(self.foot_bodies)[k]
        site = jnp.asarray(self.foot_sites)[k]
        cvel = d.cvel[b]
        offset = d.site_xpos[site] - d.subtree_com[self._root]
        return cvel[3:] + jnp.cross(cvel[:3], offset)

    def _vbar(self, info):
        """Average base velocity (world xy) over the last min(step, K) policy steps."""
        K = self.cfg.vbar_window
        n = jnp.clip(info["step"], 1, K)
        hist = info["base_hist"]                                       # (K+1, 2), newest last
        old = hist[K - n]
        return (hist[K] - old) / (n * self.cfg.policy_dt)

    def _local_map(self, d, heights):
        yaw = quat_to_rpy(d.qpos[3:7])[2]
        return hmap.sample(heights, self.tcfg, d.qpos[0:3], yaw, self.cfg.heightmap)

    def terrain_features(self, d, info) -> jax.Array:
        mode = self.cfg.terrain_obs
        if mode == "none":
            return jnp.zeros(0)
        if mode == "blind":
            return self.encoder(jnp.asarray(self._flat_map))
        maps = info["map_hist"] if self.map_history > 1 else self._local_map(d, info["heights"])
        return self.encoder(maps)

    def _observe(self, d, info) -> jax.Array:
        g = info["gait"]
        p_st, yaw = self._stance_frame(d, g.stance)
        sw = 1 - g.stance
        base, vb = d.qpos[0:3], d.qvel[0:3]                           # free joint: world-frame linear vel
        rel = to_yaw_frame(base - p_st, yaw)
        vloc = to_yaw_frame(vb, yaw)
        vbar = to_yaw_frame(jnp.concatenate([self._vbar(info), jnp.zeros(1)]), yaw)[:2]
        p_sw = to_yaw_frame(d.site_xpos[self.foot_sites][sw] - p_st, yaw)
        v_sw = to_yaw_frame(self._foot_velocity(d, sw), yaw)
        cmd = info["command"]
        return jnp.concatenate([
            rel[0:2], vloc[0:2], rel[2:3], vbar - cmd, cmd, p_sw, v_sw,
            self.terrain_features(d, info), info["prev_action"]]).astype(jnp.float32)

    def _reward_terms(self, d, info, g: Gait, a, prev_a, swing_force_sq):
        cfg = self.cfg
        p_st, yaw = self._stance_frame(d, g.stance)
        heights = info["heights"]
        sw = 1 - g.stance
        # commanded landing point, stance-foot frame
        land_rel = to_yaw_frame(g.target - p_st, yaw)
        fxy = foothold_target(info["command"], g.stance, cfg.step_duration, cfg.foothold_y_offset)
        f_world = p_st[0:2] + rotate_z(fxy, yaw)
        fz = hmap.sample_points(heights, self.tcfg, f_world) - p_st[2]
        foothold = jnp.concatenate([fxy, fz[None]])
        p_sw = d.site_xpos[self.foot_sites][sw]
        clear_ref = hmap.sample_points(heights, self.tcfg, p_sw[0:2]) - p_st[2] + cfg.clearance_target
        vbar = to_yaw_frame(jnp.concatenate([self._vbar(info), jnp.zeros(1)]), yaw)[:2]
        return reward_terms(vbar=vbar, command=info["command"], land_rel=land_rel, foothold=foothold,
                            z_max=g.z_max, clearance_ref=clear_ref, swing_force_sq=swing_force_sq,
                            action=a, prev_action=prev_a, scales=cfg.reward_scales)

    def _zero_metrics(self) -> dict:
        z = jnp.zeros(())
        return {**{f"reward/{k}": z for k in TERM_NAMES}, "nan_terminations": z, "terminated": z,
                "touchdowns": z, "vx": z, "vy": z, **{k: z for k in self.controller.metrics0()}}

    # ------------------------------------------------------------ bare physics (benchmark baseline)

    def physics_step(self, state: State) -> State:
        """n_substeps of bare mjx.step on the same model and terrain with joint-PD torques: no gait,
        no TSID, no observation. The benchmark's baseline."""
        mx = self.model_for(state.info["heights"])
        pd = self._pd

        def body(d, _):
            tau, _, _ = pd(mx, d, None, ())
            return mjx.step(mx, d.replace(ctrl=tau)), None

        d, _ = lax.scan(body, state.data, None, length=self.cfg.n_substeps)
        return state.replace(data=d)


# ---------------------------------------------------------------- contact forces per foot

class _FootContacts:
    """Per-foot contact force (world frame, N) from MJX's contact slots and constraint forces.

    MJX allocates a fixed set of contact slots (4 per sphere-hfield pair); inactive ones carry zero
    force. The slot -> geom map is only filled by collision, so the foot masks are computed from
    `contact.geom` at run time (a few compares).
    """

    def __init__(self, m: mujoco.MjModel, mx, info: R.RobotInfo):
        spheres = [[], []]
        for g in range(m.ngeom):
            b = int(m.geom_bodyid[g])
            if m.geom_contype[g] and b in info.foot_bodies:
                spheres[info.foot_bodies.index(b)].append(g)
        check(all(spheres), "every foot needs collision geoms")
        self.spheres = [np.array(s) for s in spheres]
        self.sphere_geoms = np.concatenate(self.spheres)
        con = mjx.make_data(mx)._impl.contact
        self.efc_address = np.asarray(con.efc_address)                 # static in MJX
        dims = set(np.asarray(con.dim).tolist())
        check(dims <= {3}, f"foot contacts must have condim 3 (pyramidal or elliptic), got {sorted(dims)}")
        self.pyramidal = m.opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL
        self.active = self.efc_address >= 0

    def foot_forces(self, d) -> jax.Array:
        """(2, 3) total contact force the terrain exerts on each foot, world frame (N)."""
        con = d._impl.contact
        efc = d._impl.efc_force
        adr = np.maximum(self.efc_address, 0)
        frame = con.frame.reshape(-1, 3, 3)                            # rows: normal, tangent1, tangent2
        if self.pyramidal:
            p = efc[adr[:, None] + np.arange(4)[None, :]]              # (ncon, 4) pyramid edge forces
            mu = con.friction
            local = jnp.stack([p.sum(-1), (p[:, 0] - p[:, 1]) * mu[:, 0], (p[:, 2] - p[:, 3]) * mu[:, 1]], -1)
        else:
            local = efc[adr[:, None] + np.arange(3)[None, :]]
        world = jnp.einsum("ki,kij->kj", local, frame) * self.active[:, None]
        g1, g2 = con.geom[:, 0], con.geom[:, 1]
        out = []
        for sph in self.spheres:
            # the normal points from geom1 to geom2 and pushes geom2 along it
            on2 = jnp.isin(g2, sph)
            on1 = jnp.isin(g1, sph)
            w = on2.astype(jnp.float32) - on1.astype(jnp.float32)
            out.append(jnp.sum(world * w[:, None], axis=0))
        return jnp.stack(out)


def add_qp_cli(p) -> None:
    """The QP flags shared by walk_demo, bench.env and experiments.residual_trace (EnvConfig.with_qp)."""
    import argparse
    p.add_argument("--qp-iters", type=int, default=None, help="warm ADMM iterations per physics step")
    p.add_argument("--qp-tick-iters", type=int, default=None,
                   help="ADMM iterations of the first ms after each policy tick (default: EnvConfig.qp_tick; 0 = as every ms)")
    p.add_argument("--qp-backend", default=None,
                   help="QP solver of the 1 kHz loop: xla (default) | pallas (the fused kernel, qp/fused.py) | auto")
    p.add_argument("--qp-ruiz", type=int, default=None,
                   help="Ruiz equilibration steps per solve (QPSettings.scaling; default 10)")
    p.add_argument("--qp-warm-scaling", action=argparse.BooleanOptionalAction, default=None,
                   help="start each solve's equilibration from the last ms's (QPSettings.warm_scaling; XLA only)")
    p.add_argument("--qp-triangular", default=None, choices=QP_TRIANGULAR,
                   help="how the factorisation gets L^-1 (QPSettings.triangular; controller default auto = blocked_chol on a GPU, trsm elsewhere)")
    p.add_argument("--single-stance", action=argparse.BooleanOptionalAction, default=None,
                   help="the QP carries only the stance foot's forces (TSIDConfig.single_stance: the same "
                        "solution, n 42 -> 30 and m 50 -> 34 on the open chain)")
    p.add_argument("--qp-loop", default=None, choices=("xla", "pallas", "auto"),
                   help="the ADMM iterations as XLA ops or one Pallas kernel per QP "
                        "(QPSettings.loop; controller default auto = the per-QP kernel on a GPU)")
    p.add_argument("--qp-warps", type=int, default=None,
                   help="Triton warps per program of the QP kernels (QPSettings.pallas_warps: 1, 2, 4, 8, 16 or 32)")
    p.add_argument("--qp-matvec", default=None, choices=QP_MATVECS,
                   help="QPSettings.matvec (speed only; symmetric: the loop kernel's paired S w / Sᵀ w form)")
    p.add_argument("--qp-eq-rows", type=int, default=None,
                   help="QPSettings.eq_rows: the QP's leading equality rows kept exactly in every ADMM step "
                        "(0 = off, the default; at most TSIDModel.eq_rows, 14 on the closed chain)")


def with_qp_cli(cfg: "EnvConfig", args) -> "EnvConfig":
    """cfg with the flags of add_qp_cli applied."""
    check(args.qp_backend in (None,) + QP_BACKENDS,
          f"unknown --qp-backend {args.qp_backend!r}; allowed: {', '.join(QP_BACKENDS)}")
    cfg = cfg.with_qp(iters=args.qp_iters, backend=args.qp_backend, tick_iters=args.qp_tick_iters,
                      ruiz=args.qp_ruiz, warm_scaling=args.qp_warm_scaling, triangular=args.qp_triangular,
                      loop=args.qp_loop, warps=args.qp_warps, matvec=args.qp_matvec, eq_rows=args.qp_eq_rows)
    if args.single_stance is not None:
        cfg = cfg.with_tsid(single_stance=args.single_stance)
    return cfg
