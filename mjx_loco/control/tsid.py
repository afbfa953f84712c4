"""Task-space inverse dynamics (TSID) of section III-E, one QP per env per physics step (1 kHz).

Pure jax on MJX data; jit/vmap-able. Built from the quantities MJX's own forward pass computes
(mass matrix qM, bias forces, cdof / cvel / cdof_dot), so it costs no extra forward kinematics.

Model (paper eq. (5)-(7)), n = nv, m = nu:
    M(q) qdd + h(q, qd) = B tau + J_c^T f_c + N^T lambda,     h = qfrc_bias - qfrc_passive
    N qdd + Ndot qd = 0                 (loop closure: MJCF `connect` rows, closed-chain variant)
    J_c qdd + Jdot_c qd = 0             (stance contact)
QP (eq. (7)) over x = [qdd (nv), f_c (3 per contact point, 4 points per foot), lambda (2 per planar connect)]:
    min  sum_i ||J_i qdd + Jdot_i qd - A_i||^2_{Q_i} + ||f_c - f_c*||^2_{R_f} + ||lambda||^2_{R_lambda}
    s.t. unactuated rows of the dynamics         (6 floating-base rows + passive joints)   [eq.]
         stance foot spatial acceleration = 0     (6 rows per foot: full rank, see below)  [eq. or cost]
         loop closure                             (2 rows per planar connect, 3 otherwise)  [eq.]
         friction pyramid, 4 sides per point, in the foot frame                             [ineq.]
         0 <= f_n <= f_max (f_n = 0 on a swing foot: static shapes, no branching)          [ineq.]
                                  (only with TSIDConfig.normal_rows=True; off by default)
         |tau| <= tau_max, tau = S_a (M qdd + h - J_c^T f_c - N^T lambda)                  [ineq.]
Task accelerations are the PD law of eq. (8): A_i = A_i* + Kp log(X_m^T X*) + Kd (V* - V_m).

Tasks (weights Q_i in TSIDConfig):
  base orientation  roll = pitch = 0, yaw = heading, zero angular velocity (paper);
  base linear       velocity reference (command + policy offsets); x, y position NOT tracked
                    (paper), pelvis height tracked (kp_base_pos = (0, 0, kp_z));
  swing foot        sole-centre position / velocity / acceleration from section III-D;
  swing foot ori.   flat, yaw = refs.foot_yaw (keeps the landing foot flat);
  posture           leg joints towards refs.posture with a small weight (regularises the
                    swing-leg redundancy and the null space).
Stance foot: "target equal to its current position" is imposed on the foot's spatial
acceleration (6 rows, optionally with damping kd_contact): as equality constraints with
contact_mode="hard" (the paper's form), or by default as the same rows in the cost with a weight
100x the strongest task (contact_mode="soft": an L2-penalised slack, which keeps the QP feasible
when the torque limits cannot hold the foot; see TSIDConfig). The 4 point forces
(12 unknowns) act through the point Jacobians; constraining the 6 rigid-body rows instead of the
12 point rows keeps the equality block full rank (4 coplanar points give rank 6 of 12).

Force reference f_c* (Wensing & Orin 2016 style): the desired centroidal wrench
W* = [m (a_base* - g); 0] (desired linear momentum rate from the base-acceleration command,
zero angular-momentum rate about the CoM) is distributed over the stance points by regularised
least squares, f* = G^T (G G^T + eps I)^-1 W*, G = [I ...; [p_i - c]x ...] (swing columns zeroed).

Contact mask: `stance` (2,) in {0, 1} for (left, right) feet: double support (1, 1), single support
or flight (0, 0). Rows of a swing foot become zero rows with zero bounds and its forces are
bounded to 0, so shapes never change.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from mjx_loco.robot import RobotInfo, robot_info

HI = jax.lax.Precision.HIGHEST


def _mm(a, b):
    return jnp.matmul(a, b, precision=HI)


# --------------------------------------------------------------------------------------------
# configuration, references, constants
# --------------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class TSIDConfig:
    """Gains (eq. (8)), weights Q_i, R_f, R_lambda (eq. (7)) and constraint data.

    Gains are per axis (stiffness 1/s^2, damping 1/s); critically damped pairs by default.
    """
    kp_base_ori: float = 100.0
    kd_base_ori: float = 20.0
    kp_base_pos: tuple[float, float, float] = (0.0, 0.0, 100.0)   # x, y position not tracked (paper)
    kd_base_vel: tuple[float, float, float] = (10.0, 10.0, 20.0)
    kp_swing: float = 400.0
    kd_swing: float = 40.0
    kp_foot_ori: float = 200.0
    kd_foot_ori: float = 28.0
    kp_posture: float = 30.0
    kd_posture: float = 11.0
    w_base_ori: float = 10.0
    w_base_lin: tuple[float, float, float] = (3.0, 3.0, 10.0)
    w_swing: float = 10.0
    w_foot_ori: float = 1.0
    w_posture: float = 0.01
    w_qdd_reg: float = 1e-6     # tiny Tikhonov term on qdd (P positive definite)
    r_force: float = 1e-4       # R_f, per (N)^2
    r_lambda: float = 1e-6      # R_lambda
    mu: float = 0.6             # friction coefficient of the pyramid (MuJoCo floor: 1.0)
    f_max: float = 600.0        # N per contact point (normal)
    f_min: float = 0.0          # N per stance contact point (normal)
    # The 0 <= f_n <= f_max rows, one per contact point (8). False (the default) drops them: with
    # f_min = 0 the pyramid already implies f_n >= 0 (add its +t and -t rows), a swing foot's four
    # pyramid rows become equalities (l = u = 0, which forces f = 0), and f_max is not enforced.
    # m 58 -> 50 on the open chain and 66 -> 58 on the closed one (fused-kernel tile 64 rows, not
    # 128). Why off by default (session 7, H200, docs/results/walk_full_nonormal_h200.json and
    # docs/bench/h200-s7/): 1024 flat envs walk as well (99.7 % success, 0.525 m/s), the mean
    # closed-loop primal residual falls 7.6e-4 -> 3.1e-4 (the 7.6e-4 is the H100 run of session 6),
    # and in bench.env at 4096 envs, same card and call chain, the QP takes 101 ms instead of 115 ms
    # per policy step (ratio to bare physics 0.435 against 0.408). True restores the f_max bound
    # (and allows f_min > 0).
    normal_rows: bool = False
    kd_contact: float = 0.0     # stance-foot velocity damping in the contact rows (1/s)
    # "hard": the stance-foot acceleration rows are equality constraints (paper III-E).
    # "soft": the same rows enter the cost with weight w_contact instead (= a hard constraint
    # with an L2-penalised slack, eliminated). Why soft is the default: with hard rows the QP is
    # primal infeasible whenever holding the stance foot needs more than the torque limits
    # (on hills, 209 of 300 consecutive closed-loop QPs of one env were, per OSQP), and an
    # infeasible QP gives no useful torques. Soft rows keep every QP feasible (the dynamics,
    # cone and torque rows are always jointly feasible: qdd is free) and drop 12 rows (m 70 -> 58
    # with the normal rows, 62 -> 50 without).
    # Measured on an H100 (docs/results/walk_full_*_h100.json, 1024 flat envs, 9 s, 0.5 m/s):
    # soft 99.9 % success, mean closed-loop primal residual 1.0e-3 (max 6.8); hard 99.0 %, 1.1e-2
    # (max 157). On random feasible states the two give torques within 0.05 Nm (tests/test_tsid.py).
    contact_mode: str = "soft"
    w_contact: float = 1e3      # weight of the soft contact rows (100x the strongest task)
    kp_loop: float = 100.0      # Baumgarte terms on the loop closure (1/s^2, 1/s)
    kd_loop: float = 20.0
    # Conditioning (no effect on the solution): forces and loop forces are QP variables in units
    # of force_scale (f = force_scale * x_f, about m g / 8), and the dynamics and torque rows are
    # divided by force_scale, so every row and variable is O(1). With it, 25 warm-started ADMM
    # iterations of mjx_loco.qp give ~0.01-0.02 Nm median torque error in walking (vs ~0.15-0.6
    # Nm unscaled); see tests/test_tsid.py and the module docstring.
    force_scale: float = 60.0
    # rho of the warm-started solves (the solver's per-row rho of inequality rows, scaled problem);
    # None keeps the rho carried by the warm start (the cold solve's estimate).
    qp_rho: Optional[float] = 0.01
    force_ref_eps: float = 1e-4
    # A warm start whose primal residual exceeds this (QP units), or that is flagged failed, is
    # dropped (z = y = 0): after an infeasible QP (e.g. torque limits vs. contact rows under a large
    # disturbance) ADMM's duals grow without bound, and carrying them on kept every later
    # millisecond's QP at residuals ~1e20 (seen on hills), i.e. garbage torques until the fall.
    warm_reset_res: float = 10.0
    # True: the QP carries only the stance foot's contact forces (and its 4 pyramid rows per
    # point, 6 hard contact rows), instead of both feet's with the swing foot's forced to zero by
    # equality rows. The same QP solution (the removed variables are fixed at 0 by the removed
    # rows), with n 42 -> 30 and m 50 -> 34 on the open chain (50 -> 38 and 58 -> 42 closed).
    # Needs a one-hot `stance` (exactly one stance foot): the env's gait has no double support
    # (the paper's, III-D), but standing with both feet down (stance (1, 1)) needs False.
    single_stance: bool = False

    def __post_init__(self):
        from mjx_loco.common import UsageError
        if self.contact_mode not in ("soft", "hard"):
            raise UsageError(f"TSIDConfig.contact_mode={self.contact_mode!r}; allowed: soft, hard")
        if not self.normal_rows and self.f_min != 0:
            raise UsageError(f"TSIDConfig.normal_rows=False needs f_min=0 (the pyramid implies f_n >= 0), "
                             f"got f_min={self.f_min!r}; set normal_rows=True to bound f_n from below")


@struct.dataclass
class TSIDRefs:
    """Task references of one env (world frame). Build with `TSIDRefs.standing` and replace."""
    heading: jax.Array          # () base yaw (rad)
    base_pos: jax.Array         # (3,) only components with kp_base_pos > 0 matter (height)
    base_vel: jax.Array         # (3,) command + policy offsets
    base_acc: jax.Array         # (3,) feed-forward
    foot_pos: jax.Array         # (2, 3) sole-centre targets (used on the swing foot)
    foot_vel: jax.Array         # (2, 3)
    foot_acc: jax.Array         # (2, 3)
    foot_yaw: jax.Array         # (2,)
    posture: jax.Array          # (12,) leg joint targets, LEG_JOINTS order (left, right)

    @staticmethod
    def standing(info: RobotInfo, base_height: float, heading: float = 0.0,
                 foot_pos: Optional[jax.Array] = None) -> "TSIDRefs":
        q = np.asarray(info.key_crouch)
        return TSIDRefs(
            heading=jnp.asarray(heading, jnp.float32),
            base_pos=jnp.array([0.0, 0.0, base_height], jnp.float32),
            base_vel=jnp.zeros(3), base_acc=jnp.zeros(3),
            foot_pos=jnp.zeros((2, 3)) if foot_pos is None else jnp.asarray(foot_pos, jnp.float32),
            foot_vel=jnp.zeros((2, 3)), foot_acc=jnp.zeros((2, 3)),
            foot_yaw=jnp.full((2,), heading, jnp.float32),
            posture=jnp.asarray(q[np.array(info.leg_qpos_adr)], jnp.float32))


@dataclasses.dataclass(frozen=True)
class TSIDModel:
    """Host-side constants of the TSID (hashable tuples: close over it or pass it as static)."""
    info: RobotInfo
    nbody: int
    dof_bodyid: tuple[int, ...]
    quat_dofs: tuple[int, ...]                 # free/ball rotational dofs (cdof_dot fix-up)
    body_dof_mask: tuple[tuple[bool, ...], ...]  # (nbody, nv): dof j moves body b
    root_body: int                             # subtree whose com the cdof are about (pelvis)
    # Per connect: (body, 2 unit vectors in that body's frame) spanning the plane of a planar
    # loop (all hinges parallel: the connect rows have rank 2, N is zero along the hinge axis),
    # or None for a spatial loop (3 rows). See `make_tsid_model` and `kinematics`.
    loop_planes: tuple = ()

    @property
    def nv(self) -> int:
        return self.info.nv

    @property
    def n_points(self) -> int:
        return sum(len(s) for s in self.info.contact_sites)

    @property
    def n_lambda(self) -> int:
        """Loop-closure rows = loop forces: 2 per planar connect, 3 per spatial one."""
        return sum(3 if lp is None else 2 for lp in self.loop_planes) if self.loop_planes else 3 * self.info.n_connect

    def force_points(self, cfg: "TSIDConfig") -> int:
        """Contact points whose forces are QP variables: both feet's, or the stance foot's."""
        return len(self.info.contact_sites[0]) if cfg.single_stance else self.n_points

    def n_vars(self, cfg: "TSIDConfig") -> int:
        """QP variables n under cfg: [qdd, forces of force_points(cfg), loop forces]."""
        return self.nv + 3 * self.force_points(cfg) + self.n_lambda

    def rows(self, cfg: "TSIDConfig") -> int:
        """QP rows m under cfg (the stance-contact rows only with contact_mode='hard': 6 per foot
        carried, 12 for both feet, or 6 with single_stance)."""
        i = self.info
        hard = (6 if cfg.single_stance else 12) if cfg.contact_mode == "hard" else 0
        per_point = 5 if cfg.normal_rows else 4
        return len(i.unactuated_dofs) + hard + self.n_lambda + per_point * self.force_points(cfg) + i.nu

    def eq_rows(self, cfg: "TSIDConfig") -> int:
        """How many of the QP's leading rows are equalities of full row rank at every state, the
        most QPSettings.eq_rows may keep exactly (build_qp's row order): the unactuated dynamics
        rows, then with contact_mode='hard' the stance rows, then the loop closure. Both feet's hard
        stance rows are zero on a swing foot (dependent), so there only the dynamics rows count."""
        ua = len(self.info.unactuated_dofs)
        if cfg.contact_mode == "hard" and not cfg.single_stance:
            return ua
        return ua + (6 if cfg.contact_mode == "hard" else 0) + self.n_lambda


def make_tsid_model(m: mujoco.MjModel, info: Optional[RobotInfo] = None) -> TSIDModel:
    info = robot_info(m) if info is None else info
    nb, nv = m.nbody, m.nv
    mask = np.zeros((nb, nv), bool)
    for b in range(nb):
        a = b
        while a > 0:
            mask[b, m.body_dofadr[a]:m.body_dofadr[a] + m.body_dofnum[a]] = True
            a = m.body_parentid[a]
    quat = []
    for j in range(m.njnt):
        adr = m.jnt_dofadr[j]
        if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE:
            quat += [adr + 3, adr + 4, adr + 5]
        elif m.jnt_type[j] == mujoco.mjtJoint.mjJNT_BALL:
            quat += [adr, adr + 1, adr + 2]
    roots = {int(m.body_rootid[b]) for b in range(1, nb)}
    if len(roots) != 1:
        raise ValueError("expected one kinematic tree (the robot)")
    return TSIDModel(info=info, nbody=nb, dof_bodyid=tuple(int(x) for x in m.dof_bodyid),
                     quat_dofs=tuple(int(x) for x in quat),
                     body_dof_mask=tuple(tuple(bool(x) for x in row) for row in mask),
                     root_body=roots.pop(), loop_planes=_loop_planes(m, info, mask))


def _loop_planes(m: mujoco.MjModel, info: RobotInfo, mask: np.ndarray) -> tuple:
    """For each connect: is the loop planar (every hinge that moves exactly one side of the loop
    is parallel)? Then its 3 world-frame rows N = J1 - J2 have rank 2 at every configuration
    (zero along the hinge axis), and the TSID keeps the 2 rows in the plane normal to the axis:
    a constant full-rank row count, so the equality block stays consistent in float32 (3 rows of
    rank 2 make it numerically infeasible: OSQP at 1e-9 reported 'primal infeasible') and the
    basis moves continuously with the body (the warm start's duals stay valid).
    Returns per connect (body id, ((3,), (3,)) in-plane unit vectors in that body's frame) or None.
    """
    out = []
    d = mujoco.MjData(m)
    d.qpos[:] = info.key_crouch
    mujoco.mj_forward(m, d)
    for e in range(info.n_connect):
        b1, b2 = info.eq_body1[e], info.eq_body2[e]
        loop_dofs = np.nonzero(mask[b1] != mask[b2])[0]
        axes, bodies = [], []
        ok = True
        for dof in loop_dofs:
            j = int(m.dof_jntid[dof])
            if m.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE:
                ok = False
                break
            axes.append(d.xaxis[j].copy())
            bodies.append(int(m.jnt_bodyid[j]))
        if ok and axes and all(abs(abs(a @ axes[0]) - 1.0) < 1e-9 for a in axes):
            body = int(m.body_parentid[bodies[0]])   # the hinge's parent: no in-plane rotation
            R = d.xmat[body].reshape(3, 3)
            a_loc = R.T @ axes[0]
            # two unit vectors orthogonal to the hinge axis, in the body frame
            t = np.eye(3)[int(np.argmin(np.abs(a_loc)))]
            e1 = np.cross(a_loc, t)
            e1 /= np.linalg.norm(e1)
            e2 = np.cross(a_loc, e1)
            out.append((body, (tuple(float(x) for x in e1), tuple(float(x) for x in e2))))
        else:
            out.append(None)
    return tuple(out)


# --------------------------------------------------------------------------------------------
# kinematics from MJX data (after fwd_position + fwd_velocity of the current state)
# --------------------------------------------------------------------------------------------

class Kin(NamedTuple):
    """Task-space quantities at the current state (world frame)."""
    com: jax.Array            # (3,)
    base_pos: jax.Array       # (3,)
    base_quat: jax.Array      # (4,)
    base_vel: jax.Array       # (6,) [angular, linear] of the pelvis origin
    J_base: jax.Array         # (6, nv) [rot; pos]
    dJ_base: jax.Array        # (6,) Jdot qd
    foot_pos: jax.Array       # (2, 3) sole centres
    foot_quat: jax.Array      # (2, 4)
    foot_vel: jax.Array       # (2, 6) [angular, linear at the sole centre]
    J_foot: jax.Array         # (2, 6, nv)
    dJ_foot: jax.Array        # (2, 6)
    point_pos: jax.Array      # (P, 3) contact points
    J_point: jax.Array        # (P, 3, nv)
    foot_rot: jax.Array       # (2, 3, 3) foot frames (columns: x, y, z axes in world)
    N: jax.Array              # (3 n_connect, nv) loop-closure Jacobian J1 - J2 (world frame)
    dN: jax.Array             # (n_lambda,) Ndot qd in the loop-row basis (see kinematics)
    loop_err: jax.Array       # (n_lambda,) p1 - p2 in the loop-row basis
    loop_proj: jax.Array      # (n_connect, 3, 3) projector onto range(N) of each connect
    N_rows: jax.Array         # (n_lambda, nv) the QP's loop-closure rows: B N (B = in-plane basis)
    lam_map: jax.Array        # (3 n_connect, n_lambda) block-diag B^T: loop forces -> world connect forces
    qpos: jax.Array
    qvel: jax.Array


def _cdof_dot(tm: TSIDModel, d: mjx.Data) -> jax.Array:
    """cdof_dot with MJX's fix-up for quaternion dofs (as in mjx support.jac_dot)."""
    cdd = d.cdof_dot
    if tm.quat_dofs:
        qd = np.array(tm.quat_dofs)
        bid = np.array(tm.dof_bodyid)[qd]
        fix = jax.vmap(mjx_motion_cross)(d.cvel[bid], d.cdof[qd])
        cdd = cdd.at[qd].set(fix)
    return cdd


def mjx_motion_cross(u, v):
    ang = jnp.cross(u[:3], v[:3])
    vel = jnp.cross(u[3:], v[:3]) + jnp.cross(u[:3], v[3:])
    return jnp.concatenate((ang, vel))


class _BodyTerms(NamedTuple):
    mask: jax.Array      # (nv,) float
    cvel: jax.Array      # (6,)
    abias: jax.Array     # (6,) sum_j qd_j cdof_dot_j over the body's dofs (com-based)


def _body_terms(tm: TSIDModel, d: mjx.Data, cdd_qd: jax.Array, body: int) -> _BodyTerms:
    mask = jnp.asarray(np.array(tm.body_dof_mask[body], np.float32))
    return _BodyTerms(mask, d.cvel[body], _mm(mask, cdd_qd))


def _point_terms(d: mjx.Data, bt: _BodyTerms, com: jax.Array, point: jax.Array):
    """Position Jacobian (3, nv), velocity (3,) and Jdot qd (3,) of a world point fixed to a body."""
    off = point - com
    jac = (d.cdof[:, 3:] + jnp.cross(d.cdof[:, :3], off)) * bt.mask[:, None]
    w, v0 = bt.cvel[:3], bt.cvel[3:]
    vel = v0 + jnp.cross(w, off)
    dj = bt.abias[3:] + jnp.cross(bt.abias[:3], off) + jnp.cross(w, vel)
    return jac.T, vel, dj


def kinematics(tm: TSIDModel, d: mjx.Data) -> Kin:
    """Jacobians and Jdot qd from MJX's cdof / cvel / cdof_dot (exact; no finite differences).

    Jdot qd of a point is its acceleration at qdd = 0: a_bias + alpha_bias x r + w x v_p, where
    the bias spatial acceleration sum_j qd_j cdof_dot_j is accumulated over the body's dofs.
    Checked against MuJoCo C mj_jacDot and against jax.jvp of the kinematics in tests/test_tsid.py.
    """
    info = tm.info
    com = d.subtree_com[tm.root_body]
    cdd_qd = _cdof_dot(tm, d) * d.qvel[:, None]          # (nv, 6)

    def body_6d(body, point):
        bt = _body_terms(tm, d, cdd_qd, body)
        jp, vp, djp = _point_terms(d, bt, com, point)
        jr = (d.cdof[:, :3] * bt.mask[:, None]).T
        return (jnp.concatenate([jr, jp]), jnp.concatenate([bt.cvel[:3], vp]),
                jnp.concatenate([bt.abias[:3], djp]), bt)

    pb = info.pelvis_body
    J_base, v_base, dJ_base, _ = body_6d(pb, d.xpos[pb])
    Jf, vf, djf, fbt, fpos = [], [], [], [], []
    for k in range(2):
        p = d.site_xpos[info.foot_sites[k]]
        a, b, c, bt = body_6d(info.foot_bodies[k], p)
        Jf.append(a), vf.append(b), djf.append(c), fbt.append(bt), fpos.append(p)
    Jp, pp = [], []
    for k in range(2):
        for s in info.contact_sites[k]:
            p = d.site_xpos[s]
            jac, _, _ = _point_terms(d, fbt[k], com, p)
            Jp.append(jac), pp.append(p)
    N, Nr, dN, err, basis, bases = [], [], [], [], [], []
    for e in range(info.n_connect):
        b1, b2 = info.eq_body1[e], info.eq_body2[e]
        p1 = d.xpos[b1] + _mm(d.xmat[b1], jnp.array(info.eq_anchor1[e]))
        p2 = d.xpos[b2] + _mm(d.xmat[b2], jnp.array(info.eq_anchor2[e]))
        j1, _, dj1 = _point_terms(d, _body_terms(tm, d, cdd_qd, b1), com, p1)
        j2, _, dj2 = _point_terms(d, _body_terms(tm, d, cdd_qd, b2), com, p2)
        Ne, dNe, ee = j1 - j2, dj1 - dj2, p1 - p2
        lp = tm.loop_planes[e] if tm.loop_planes else None
        if lp is None:
            B = jnp.eye(3)
        else:
            # planar loop: the 2 in-plane directions, fixed to the hinge's body (see _loop_planes)
            B = _mm(d.xmat[lp[0]], jnp.array(lp[1]).T).T               # (2, 3) world frame
        N.append(Ne), Nr.append(_mm(B, Ne)), dN.append(_mm(B, dNe)), err.append(_mm(B, ee))
        basis.append(_mm(B.T, B)), bases.append(B)
    nv = tm.nv
    fb = np.array(info.foot_bodies)
    return Kin(
        com=com, base_pos=d.xpos[pb], base_quat=d.xquat[pb], base_vel=v_base, J_base=J_base, dJ_base=dJ_base,
        foot_pos=jnp.stack(fpos), foot_quat=d.xquat[fb], foot_vel=jnp.stack(vf), J_foot=jnp.stack(Jf),
        dJ_foot=jnp.stack(djf), point_pos=jnp.stack(pp), J_point=jnp.stack(Jp), foot_rot=d.xmat[fb],
        N=jnp.concatenate(N) if N else jnp.zeros((0, nv)),
        dN=jnp.concatenate(dN) if dN else jnp.zeros((0,)),
        loop_err=jnp.concatenate(err) if err else jnp.zeros((0,)),
        loop_proj=jnp.stack(basis) if basis else jnp.zeros((0, 3, 3)),
        N_rows=jnp.concatenate(Nr) if Nr else jnp.zeros((0, nv)),
        lam_map=(jax.scipy.linalg.block_diag(*[b.T for b in bases]) if bases else jnp.zeros((0, 0))),
        qpos=d.qpos, qvel=d.qvel)


def point_bias_acc_autodiff(mx: mjx.Model, d: mjx.Data, body: int, local_point: jax.Array,
                            tm: "TSIDModel") -> jax.Array:
    """Jdot qd of a body-fixed point by forward-mode autodiff of the kinematics (reference route).

    v(q) = J(q) qd is the point velocity at configuration q with the velocity qd held fixed;
    Jdot qd = d/de v(q (+) e qd) at e = 0 (q (+) e qd integrates the free joint on SE(3) and the
    hinges linearly). Recomputes kinematics, so `kinematics()` (MJX's cdof_dot route) is what the
    controller uses; tests check the two agree. Needs one free joint at qpos[0:7] + hinges.
    """
    qd = d.qvel
    mask = jnp.asarray(np.array(tm.body_dof_mask[body], np.float32))

    def integrate(eps):
        q = d.qpos
        w = qd[3:6] * eps
        ang = jnp.sqrt(jnp.sum(w * w) + 1e-30)
        dq = jnp.concatenate([jnp.cos(ang / 2)[None], jnp.sin(ang / 2) * w / ang])
        quat = _quat_mul(q[3:7], dq)
        return jnp.concatenate([q[:3] + eps * qd[:3], quat, q[7:] + eps * qd[6:]])

    def vel(eps):
        dd = d.replace(qpos=integrate(eps))
        dd = mjx.kinematics(mx, dd)
        dd = mjx.com_pos(mx, dd)
        p = dd.xpos[body] + _mm(dd.xmat[body], local_point)
        off = p - dd.subtree_com[tm.root_body]
        jac = (dd.cdof[:, 3:] + jnp.cross(dd.cdof[:, :3], off)) * mask[:, None]
        return _mm(jac.T, qd)

    return jax.jvp(vel, (jnp.zeros(()),), (jnp.ones(()),))[1]


# --------------------------------------------------------------------------------------------
# the QP (OSQP form: min 1/2 x'Px + q'x  s.t.  l <= Ax <= u)
# --------------------------------------------------------------------------------------------

class QPData(NamedTuple):
    P: jax.Array   # (n, n)
    q: jax.Array   # (n,)
    A: jax.Array   # (m, n)
    l: jax.Array   # (m,)
    u: jax.Array   # (m,)


class QPAux(NamedTuple):
    """What is needed to turn a QP solution into torques and diagnostics."""
    tau_map: jax.Array     # (nu, n): tau = tau_map x + tau_bias
    tau_bias: jax.Array    # (nu,)
    dyn: jax.Array         # (nv, n): M qdd - Jc^T f - N^T lam as a map of x (physical units)
    h: jax.Array           # (nv,) qfrc_bias - qfrc_passive
    f_ref: jax.Array       # (P, 3) N, all contact points (zero on a swing foot)
    a_task: jax.Array      # (n_task,) desired task accelerations A_i
    kin: Kin
    stance: jax.Array      # (2,) the stance mask the QP was built for (unpack's scatter, single_stance)


def _quat_mul(u, v):
    w0, x0, y0, z0 = u
    w1, x1, y1, z1 = v
    return jnp.array([w0 * w1 - x0 * x1 - y0 * y1 - z0 * z1, w0 * x1 + x0 * w1 + y0 * z1 - z0 * y1,
                      w0 * y1 - x0 * z1 + y0 * w1 + z0 * x1, w0 * z1 + x0 * y1 - y0 * x1 + z0 * w1])


def rotation_error(q_meas: jax.Array, q_des: jax.Array) -> jax.Array:
    """World-frame axis-angle e with R_des = exp([e]x) R_meas, i.e. R_m log(R_m^T R_des) (eq. (8))."""
    conj = q_meas * jnp.array([1.0, -1.0, -1.0, -1.0])
    qe = _quat_mul(q_des, conj)
    qe = jnp.where(qe[0] < 0, -qe, qe)
    v = qe[1:]
    s = jnp.sqrt(jnp.sum(v * v) + 1e-30)
    k = jnp.where(s > 1e-7, 2.0 * jnp.arctan2(s, qe[0]) / s, 2.0 / jnp.maximum(qe[0], 1e-7))
    return k * v


def yaw_quat(yaw: jax.Array) -> jax.Array:
    return jnp.array([jnp.cos(yaw / 2), 0.0, 0.0, jnp.sin(yaw / 2)])


def mass_matrix(mx: mjx.Model, d: mjx.Data) -> jax.Array:
    """Dense M (with armature) from the current forward pass."""
    return mjx.full_m(mx, d)


def build_qp(tm: TSIDModel, cfg: TSIDConfig, mx: mjx.Model, d: mjx.Data, refs: TSIDRefs,
             stance: jax.Array) -> tuple[QPData, QPAux]:
    """Assemble the TSID QP from MJX data of the current state (after fwd_position/fwd_velocity).

    stance: (2,) float in {0, 1}, (left, right); one-hot with cfg.single_stance. Shapes: see
    TSIDModel.n_vars / rows.
    """
    info = tm.info
    nv, P_pts, nl = tm.nv, tm.force_points(cfg), tm.n_lambda
    nf = 3 * P_pts
    n = nv + nf + nl
    sf = cfg.force_scale
    stance = jnp.asarray(stance, jnp.float32)
    single = cfg.single_stance
    if single and len(info.contact_sites[0]) != len(info.contact_sites[1]):
        raise ValueError(f"TSIDConfig.single_stance needs as many contact points on each foot, got "
                         f"{len(info.contact_sites[0])} and {len(info.contact_sites[1])}")

    def on_stance(a):
        """The stance foot's entry of a per-foot array (2, ...) (exact for a one-hot stance)."""
        return stance[0] * a[0] + stance[1] * a[1]
    kin = kinematics(tm, d)
    M = mass_matrix(mx, d)
    h = d.qfrc_bias - d.qfrc_passive
    qd = d.qvel

    # ---- tasks: desired accelerations, eq. (8) ----
    e_base = rotation_error(kin.base_quat, yaw_quat(refs.heading))
    a_base_ang = cfg.kp_base_ori * e_base + cfg.kd_base_ori * (0.0 - kin.base_vel[:3])
    kp_b, kd_b = jnp.array(cfg.kp_base_pos), jnp.array(cfg.kd_base_vel)
    a_base_lin = refs.base_acc + kp_b * (refs.base_pos - kin.base_pos) + kd_b * (refs.base_vel - kin.base_vel[3:])
    a_foot_lin = refs.foot_acc + cfg.kp_swing * (refs.foot_pos - kin.foot_pos) + cfg.kd_swing * (refs.foot_vel - kin.foot_vel[:, 3:])
    e_foot = jax.vmap(rotation_error)(kin.foot_quat, jax.vmap(yaw_quat)(refs.foot_yaw))
    a_foot_ang = cfg.kp_foot_ori * e_foot - cfg.kd_foot_ori * kin.foot_vel[:, :3]
    lq = kin.qpos[np.array(info.leg_qpos_adr)]
    lqd = qd[np.array(info.leg_dofs)]
    a_post = cfg.kp_posture * (refs.posture - lq) - cfg.kd_posture * lqd
    J_post = jnp.eye(nv)[np.array(info.leg_dofs)]

    swing = 1.0 - stance
    J_task = jnp.concatenate([kin.J_base[:3], kin.J_base[3:], kin.J_foot[0, 3:], kin.J_foot[1, 3:],
                              kin.J_foot[0, :3], kin.J_foot[1, :3], J_post])
    dJ_task = jnp.concatenate([kin.dJ_base[:3], kin.dJ_base[3:], kin.dJ_foot[0, 3:], kin.dJ_foot[1, 3:],
                               kin.dJ_foot[0, :3], kin.dJ_foot[1, :3], jnp.zeros(lq.shape)])
    a_task = jnp.concatenate([a_base_ang, a_base_lin, a_foot_lin[0], a_foot_lin[1],
                              a_foot_ang[0], a_foot_ang[1], a_post])
    w_task = jnp.concatenate([
        jnp.full(3, cfg.w_base_ori), jnp.array(cfg.w_base_lin),
        jnp.full(3, cfg.w_swing) * swing[0], jnp.full(3, cfg.w_swing) * swing[1],
        jnp.full(3, cfg.w_foot_ori) * swing[0], jnp.full(3, cfg.w_foot_ori) * swing[1],
        jnp.full(lq.shape, cfg.w_posture)])
    b_task = a_task - dJ_task
    JtW = J_task.T * w_task[None, :]
    P_qq = _mm(JtW, J_task) + cfg.w_qdd_reg * jnp.eye(nv)
    q_q = -_mm(JtW, b_task)

    # ---- the contact points with force variables: both feet's, or the stance foot's ----
    ppf = len(info.contact_sites[0])
    if single:
        pt_stance = jnp.ones(P_pts)
        pt_pos = on_stance(kin.point_pos.reshape(2, ppf, 3))
        J_pts = on_stance(kin.J_point.reshape(2, ppf, 3, nv))
        R = jnp.broadcast_to(on_stance(kin.foot_rot), (P_pts, 3, 3))
    else:
        pt_stance = jnp.repeat(stance, ppf)                                           # (P,)
        pt_pos, J_pts = kin.point_pos, kin.J_point
        R = jnp.repeat(kin.foot_rot, ppf, axis=0)                                     # (P, 3, 3)

    # ---- force reference from centroidal dynamics (Wensing 2016 style, see module doc) ----
    g = jnp.array(info.gravity)
    F = info.mass * (a_base_lin - g)
    F = F.at[2].set(jnp.maximum(F[2], 0.0))
    W = jnp.concatenate([F, jnp.zeros(3)])
    r = pt_pos - kin.com
    skew = jax.vmap(lambda v: jnp.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]]))(r)
    G = jnp.concatenate([jnp.tile(jnp.eye(3), (1, P_pts)), jnp.concatenate(list(skew), axis=1)], axis=0)
    G = G * jnp.repeat(pt_stance, 3)[None, :]
    f_ref = _mm(G.T, jnp.linalg.solve(_mm(G, G.T) + cfg.force_ref_eps * jnp.eye(6), W)).reshape(P_pts, 3)

    P = jnp.zeros((n, n))
    P = P.at[:nv, :nv].set(P_qq)
    P = P.at[nv:nv + nf, nv:nv + nf].set(cfg.r_force * sf**2 * jnp.eye(nf))
    if nl:
        P = P.at[nv + nf:, nv + nf:].set(cfg.r_lambda * sf**2 * jnp.eye(nl))
    q = jnp.concatenate([q_q, -cfg.r_force * sf * f_ref.reshape(-1), jnp.zeros(nl)])

    # ---- constraints ----
    Jc = J_pts.reshape(nf, nv)
    # (nv, n): tau-like map M qdd - Jc^T f - N^T lam in physical units (N, Nm) ...
    dyn = jnp.concatenate([M, -sf * Jc.T, -sf * kin.N_rows.T], axis=1)
    # ... and its rows in the QP in units of force_scale (see TSIDConfig.force_scale)
    dyn_s, h_s = dyn / sf, h / sf
    ua = np.array(info.unactuated_dofs)
    act = np.array(info.actuator_dofs)
    rows_A, rows_l, rows_u = [], [], []
    # unactuated dynamics rows: (M qdd + h - Jc^T f - N^T lam)_u = 0
    rows_A.append(dyn_s[ua]); rows_l.append(-h_s[ua]); rows_u.append(-h_s[ua])
    # stance foot: J_foot qdd + Jdot_foot qd = -kd_contact v_foot (zero rows on a swing foot)
    if single:
        Jf = on_stance(kin.J_foot)
        bf = on_stance(-kin.dJ_foot - cfg.kd_contact * kin.foot_vel)
    else:
        Jf = jnp.concatenate([kin.J_foot[0], kin.J_foot[1]]) * jnp.repeat(stance, 6)[:, None]
        bf = (-jnp.concatenate([kin.dJ_foot[0], kin.dJ_foot[1]])
              - cfg.kd_contact * jnp.concatenate([kin.foot_vel[0], kin.foot_vel[1]])) * jnp.repeat(stance, 6)
    if cfg.contact_mode == "hard":
        rows_A.append(jnp.concatenate([Jf, jnp.zeros((Jf.shape[0], nf + nl))], axis=1)); rows_l.append(bf); rows_u.append(bf)
    else:   # w_c ||Jf qdd - bf||^2 in the cost (zero rows of a swing foot add nothing)
        P = P.at[:nv, :nv].add(cfg.w_contact * _mm(Jf.T, Jf))
        q = q.at[:nv].add(-cfg.w_contact * _mm(Jf.T, bf))
    # loop closure (Baumgarte-stabilised): N qdd = -Ndot qd - kp err - kd N qd
    if nl:
        bl = -kin.dN - cfg.kp_loop * kin.loop_err - cfg.kd_loop * _mm(kin.N_rows, qd)
        rows_A.append(jnp.concatenate([kin.N_rows, jnp.zeros((nl, nf + nl))], axis=1)); rows_l.append(bl); rows_u.append(bl)
    # friction pyramid in the foot frame (x_f in scaled units): (+-t - mu n) . f <= 0
    tx, ty, nz = R[:, :, 0], R[:, :, 1], R[:, :, 2]
    mu = cfg.mu
    fr = jnp.stack([tx - mu * nz, -tx - mu * nz, ty - mu * nz, -ty - mu * nz], axis=1)   # (P, 4, 3)
    eyeP = jnp.eye(P_pts)
    blockdiag = lambda blk: jnp.einsum("pkc,pq->pkqc", blk, eyeP).reshape(P_pts * blk.shape[1], nf)
    Afr = blockdiag(fr)
    rows_A.append(jnp.concatenate([jnp.zeros((4 * P_pts, nv)), Afr, jnp.zeros((4 * P_pts, nl))], axis=1))
    if cfg.normal_rows:
        rows_l.append(jnp.full(4 * P_pts, -jnp.inf)); rows_u.append(jnp.zeros(4 * P_pts))
        # normal force bounds (zero on a swing foot)
        An = blockdiag(nz[:, None, :])
        rows_A.append(jnp.concatenate([jnp.zeros((P_pts, nv)), An, jnp.zeros((P_pts, nl))], axis=1))
        rows_l.append(pt_stance * cfg.f_min / sf); rows_u.append(pt_stance * cfg.f_max / sf)
    else:
        # swing points: the four sides at equality 0 force f = 0 (TSIDConfig.normal_rows)
        rows_l.append(jnp.where(jnp.repeat(pt_stance, 4) > 0, -jnp.inf, 0.0)); rows_u.append(jnp.zeros(4 * P_pts))
    # torque limits: tau = (M qdd + h - Jc^T f - N^T lam)_act
    tmax = jnp.array(info.torque_limits)
    rows_A.append(dyn_s[act]); rows_l.append((-tmax - h[act]) / sf); rows_u.append((tmax - h[act]) / sf)

    A = jnp.concatenate(rows_A)
    l = jnp.concatenate(rows_l)
    u = jnp.concatenate(rows_u)
    if single:   # report all points, as the both-feet form does (zero on the swing foot)
        f_ref = _both_feet(f_ref, stance)
    aux = QPAux(tau_map=dyn[act], tau_bias=h[act], dyn=dyn, h=h, f_ref=f_ref, a_task=a_task, kin=kin,
                stance=stance)
    return QPData(P, q, A, l, u), aux


