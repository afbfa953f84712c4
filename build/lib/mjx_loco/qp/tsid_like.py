"""TSID-shaped test QPs assembled from MuJoCo C quantities of a small Digit-like biped.

The QP is the paper's TSID (section III-E, eq. after (3)) without the loop-closure
rows (this biped has none): x = [q̈ (nv = 18), f (12: 3 world-frame components for
each of 4 points: left heel, left toe, right heel, right toe)], n = 30.

    min  Σ_i ||J_i q̈ + J̇_i q̇ - a_i||²_{W_i} + w_f ||f - f*||² + w_r ||q̈||²
    s.t. M_fb q̈ + h_fb = J_c,fbᵀ f                    floating-base rows (6 equalities)
         J_c q̈ + J̇_c q̇ = 0    (stance points)        contact acceleration (3 per point;
                                                        free rows for points not in stance)
         -τ_max <= (M q̈ + h - J_cᵀ f)_act <= τ_max     torque limits (12)
         |f_x|, |f_y| <= μ f_z                          4-sided friction pyramid (16, μ = 0.7)
         0 <= f_z <= f_max  (0 <= f_z <= 0 off stance) normal force (4)

m = 50 rows (68 with `accel_box`, which adds loose |q̈| <= 500 rows). Rows keep the
same order and count in every variant so that batches are static-shaped; a point
that is not in stance gets free contact rows and f_z fixed to 0 (which, with the
pyramid, fixes its tangential force to 0 too).

Variants: "double" (4 points), "single_left"/"single_right" (2 points), "flight".
With two points per foot, each foot's 6 contact rows have rank 5.

The model is written from primitives here (assets/digit_like.xml belongs to the
robot module): 48 kg, pelvis at 1.0 m, hips ±0.091 m, Digit's torque limits
(shared/notes/platform.md, "Digit figures").
"""
from __future__ import annotations

from typing import NamedTuple, Sequence

import numpy as np

MU = 0.7
F_MAX = 1500.0          # N per point
GRAVITY = 9.81

# hip roll, hip yaw, hip pitch, knee, ankle (toe) pitch, ankle (toe) roll   [N m]
TAU_MAX_LEG = (113.0, 79.0, 217.0, 231.0, 45.0, 42.0)


def _leg(side: str, y: float) -> str:
    s = side
    return f"""
      <body name="{s}_hip_roll" pos="0 {y} -0.05">
        <joint name="{s}_hip_roll" axis="1 0 0" range="-0.4 0.4"/>
        <inertial pos="0 0 -0.02" mass="1.5" diaginertia="0.003 0.003 0.002"/>
        <body name="{s}_hip_yaw" pos="0 0 -0.05">
          <joint name="{s}_hip_yaw" axis="0 0 1" range="-0.4 0.4"/>
          <inertial pos="0 0 -0.02" mass="1.5" diaginertia="0.003 0.003 0.002"/>
          <body name="{s}_thigh" pos="0 0 -0.05">
            <joint name="{s}_hip_pitch" axis="0 1 0" range="-1.0 1.0"/>
            <inertial pos="0 0 -0.17" mass="6.0" diaginertia="0.08 0.08 0.012"/>
            <geom type="capsule" fromto="0 0 0 0 0 -0.38" size="0.05"/>
            <body name="{s}_shin" pos="0 0 -0.38">
              <joint name="{s}_knee" axis="0 1 0" range="0 2.0"/>
              <inertial pos="0 0 -0.19" mass="4.5" diaginertia="0.06 0.06 0.008"/>
              <geom type="capsule" fromto="0 0 0 0 0 -0.42" size="0.04"/>
              <body name="{s}_ankle" pos="0 0 -0.42">
                <joint name="{s}_ankle_pitch" axis="0 1 0" range="-0.8 0.8"/>
                <inertial pos="0 0 0" mass="0.5" diaginertia="0.0005 0.0005 0.0005"/>
                <body name="{s}_foot" pos="0 0 0">
                  <joint name="{s}_ankle_roll" axis="1 0 0" range="-0.4 0.4"/>
                  <inertial pos="0.03 0 -0.03" mass="1.0" diaginertia="0.001 0.005 0.005"/>
                  <geom type="box" size="0.1175 0.04 0.0115" pos="0.03 0 -0.035"/>
                  <site name="{s}_heel" pos="-0.0875 0 -0.0465" size="0.01"/>
                  <site name="{s}_toe" pos="0.1475 0 -0.0465" size="0.01"/>
                  <site name="{s}_sole" pos="0.03 0 -0.0465" size="0.01"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>"""


