"""The Digit-like biped: MJCF paths, names, ids and limits, looked up once on the host.

Two variants share names and the actuator order (assets/digit_like.xml, assets/digit_like_closed.xml):
  open    nq 19, nv 18, nu 12: each leg hip roll / yaw / pitch, knee, ankle pitch, ankle roll.
  closed  nq 23, nv 22, nu 12: the ankle-pitch motor drives a crank; a passive rod closes a
          parallelogram on the ankle link through an MJCF `connect` equality (Digit's toe rods).

Everything here is host-side (numpy / mujoco). `RobotInfo` holds only hashable tuples, so it can
be closed over or passed as a static argument inside jit.

Frames: world z up, robot facing +x at reset. Foot contact points are the bottoms of the four
collision spheres of each foot (heel/toe x inner/outer); the sole centre site `<side>_foot` is the
swing-foot point that the trajectories of section III-D move.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Optional, Sequence

import mujoco
import numpy as np

from mjx_loco import ASSETS_DIR
from mjx_loco.common import UsageError

OPEN_XML: Path = ASSETS_DIR / "digit_like.xml"
CLOSED_XML: Path = ASSETS_DIR / "digit_like_closed.xml"

SIDES = ("left", "right")
LEG_JOINTS = ("hip_roll", "hip_yaw", "hip_pitch", "knee", "ankle_pitch", "ankle_roll")
# Actuator order (= ctrl order) in both variants: left leg then right leg, LEG_JOINTS order.
ACTUATOR_NAMES = tuple(f"{s}_{j}" for s in SIDES for j in LEG_JOINTS)
# Digit's torque limits (platform.md), Nm, = the motors' ctrlrange.
TORQUE_LIMITS = {"hip_roll": 113.0, "hip_yaw": 79.0, "hip_pitch": 217.0, "knee": 231.0,
                 "ankle_pitch": 45.0, "ankle_roll": 42.0}
CONTACT_POINTS = ("heel_inner", "heel_outer", "toe_inner", "toe_outer")
FOOT_CONTACT_SITES = tuple(tuple(f"{s}_{p}" for p in CONTACT_POINTS) for s in SIDES)
FOOT_SITES = ("left_foot", "right_foot")       # sole centre
FOOT_BODIES = ("left_foot", "right_foot")      # the ankle-roll links
PELVIS_BODY = "pelvis"
PELVIS_SITE = "pelvis"
TERRAIN_GEOM = "terrain"
FLOOR_GEOM = "floor"
KEY_STAND, KEY_CROUCH = "stand", "crouch"
STAND_HEIGHT = 1.0     # pelvis above the soles, keyframe "stand" (platform.md)
CROUCH_HEIGHT = 0.92   # nominal crouch = the paper's mean base height (keyframe "crouch")
FOOT_SIZE = (0.235, 0.08)
SPHERE_RADIUS = 0.015
SOLE_BELOW_ANKLE = 0.05
# Leg geometry behind the keyframes: pelvis -> hip pitch axis 0.07 m, thigh 0.45, shin 0.45.
HIP_DROP, THIGH, SHIN = 0.07, 0.45, 0.45


def leg_angles(height: float) -> float:
    """Hip-pitch magnitude a for a flat-footed pose with the pelvis `height` above the soles.

    Pose: hip pitch -a, knee 2a, ankle pitch -a (foot flat, ankle under the hip).
    """
    c = (height - HIP_DROP - SOLE_BELOW_ANKLE) / (THIGH + SHIN)
    if not 0.0 < c <= 1.0:
        raise UsageError(f"pelvis height {height} out of reach; allowed: "
                         f"{HIP_DROP + SOLE_BELOW_ANKLE:.2f} < height <= {HIP_DROP + SOLE_BELOW_ANKLE + THIGH + SHIN:.2f}")
    return float(np.arccos(c))


@dataclasses.dataclass(frozen=True)
class HFieldSpec:
    """A MuJoCo heightfield placed so that hfield cell (iy, ix) sits at the terrain frame's
    x = x0 + ix*res, y = y0 + iy*res (docs/HELPERS.md): nrow along y, ncol along x.

    Heights h map to hfield data as (h - z_min) / z_range in [0, 1]; the geom sits at z = z_min.
    """
    nrow: int
    ncol: int
    x0: float
    y0: float
    res: float
    z_min: float = -1.0
    z_range: float = 2.0
    base: float = 0.1          # MuJoCo hfield size[3]: depth of the box below z_min

    @property
    def size(self) -> tuple[float, float, float, float]:
        return ((self.ncol - 1) * self.res / 2, (self.nrow - 1) * self.res / 2, self.z_range, self.base)

    @property
    def pos(self) -> tuple[float, float, float]:
        rx, ry, _, _ = self.size
        return (self.x0 + rx, self.y0 + ry, self.z_min)

    def data_from_heights(self, h: Any) -> Any:
        """(nrow, ncol) heights in metres -> normalised hfield data (numpy or jax)."""
        return (h - self.z_min) / self.z_range


def _as_hfield_spec(terrain_cfg: Any) -> tuple[int, int, tuple, tuple]:
    """(nrow, ncol, size, pos) from an HFieldSpec, a dict / object with nrow, ncol, size, pos (as
    `mjx_loco.terrain.hfield_spec` returns), or a terrain config that function accepts."""
    spec = terrain_cfg
    if not isinstance(spec, (HFieldSpec, dict)) and not hasattr(spec, "size"):
        from mjx_loco.terrain import hfield_spec  # the terrain developer's TerrainConfig -> dict
        spec = hfield_spec(terrain_cfg)
    get = (lambda k: spec[k]) if isinstance(spec, dict) else (lambda k: getattr(spec, k))
    try:
        out = int(get("nrow")), int(get("ncol")), tuple(float(x) for x in get("size")), tuple(float(x) for x in get("pos"))
    except (KeyError, AttributeError, TypeError) as e:
        raise UsageError(f"terrain_cfg {type(terrain_cfg).__name__} gives no hfield nrow/ncol/size/pos: {e}") from e
    if len(out[2]) != 4 or len(out[3]) != 3:
        raise UsageError(f"hfield size {out[2]} / pos {out[3]}; need 4 sizes and 3 coordinates")
    return out


def load_model(terrain_cfg: Any = None, closed_chain: bool = False,
               heights: Optional[np.ndarray] = None) -> mujoco.MjModel:
    """Compile the biped.

    terrain_cfg: None -> flat floor plane "floor" (z = 0). Otherwise an HFieldSpec, the dict of
      `mjx_loco.terrain.hfield_spec(cfg)` or a `TerrainConfig`: the plane is replaced by an hfield
      geom named "terrain" (vertex heights pos_z + size[2] * data); `heights` (nrow, ncol) in
      metres fills it (default: flat at z = 0, clipped into the hfield range). Per-env terrains
      replace `hfield_data` of the MJX model (platform.md).
    """
    path = CLOSED_XML if closed_chain else OPEN_XML
    if terrain_cfg is None:
        if heights is not None:
            raise UsageError("heights given without terrain_cfg; pass an HFieldSpec with them")
        return mujoco.MjModel.from_xml_path(str(path))
    nrow, ncol, size, pos = _as_hfield_spec(terrain_cfg)
    spec = mujoco.MjSpec.from_file(str(path))
    spec.delete(spec.geom(FLOOR_GEOM))
    h = np.zeros((nrow, ncol)) if heights is None else np.asarray(heights, np.float64)
    if h.shape != (nrow, ncol):
        raise UsageError(f"heights shape {h.shape}; allowed: (nrow, ncol) = {(nrow, ncol)}")
    data = np.clip((h - pos[2]) / size[2], 0.0, 1.0)
    spec.add_hfield(name=TERRAIN_GEOM, nrow=nrow, ncol=ncol, size=list(size), userdata=data.reshape(-1).tolist())
    spec.worldbody.add_geom(name=TERRAIN_GEOM, type=mujoco.mjtGeom.mjGEOM_HFIELD, hfieldname=TERRAIN_GEOM,
                            pos=list(pos), contype=0, conaffinity=1, material="floor_mat")
    m = spec.compile()
    # The compiler rescales user elevation data to [0, 1] (min -> 0, max -> 1); write it back raw
    # so that heights keep the fixed range of the spec (as per-env hfield_data does in MJX).
    m.hfield_data[:] = data.reshape(-1)
    return m


def _name2id(m: mujoco.MjModel, obj: mujoco.mjtObj, name: str) -> int:
    i = mujoco.mj_name2id(m, obj, name)
    if i < 0:
        raise ValueError(f"{obj.name} {name!r} not in model {m.names[:20]!r}...")
    return int(i)


@dataclasses.dataclass(frozen=True)
class RobotInfo:
    """Host-side constants of one compiled model (hashable: tuples only)."""
    closed_chain: bool
    nq: int
    nv: int
    nu: int
    mass: float
    gravity: tuple[float, float, float]
    dt: float
    pelvis_body: int
    pelvis_site: int
    foot_bodies: tuple[int, int]
    foot_sites: tuple[int, int]
    contact_sites: tuple[tuple[int, ...], tuple[int, ...]]    # (2 feet, 4 points)
    contact_site_body: tuple[tuple[int, ...], tuple[int, ...]]
    contact_site_local: tuple[tuple[tuple[float, ...], ...], ...]   # (2, 4, 3) in the foot-body frame
    foot_site_local: tuple[tuple[float, ...], ...]                 # (2, 3)
    actuator_dofs: tuple[int, ...]          # dof driven by actuator i (gear 1)
    torque_limits: tuple[float, ...]        # (nu,)
    unactuated_dofs: tuple[int, ...]        # floating base + passive joints
    leg_qpos_adr: tuple[int, ...]           # qpos address of the 12 LEG_JOINTS (left, right)
    leg_dofs: tuple[int, ...]               # dof of the 12 LEG_JOINTS (left, right)
    key_stand: tuple[float, ...]
    key_crouch: tuple[float, ...]
    # connect equalities (loop closure): body ids and anchors in each body's frame
    eq_body1: tuple[int, ...] = ()
    eq_body2: tuple[int, ...] = ()
    eq_anchor1: tuple[tuple[float, ...], ...] = ()
    eq_anchor2: tuple[tuple[float, ...], ...] = ()
    chain_qpos_adr: tuple[int, ...] = ()    # closed variant: (left crank, left rod, right crank, right rod)
    terrain_geom: int = -1                  # hfield geom id, -1 when the floor plane is used

    @property
    def n_connect(self) -> int:
        return len(self.eq_body1)

    def key(self, name: str = KEY_CROUCH) -> np.ndarray:
        if name not in (KEY_STAND, KEY_CROUCH):
            raise UsageError(f"unknown keyframe {name!r}; allowed: {KEY_STAND}, {KEY_CROUCH}")
        return np.array(self.key_stand if name == KEY_STAND else self.key_crouch)


def robot_info(m: mujoco.MjModel) -> RobotInfo:
    """Look up every id the controller and env need, once, on the host."""
    O = mujoco.mjtObj
    closed = m.neq > 0
    act_dofs, limits = [], []
    for i, name in enumerate(ACTUATOR_NAMES):
        a = _name2id(m, O.mjOBJ_ACTUATOR, name)
        if a != i:
            raise ValueError(f"actuator {name} has id {a}, expected {i}")
        if m.actuator_trntype[a] != mujoco.mjtTrn.mjTRN_JOINT or abs(m.actuator_gear[a, 0] - 1.0) > 1e-12:
            raise ValueError(f"actuator {name}: expected a gear-1 joint motor")
        act_dofs.append(int(m.jnt_dofadr[m.actuator_trnid[a, 0]]))
        limits.append(float(m.actuator_ctrlrange[a, 1]))
        joint = name.split("_", 1)[1]
        if abs(limits[-1] - TORQUE_LIMITS[joint]) > 1e-9:
            raise ValueError(f"actuator {name} ctrlrange {limits[-1]} != {TORQUE_LIMITS[joint]}")
    unact = tuple(i for i in range(m.nv) if i not in act_dofs)
    leg_j = [_name2id(m, O.mjOBJ_JOINT, f"{s}_{j}") for s in SIDES for j in LEG_JOINTS]
    foot_b = tuple(_name2id(m, O.mjOBJ_BODY, b) for b in FOOT_BODIES)
    csites = tuple(tuple(_name2id(m, O.mjOBJ_SITE, n) for n in side) for side in FOOT_CONTACT_SITES)
    fsites = tuple(_name2id(m, O.mjOBJ_SITE, n) for n in FOOT_SITES)
    for k, side in enumerate(csites):
        for s in side + (fsites[k],):
            if m.site_bodyid[s] != foot_b[k]:
                raise ValueError(f"site {m.site(s).name} not on body {FOOT_BODIES[k]}")
    keys = {}
    for kname in (KEY_STAND, KEY_CROUCH):
        keys[kname] = tuple(float(x) for x in m.key_qpos[_name2id(m, O.mjOBJ_KEY, kname)])
    b1, b2, a1, a2 = [], [], [], []
    for e in range(m.neq):
        if m.eq_type[e] != mujoco.mjtEq.mjEQ_CONNECT or m.eq_objtype[e] != O.mjOBJ_BODY:
            raise ValueError("only body-anchored connect equalities are supported")
        b1.append(int(m.eq_obj1id[e]))
        b2.append(int(m.eq_obj2id[e]))
        a1.append(tuple(float(x) for x in m.eq_data[e, 0:3]))
        a2.append(tuple(float(x) for x in m.eq_data[e, 3:6]))
    tg = mujoco.mj_name2id(m, O.mjOBJ_GEOM, TERRAIN_GEOM)
    return RobotInfo(
        closed_chain=closed, nq=m.nq, nv=m.nv, nu=m.nu,
        mass=float(m.body_subtreemass[0]), gravity=tuple(float(g) for g in m.opt.gravity),
        dt=float(m.opt.timestep),
        pelvis_body=_name2id(m, O.mjOBJ_BODY, PELVIS_BODY), pelvis_site=_name2id(m, O.mjOBJ_SITE, PELVIS_SITE),
        foot_bodies=foot_b, foot_sites=fsites, contact_sites=csites,
        contact_site_body=tuple(tuple(int(m.site_bodyid[s]) for s in side) for side in csites),
        contact_site_local=tuple(tuple(tuple(float(x) for x in m.site_pos[s]) for s in side) for side in csites),
        foot_site_local=tuple(tuple(float(x) for x in m.site_pos[s]) for s in fsites),
        actuator_dofs=tuple(act_dofs), torque_limits=tuple(limits), unactuated_dofs=unact,
        leg_qpos_adr=tuple(int(m.jnt_qposadr[j]) for j in leg_j), leg_dofs=tuple(int(m.jnt_dofadr[j]) for j in leg_j),
        key_stand=keys[KEY_STAND], key_crouch=keys[KEY_CROUCH],
        eq_body1=tuple(b1), eq_body2=tuple(b2), eq_anchor1=tuple(a1), eq_anchor2=tuple(a2),
        chain_qpos_adr=tuple(closed_chain_extra_qpos(m)) if closed else (),
        terrain_geom=int(tg),
    )


def standing_qpos(info: RobotInfo, height: float, x: float = 0.0, y: float = 0.0, ground_z: float = 0.0,
                  yaw: float = 0.0) -> np.ndarray:
    """Flat-footed double-support pose with the pelvis `height` above the soles (host numpy).

    Feet on the plane z = ground_z. For heights other than the keyframes' this solves the same
    planar leg geometry (see `leg_angles`).
    """
    a = leg_angles(height)
    q = np.array(info.key_stand)
    q[0:3] = (x, y, ground_z + height)
    q[3:7] = (np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2))
    per_leg = (0.0, 0.0, -a, 2 * a, -a, 0.0)
    for k, adr in enumerate(info.leg_qpos_adr):
        q[adr] = per_leg[k % 6]
    if info.closed_chain:
        # parallelogram: crank = ankle pitch, rod = -ankle pitch
        for side in range(2):
            q[info.chain_qpos_adr[2 * side]] = -a
            q[info.chain_qpos_adr[2 * side + 1]] = a
    return q


def closed_chain_extra_qpos(m: mujoco.MjModel) -> Sequence[int]:
    """qpos addresses of the crank/rod joints (closed variant), for tests and resets."""
    out = []
    for s in SIDES:
        for j in ("ankle_crank", "ankle_rod"):
            out.append(int(m.jnt_qposadr[_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"{s}_{j}")]))
    return out