@struct.dataclass
class TSIDOutput:
    """Per-step result (one env)."""
    tau: jax.Array        # (nu,) motor torques (clipped to the limits) -> data.ctrl
    qdd: jax.Array        # (nv,)
    f: jax.Array          # (P, 3) contact point forces, N, world frame
    lam: jax.Array        # (3 n_connect,) world-frame connect forces (N^T lambda with N = J1 - J2);
                          # the component along a planar loop's hinge axis is arbitrary (R_lambda -> 0)
    f_ref: jax.Array      # (P, 3)
    prim_res: jax.Array   # () solver's ||Ax - z||_inf (QP units: forces / torques in force_scale)
    dual_res: jax.Array   # () solver's ||Px + q + A'y||_inf
    viol: jax.Array       # () max violation of l <= Ax <= u by the returned x (QP units)
    dyn_res: jax.Array    # () max |floating-base / passive dynamics residual| of x, N or Nm


def _both_feet(f, stance):
    """Forces (P/2, 3) of the stance foot's points -> (P, 3) of both feet's (zero on the swing one)."""
    return (stance[:, None, None] * f[None]).reshape(-1, 3)


def unpack(tm: TSIDModel, cfg: TSIDConfig, x: jax.Array, aux: Optional[QPAux] = None):
    """(qdd, f (P, 3), lam): f for all contact points (with cfg.single_stance, the swing foot's are
    zero; `aux` is then needed for the stance). lam: the QP's loop forces (n_lambda,), or, with
    `aux`, the world-frame connect forces (3 n_connect,) such that N^T lam (N = MuJoCo's 3 connect
    rows) is their torque."""
    P = tm.force_points(cfg)
    nv, nf = tm.nv, 3 * P
    lam = cfg.force_scale * x[nv + nf:]
    if aux is not None and tm.n_lambda:
        lam = _mm(aux.kin.lam_map, lam)
    f = cfg.force_scale * x[nv:nv + nf].reshape(P, 3)
    if cfg.single_stance:
        if aux is None:
            raise ValueError("unpack with TSIDConfig.single_stance needs aux (the stance)")
        f = _both_feet(f, aux.stance)
    return x[:nv], f, lam