MJCF = f"""
<mujoco model="digit_like_qp">
  <option timestep="0.001" gravity="0 0 -{GRAVITY}"/>
  <worldbody>
    <geom name="floor" type="plane" size="5 5 0.1"/>
    <body name="pelvis" pos="0 0 1.0">
      <freejoint name="root"/>
      <inertial pos="0 0 0.12" mass="18.0" diaginertia="0.45 0.40 0.20"/>
      <geom type="box" size="0.1 0.15 0.15" pos="0 0 0.12"/>
      {_leg("L", 0.091)}
      {_leg("R", -0.091)}
    </body>
  </worldbody>
</mujoco>
"""

VARIANTS = ("double", "single_left", "single_right", "flight")
POINTS = ("L_heel", "L_toe", "R_heel", "R_toe")
_STANCE = {"double": (1, 1, 1, 1), "single_left": (1, 1, 0, 0), "single_right": (0, 0, 1, 1),
           "flight": (0, 0, 0, 0)}


class QPBatch(NamedTuple):
    """A batch of dense QPs in OSQP form, float64. P (B,n,n), q (B,n), A (B,m,n), l/u (B,m)."""
    P: np.ndarray
    q: np.ndarray
    A: np.ndarray
    l: np.ndarray
    u: np.ndarray
    variant: np.ndarray   # (B,) index into VARIANTS

    def as_f32(self) -> "QPBatch":
        return QPBatch(*(a.astype(np.float32) for a in self[:5]), self.variant)

    def take(self, idx) -> "QPBatch":
        return QPBatch(*(a[idx] for a in self))

    @property
    def arrays(self):
        return tuple(self[:5])


_MODEL = None


def model():
    """The MuJoCo C model of the test biped (built once)."""
    global _MODEL
    if _MODEL is None:
        import mujoco

        _MODEL = mujoco.MjModel.from_xml_string(MJCF)
    return _MODEL


def _jac_site(m, d, sid):
    import mujoco

    jp = np.zeros((3, m.nv))
    jr = np.zeros((3, m.nv))
    mujoco.mj_jacSite(m, d, jp, jr, sid)
    return jp, jr


def _jac_body(m, d, bid):
    import mujoco

    jp = np.zeros((3, m.nv))
    jr = np.zeros((3, m.nv))
    mujoco.mj_jacBody(m, d, jp, jr, bid)
    return jp, jr


def _random_state(m, rng):
    """A configuration near a standing crouch, with random velocities."""
    import mujoco

    qpos = np.zeros(m.nq)
    qpos[:3] = (rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), rng.uniform(0.85, 1.0))
    rpy = (rng.uniform(-0.15, 0.15), rng.uniform(-0.15, 0.15), rng.uniform(-np.pi, np.pi))
    quat = np.zeros(4)
    mujoco.mju_euler2Quat(quat, np.asarray(rpy), "xyz")
    qpos[3:7] = quat
    for k in (0, 6):  # left leg starts at 7, right at 13
        j = 7 + k
        knee = rng.uniform(0.2, 1.2)
        qpos[j + 0] = rng.uniform(-0.15, 0.15)          # hip roll
        qpos[j + 1] = rng.uniform(-0.2, 0.2)            # hip yaw
        qpos[j + 2] = -0.5 * knee + rng.uniform(-0.3, 0.3)  # hip pitch
        qpos[j + 3] = knee
        qpos[j + 4] = -0.5 * knee + rng.uniform(-0.2, 0.2)  # ankle pitch
        qpos[j + 5] = rng.uniform(-0.15, 0.15)          # ankle roll
    qvel = np.concatenate([rng.normal(0, 0.3, 3), rng.normal(0, 0.5, 3), rng.normal(0, 1.0, m.nv - 6)])
    return qpos, qvel