def torques(aux: QPAux, x: jax.Array) -> jax.Array:
    return _mm(aux.tau_map, x) + aux.tau_bias


def residuals(qp: QPData, x: jax.Array, y: jax.Array):
    """OSQP-style residuals: primal max|Ax - proj(Ax)|, dual max|Px + q + A'y|."""
    ax = _mm(qp.A, x)
    prim = jnp.max(jnp.abs(ax - jnp.clip(ax, qp.l, qp.u)))
    dual = jnp.max(jnp.abs(_mm(qp.P, x) + qp.q + _mm(qp.A.T, y)))
    return prim, dual


def _default_solve():
    from mjx_loco.qp import solve  # helper Q's batched ADMM
    return solve


def controller_qp_settings(iters: int = 50, **kw):
    """mjx_loco.qp settings for the 1 kHz loop: warm-started from the previous millisecond, a
    fixed small ADMM budget, no rho re-estimation and no polishing (an (n+m)^2 LU per QP).

    Why 50 iterations: in closed loop on flat ground (4 envs, 3 s, hard contact rows) the mean
    primal residual was 3.3e-3 at 25 and 1.1e-3 at 50; on a recorded 300-QP walking chain, 25 -> 50
    halves the error against OSQP. The warm solve is dominated by its per-QP setup (scaling,
    factorisation, S = A K^-1 A^T), so the extra iterations cost less than their share suggests:
    on an H200 (session 7, closed-chain QPs, 16384) 1 iteration ran at 1.38M QPs/s and 50 at 1.00M,
    so the setup is 72 % of the solve (BENCHMARKS.md). ρ stays at TSIDConfig.qp_rho = 0.01: ρ = 1e-3
    looked better on the recorded chain but gave residual spikes up to 7, and falls, in closed loop.

    The setup is made cheaper in two ways (both measured on an H100 in session 8, BENCHMARKS.md):
    - Equilibration: one Ruiz step from the last ms's scaling (`scaling=1, warm_scaling=True`)
      instead of OSQP's 10 from the identity; ten took 230 ns of the 931 ns per QP. With the
      normal-force rows (session 6) it lifted the flat walk's residual from 7.6e-4 to 1.23e-3;
      without them (the default since session 7) the flat walk of the full preset gave 5.7e-4 with
      it alone and 4.8e-4 with the blocked inverse too (99.7 % success). It lags for a few ms
      after each touchdown, when P jumps, and more solves fail OSQP's eps test on the dual
      residual: 4.5 % of ms with it alone, 11 % with the blocked inverse too, against 1.1 % with
      the blocked inverse and 10 steps.
    - `triangular="auto"`: on a GPU, L⁻¹ by the blocked Cholesky fused with the blocked inverse
      (QPSettings.triangular="blocked_chol", session 9; session 8 had the blocked inverse).
    Together: the open-chain env at 4096 went from 0.447 to 0.505 of bare physics, the QP from 101
    to 76 ms per policy step (session 8, both-feet QP).
    - `loop="auto"` (session 9): on a GPU the 50 iterations run as one Pallas kernel per QP
      (QPSettings.loop, qp/fused.py loop_call), 174.7 against 340 ns per QP on an H100.
    - `p_symmetric=True` (session 28): build_qp's P is symmetric by construction, so the solve
      skips (P + Pᵀ)/2. With session 28's other cuts to the warm path (b and x̃ inside the loop
      kernel, P's Ruiz norms along rows, σ added in chol_inv_blocked's leaves) the solve's kernels
      went from 3.90 to 3.56 ms per 16384 QPs on an H100, and bench.qp's controller row from 4.02M
      to 4.29M QPs/s streamed (BENCHMARKS.md, "Where the controller's warm solve spends its device
      time").
    - `scale="auto", residuals="auto"` (session 29): on a GPU the sanitising with the Ruiz step, and
      the residuals with the infeasibility test's product, run as one Pallas kernel per QP each
      (qp/fused.py scale_call, residual_call), one pass over P and A apiece instead of XLA's ~12
      kernels. On an H100 the warm solve's kernels went from 3.54 to 3.07 ms per 16384 QPs
      (BENCHMARKS.md, "The sanitising, the Ruiz step and the residuals as kernels per QP").
      Since session 32 the scale kernel writes Ā with zero rows up to the loop kernel's tile
      height when both kernels run, so L⁻¹Āᵀ and S reach the loop kernel without pad passes:
      3.087 -> 3.006 ms per 16384 QPs on an H100 (BENCHMARKS.md, session 32).
    - `factor_products="reduce"` (session 32): chol_inv_blocked's products as XLA's multiply + sum
      fusions instead of batched cuBLAS gemms: 3.03 -> 2.84 ms per 16384 QPs on an H100, three
      alternations on one machine (BENCHMARKS.md, session 32). No effect off the GPU, where
      triangular="auto" is trsm.
    - `factor_top="auto"` (session 33): on a GPU the top level of blocked_chol's recursion runs as
      two Pallas kernels per QP (qp/fused.py chol_top_schur, chol_top_assemble), with the
      finiteness check, the fallback and L⁻¹ padded for the loop kernel in the second; and the
      scale kernel writes diag(ρ)Ā for K's gemm (with the scale and loop kernels, whatever
      factor_top). On an H100, 16384 QPs: 2.82 -> 2.42 ms streamed (experiments/warm_gap.py,
      alternated), bench.qp's controller row 5.57M -> 6.45M QPs/s in one call; the closed-chain env
      at 4096 envs 0.750 -> 0.758 of bare physics with the same closed-loop residuals
      (BENCHMARKS.md, session 33).
    With TSIDConfig.single_stance (the env's default since session 9), on an H100 at 4096 envs:
    open chain 0.637 of bare physics with XLA's loop and the blocked inverse, 0.669-0.671 with the
    loop kernel and blocked_chol; closed chain 0.719 with them; 1024 flat closed-chain envs walk
    99.8 % at 0.526 m/s with a mean residual of 3.1e-4 (BENCHMARKS.md, docs/RESULTS.md).
    - `pallas_warps=2, matvec="symmetric"` (session 10): the loop kernel with 2 Triton warps per
      program instead of 16, its iterations in S w / Sᵀ w pairs and L⁻¹Aᵀ, L⁻¹ loaded only at the
      proximal refreshes (qp/fused.py _loop_kernel; in row chunks since session 22: on an H100
      in session 27, 2.84M against 2.62M QPs/s in one bench.qp call, whose old-kernel figure was
      below session 10's). On an H100, 16384 closed-chain single-stance QPs: 3.36M QPs/s against 2.57M
      (bench.qp, one run, warps 1-16 with and without the pairs); the closed-chain env at 1024 /
      4096 / 8192 envs 0.800 / 0.757 / 0.708 of bare physics against 0.776 / 0.691 / 0.677
      (a second run: 4096 0.726, 8192 0.721). On the CPU neither changes
      anything (XLA's loop, where "symmetric" is einsum).
    - `pallas_warps=1` (session 35; it was 2 since session 10): the loop kernel as one warp per
      program. ptxas (experiments/triton_offline.py --kernels fused_loop) gives it 193 registers
      and no spills, and its loop body has 2 barriers against 6 at 2 warps. On an H100, 16384 QPs,
      alternated in one process: 2.341 -> 2.225 ms streamed, the loop kernel 687 -> 561 µs in the
      trace. bench.qp's controller row went to 6.69M QPs/s streamed, with the same accuracy. The
      closed-chain env at 4096 envs went from 0.763 to 0.769 of bare physics (one run each, one
      machine), with the same closed-loop residuals (BENCHMARKS.md, session 35). Session 10's sweep
      had found 2 best, but that was on a loop kernel that later sessions rewrote.
    - `factor_gemms="auto"` (session 35): on a GPU, L⁻¹Āᵀ and S come from one per-QP kernel with
      3xTF32 dots (qp/fused.py gram_call), while K stays XLA's. On an H100, 16384 QPs: 2.439 ->
      2.349 ms streamed, alternated in one process (BENCHMARKS.md, session 35).
    - `pad_a_rows=False` (session 36): with the Gram kernel, the scale kernel writes Ā and diag(ρ)Ā at
      their true m rows (not padded to the loop kernel's 64), the Gram kernel writes L⁻¹Āᵀ (n, 64) and
      S (m, 64) with zero columns, and the factor's kernel B only the padded L⁻¹: ~0.5 GB less HBM
      traffic per 16384 QPs. On two H100s, alternated in one process: 2.234 -> 2.138 and 2.183 ->
      2.083 ms streamed; bench.qp 6.63M -> 7.03M and 7.18M -> 7.41M QPs/s, same accuracy; the env at
      4096 envs 0.768 -> 0.776 of bare physics (BENCHMARKS.md, session 36).
    - `narrow_cols=True` (session 36): S and L⁻¹Āᵀ reach the loop kernel 44 columns wide and L⁻¹ 40
      (multiples of 4), not 64; the loop kernel masks the rest. On an H100, alternated in one process:
      2.139 -> 2.117 ms streamed; bench.qp at 16384 6.88M -> 7.10M QPs/s, same accuracy; the env at
      4096 envs 0.771 -> 0.774 (BENCHMARKS.md, session 36).
    `backend="pallas"` (the fused kernel) takes no start scaling, so QPSettings.with_backend
    restores 10 steps for it. The tick solve (first ms after each policy tick, EnvConfig.qp_tick) keeps OSQP's 10 steps from the identity: tick_qp_settings."""
    from mjx_loco.qp import QPSettings
    kw.setdefault("polish_rounds", 0)
    kw.setdefault("scaling", 1)
    kw.setdefault("warm_scaling", True)
    kw.setdefault("triangular", "auto")
    kw.setdefault("loop", "auto")
    kw.setdefault("pallas_warps", 1)        # the loop kernel at one warp (session 35; 2 since session 10)
    kw.setdefault("matvec", "symmetric")
    kw.setdefault("p_symmetric", True)      # build_qp's P is symmetric by construction (session 28)
    kw.setdefault("scale", "auto")          # the sanitising and Ruiz step as one kernel on a GPU (session 29)
    kw.setdefault("residuals", "auto")      # the residuals as one kernel on a GPU (session 29)
    kw.setdefault("factor_products", "reduce")   # blocked_chol's products as XLA fusions (session 32)
    kw.setdefault("factor_top", "auto")      # blocked_chol's top level as two kernels on a GPU (session 33)
    kw.setdefault("factor_gemms", "auto")    # L⁻¹Āᵀ and S as one 3xTF32 kernel on a GPU (session 35)
    kw.setdefault("pad_a_rows", False)       # Ā at its m rows, the Gram kernel pads columns (session 36)
    kw.setdefault("narrow_cols", True)       # S, L⁻¹Āᵀ, L⁻¹ padded to 4-multiples, not 64 (session 36)
    return QPSettings.warm(iters, **kw)


def tick_qp_settings(qp, iters: int = 150):
    """The solve of the first ms after each policy tick (EnvConfig.qp_tick): `qp` with `iters`
    iterations and, when `qp` warm-starts its equilibration, OSQP's full one (10 Ruiz steps from
    the identity) instead. Why: the new action moves the references there, so that ms gets more
    iterations (EnvConfig.qp_tick has the numbers); with a warm-started one-step scaling those
    iterations helped less (on tests/test_env.py's flat state, 300 of them lowered the policy
    step's mean residual by 19 % against 40 % with OSQP's scaling), and a full equilibration once
    per tick (33 Hz, 1 ms of 30) also stops the warm-started scaling from drifting. The session-8
    GPU runs of the warm-started scaling (BENCHMARKS.md, docs/RESULTS.md) had the tick solve
    warm-started too; this came after them and was checked on the CPU only."""
    import dataclasses
    if qp.warm_scaling:
        return dataclasses.replace(qp, iters=iters, scaling=10, warm_scaling=False)
    return dataclasses.replace(qp, iters=iters)


def reset_qp_settings(**kw):
    """Cold-start settings for the first solve after a reset (the solver's defaults)."""
    from mjx_loco.qp import QPSettings
    return QPSettings(**kw)


def tsid_step(tm: TSIDModel, cfg: TSIDConfig, mx: mjx.Model, d: mjx.Data, refs: TSIDRefs,
              stance: jax.Array, warm: Any = None, qp_settings: Any = None,
              solve_fn: Optional[Callable] = None) -> tuple[jax.Array, Any, TSIDOutput]:
    """One TSID solve at the state in `d` (fwd_position + fwd_velocity done on it).

    warm: the previous step's QP solution (None for a cold start). Returns (tau, solution, output);
    the env carries `solution` to the next physics step as the warm start.
    """
    solve = _default_solve() if solve_fn is None else solve_fn
    qp, aux = build_qp(tm, cfg, mx, d, refs, stance)
    kwargs = {} if qp_settings is None else {"settings": qp_settings}
    if warm is not None and cfg.qp_rho is not None and getattr(warm, "rho", None) is not None:
        warm = warm.replace(rho=jnp.full_like(warm.rho, cfg.qp_rho))
    if warm is not None and getattr(warm, "prim_res", None) is not None:
        from mjx_loco.qp import FLAGS_FAILED
        bad = ~(warm.prim_res <= cfg.warm_reset_res) | ((warm.flags & FLAGS_FAILED) != 0)
        # the proximal centre x goes too: a cold start has x_c = 0, and a garbage x_c is as bad as garbage y
        warm = warm.replace(x=jnp.where(bad, 0.0, warm.x), z=jnp.where(bad, 0.0, warm.z), y=jnp.where(bad, 0.0, warm.y))
    sol = solve(qp.P, qp.q, qp.A, qp.l, qp.u, warm=warm, **kwargs)
    x = sol.x
    lim = jnp.array(tm.info.torque_limits)
    tau = jnp.clip(torques(aux, x), -lim, lim)
    qdd, f, lam = unpack(tm, cfg, x, aux)
    ax = _mm(qp.A, x)
    ua = np.array(tm.info.unactuated_dofs)
    full = _mm(aux.dyn, x) + aux.h
    out = TSIDOutput(tau=tau, qdd=qdd, f=f, lam=lam, f_ref=aux.f_ref,
                     prim_res=jnp.asarray(sol.prim_res), dual_res=jnp.asarray(sol.dual_res),
                     viol=jnp.max(jnp.abs(ax - jnp.clip(ax, qp.l, qp.u))),
                     dyn_res=jnp.max(jnp.abs(full[ua])))
    return tau, sol, out