def _stance_velocity(m, d, qpos, qvel, stance):
    """Project q̇ so that stance points do not move (a stance foot has no slip and no spin
    across its heel-toe axis); otherwise J_c q̈ + J̇_c q̇ = 0 is inconsistent on rank-5 rows."""
    import mujoco

    st = np.repeat(np.asarray(stance, bool), 3)
    if not st.any():
        return qvel
    d.qpos[:] = qpos
    mujoco.mj_kinematics(m, d)
    mujoco.mj_comPos(m, d)
    sids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, p) for p in POINTS]
    Jc = np.concatenate([_jac_site(m, d, s)[0] for s in sids])[st]
    return qvel - np.linalg.pinv(Jc) @ (Jc @ qvel)


def _quantities(m, d, qpos, qvel, dt=1e-6):
    """M, h, per-point contact Jacobians and J̇q̇, base and foot task Jacobians."""
    import mujoco

    d.qpos[:] = qpos
    d.qvel[:] = qvel
    mujoco.mj_forward(m, d)
    M = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, M)
    h = d.qfrc_bias.copy()
    sids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, p) for p in POINTS]
    soles = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, s) for s in ("L_sole", "R_sole")]
    pel = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "pelvis")

    def jacs():
        Jc = np.concatenate([_jac_site(m, d, s)[0] for s in sids])          # (12, nv)
        Jf = [np.concatenate(_jac_site(m, d, s)) for s in soles]             # 2 x (6, nv)
        Jb = np.concatenate(_jac_body(m, d, pel))                           # (6, nv)
        return Jc, Jf, Jb

    Jc, Jf, Jb = jacs()
    # J̇ q̇ by a forward difference of J along q̇ (good enough for a test QP).
    q2 = qpos.copy()
    mujoco.mj_integratePos(m, q2, qvel, dt)
    d.qpos[:] = q2
    mujoco.mj_kinematics(m, d)
    mujoco.mj_comPos(m, d)
    Jc2, Jf2, Jb2 = jacs()
    dJc = (Jc2 - Jc) @ qvel / dt
    dJf = [(b - a) @ qvel / dt for a, b in zip(Jf, Jf2)]
    dJb = (Jb2 - Jb) @ qvel / dt
    return M, h, Jc, dJc, Jf, dJf, Jb, dJb