# --------------------------------------------------------------------------------------------
# physics step with the controller in the loop (one forward pass per step)
# --------------------------------------------------------------------------------------------

def controlled_step(mx: mjx.Model, d: mjx.Data, ctrl_fn: Callable[[mjx.Data], tuple[jax.Array, Any]]):
    """mjx.step with the control computed from the *current* state inside the same forward pass.

    mjx.step = forward (position, velocity, actuation, acceleration, constraint solve) + integrate.
    Here ctrl_fn(d) runs after the position/velocity stages, so the TSID sees M, bias forces, cdof,
    cvel ... of the current state at no extra cost, and the step is otherwise exactly mjx.step.
    Returns (next data, ctrl_fn's aux).
    """
    d = mjx.fwd_position(mx, d)
    d = mjx.sensor_pos(mx, d)
    d = mjx.fwd_velocity(mx, d)
    d = mjx.sensor_vel(mx, d)
    ctrl, aux = ctrl_fn(d)
    d = d.replace(ctrl=ctrl)
    d = mjx.fwd_actuation(mx, d)
    d = mjx.fwd_acceleration(mx, d)
    if d._impl.efc_J.size == 0:
        d = d.replace(qacc=d.qacc_smooth)
    else:
        d = mjx.solve(mx, d)
        d = mjx.sensor_acc(mx, d)
    it = mx.opt.integrator
    if it == mjx.IntegratorType.EULER:
        d = mjx.euler(mx, d)
    elif it == mjx.IntegratorType.IMPLICITFAST:
        d = mjx.implicit(mx, d)
    else:
        raise NotImplementedError(f"integrator {it} (use Euler or implicitfast)")
    return d, aux


def foot_normal_forces(tm: TSIDModel, mx: mjx.Model, d: mjx.Data) -> jax.Array:
    """(2,) total normal contact force on the (left, right) foot from the last constraint solve."""
    from mujoco.mjx._src import support
    force, idx = support.contact_force_dim(mx, d, 3)
    geom = d._impl.contact.geom[idx]
    fn = force[:, 0]
    out = []
    for k in range(2):
        body = tm.info.foot_bodies[k]
        gb = jnp.asarray(mx.geom_bodyid)
        on = (gb[geom[:, 0]] == body) | (gb[geom[:, 1]] == body)
        out.append(jnp.sum(jnp.where(on, fn, 0.0)))
    return jnp.stack(out)