def build_qp(M, h, Jc, dJc, Jf, dJf, Jb, dJb, stance, rng, accel_box=False, total_mass=None):
    """Assemble one TSID-shaped QP (float64) from dynamics quantities. Returns P, q, A, l, u."""
    nv = M.shape[0]
    nf = Jc.shape[0]
    n = nv + nf
    na = nv - 6
    stance = np.asarray(stance, bool)
    n_st = int(stance.sum())
    mass = total_mass if total_mass is not None else M[0, 0]

    # ---- cost: tracking tasks with random targets (paper's TSID objective) --------------------
    P = np.zeros((n, n))
    q = np.zeros(n)

    def task(J, a, w):
        nonlocal P, q
        Jx = np.zeros((J.shape[0], n))
        Jx[:, :nv] = J
        W = np.asarray(w, float)
        P += Jx.T @ (W[:, None] * Jx)
        q += -Jx.T @ (W * a)

    lw = lambda lo, hi: float(np.exp(rng.uniform(np.log(lo), np.log(hi))))  # noqa: E731
    # floating base: linear + angular acceleration targets (a_i includes -J̇ q̇)
    task(Jb, rng.normal(0, 1.0, 6) - dJb, np.full(6, lw(3.0, 30.0)))
    for foot in (0, 1):
        if not stance[2 * foot]:  # swing or flight: track the foot's 6D acceleration
            task(Jf[foot], rng.normal(0, 5.0, 6) - dJf[foot], np.full(6, lw(3.0, 30.0)))
    # posture (joint accelerations) and regularisation
    Jp = np.zeros((na, nv))
    Jp[:, 6:] = np.eye(na)
    task(Jp, rng.normal(0, 2.0, na), np.full(na, lw(0.03, 0.3)))
    task(np.eye(nv), np.zeros(nv), np.full(nv, 1e-4))
    # force task: f* shares the weight over the stance points (a centroidal stand-in)
    f_star = np.zeros(nf)
    if n_st:
        for p in range(4):
            if stance[p]:
                f_star[3 * p + 2] = mass * GRAVITY / n_st * rng.uniform(0.7, 1.3)
    wf = lw(3e-4, 3e-3)
    P[nv:, nv:] += wf * np.eye(nf)
    q[nv:] += -wf * f_star

    # ---- constraints --------------------------------------------------------------------------
    rows_A, rows_l, rows_u = [], [], []

    def rows(Ablk, lo, hi):
        rows_A.append(Ablk)
        rows_l.append(np.broadcast_to(lo, Ablk.shape[:1]).astype(float))
        rows_u.append(np.broadcast_to(hi, Ablk.shape[:1]).astype(float))

    # floating-base dynamics: M_fb q̈ - J_c,fbᵀ f = -h_fb
    rows(np.hstack([M[:6], -Jc[:, :6].T]), -h[:6], -h[:6])
    # contact acceleration, 3 rows per point; free rows off stance
    Acon = np.hstack([Jc, np.zeros((nf, nf))])
    st3 = np.repeat(stance, 3)
    rows(Acon, np.where(st3, -dJc, -np.inf), np.where(st3, -dJc, np.inf))
    # torque limits: τ = (M q̈ + h - J_cᵀ f)_act
    tau_max = np.tile(TAU_MAX_LEG, 2)
    rows(np.hstack([M[6:], -Jc[:, 6:].T]), -tau_max - h[6:], tau_max - h[6:])
    # friction pyramid: ±f_x - μ f_z <= 0, ±f_y - μ f_z <= 0
    Af = np.zeros((16, n))
    for p in range(4):
        b = nv + 3 * p
        for k, (c, s) in enumerate(((0, 1), (0, -1), (1, 1), (1, -1))):
            Af[4 * p + k, b + c] = s
            Af[4 * p + k, b + 2] = -MU
    rows(Af, -np.inf, 0.0)
    # normal force
    Az = np.zeros((4, n))
    for p in range(4):
        Az[p, nv + 3 * p + 2] = 1.0
    rows(Az, 0.0, np.where(stance, F_MAX, 0.0))
    if accel_box:
        rows(np.hstack([np.eye(nv), np.zeros((nv, nf))]), -500.0, 500.0)
    return P, q, np.vstack(rows_A), np.concatenate(rows_l), np.concatenate(rows_u)


def generate(n_qp: int, seed: int = 0, variants: Sequence[str] = VARIANTS,
             weights: Sequence[float] | None = (0.5, 0.2, 0.2, 0.1), accel_box: bool = False) -> QPBatch:
    """`n_qp` TSID-shaped QPs at random states of the test biped (float64).

    `variants` and their sampling `weights` pick the contact phase of each QP.
    """
    import mujoco

    variants = tuple(variants)
    for v in variants:
        if v not in VARIANTS:
            from mjx_loco.common import UsageError

            raise UsageError(f"unknown variant {v!r}; allowed: {', '.join(VARIANTS)}")
    if weights is None or len(weights) != len(variants):
        weights = np.ones(len(variants))
    w = np.asarray(weights, float)
    w = w / w.sum()
    m = model()
    d = mujoco.MjData(m)
    mass = float(np.sum(m.body_mass))
    rng = np.random.default_rng(seed)
    out = []
    vid = np.zeros(n_qp, int)
    for i in range(n_qp):
        k = int(rng.choice(len(variants), p=w))
        vid[i] = VARIANTS.index(variants[k])
        stance = _STANCE[variants[k]]
        qpos, qvel = _random_state(m, rng)
        qvel = _stance_velocity(m, d, qpos, qvel, stance)
        quant = _quantities(m, d, qpos, qvel)
        out.append(build_qp(*quant, stance, rng, accel_box=accel_box, total_mass=mass))
    P, q, A, l, u = (np.stack(t) for t in zip(*out))
    return QPBatch(P, q, A, l, u, vid)
