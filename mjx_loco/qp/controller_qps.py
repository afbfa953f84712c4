"""The TSID controller's own QPs (mjx_loco.control.tsid.build_qp) on random states, as a QP batch.

    from mjx_loco.qp import controller_qps
    b = controller_qps.controller_batch(1024, seed=0)    # tsid_like.QPBatch, float64 numpy
    sol = solve(*b.as_f32().arrays)

Unlike mjx_loco.qp.tsid_like (a 30-variable stand-in written from MuJoCo C quantities), these
are exactly the QPs the 1 kHz loop solves (paper section III-E, eq. (7)): x = [qdd (nv), 3 forces
per contact point (4 points per foot), loop forces], rows per TSIDModel.rows(cfg). Open chain with TSIDConfig()'s
soft stance rows and no normal-force rows: n = 42, m = 50 (normal_rows=True: m = 58; hard rows: 12 more).

States (`random_state`, the same recipe as tests/test_tsid.py `Setup.random_state`): the crouch
keyframe lowered 2 mm into the floor, leg joints + N(0, 0.05) rad, qvel ~ N(0, 0.3) (loops closed
in position and velocity on the closed-chain model); refs: standing at 0.92 m, heading 0.1, swing
foot 5 cm ahead and 4 cm above its sole, foot velocity 0.1, acceleration -0.5, base velocity
(0.3, -0.1, 0). The stance mask is drawn per QP (double, left, right single support by default).

The QPs are built on the host's default jax device by jitted, vmapped calls (mjx
fwd_position + fwd_velocity per robot variant, then build_qp per TSIDConfig; BUILD_CHUNK states
per call) at HIGHEST matmul precision (TF32 on NVIDIA GPUs would
perturb the QP data; platform.md "Numerics"). Bounds keep build_qp's +-inf.
"""
from __future__ import annotations

import functools
from typing import Sequence, Union

import numpy as np

from mjx_loco.qp.tsid_like import VARIANTS, QPBatch

# stance mask (left, right) of each tsid_like variant name
STANCE_OF = {"double": (1.0, 1.0), "single_left": (1.0, 0.0), "single_right": (0.0, 1.0), "flight": (0.0, 0.0)}
DEFAULT_MIX = ("double", "single_left", "single_right")
BUILD_CHUNK = 32     # states per call of the jitted builder (controller_batch)


class _Model:
    """Host model, TSID constants and the jitted batched MJX stages (fwd_position + fwd_velocity) of
    one robot variant, shared by every TSIDConfig built on it: the MJX stages are most of the
    builder's compile (about 18 s on a 2-core CPU), build_qp itself much less."""

    def __init__(self, closed_chain: bool):
        import jax
        from mujoco import mjx

        from mjx_loco import robot
        from mjx_loco.control import tsid as T

        self.m = robot.load_model(closed_chain=closed_chain)
        self.info = robot.robot_info(self.m)
        self.tm = T.make_tsid_model(self.m, self.info)
        self.mx = mjx.put_model(self.m)
        mx = self.mx

        def stages(dx, qpos, qvel):
            return mjx.fwd_velocity(mx, mjx.fwd_position(mx, dx.replace(qpos=qpos, qvel=qvel)))

        self.stages = jax.jit(jax.vmap(stages, in_axes=(None, 0, 0)))


@functools.lru_cache(maxsize=2)
def _model(closed_chain: bool) -> _Model:
    return _Model(closed_chain)


class _Ctx:
    """The robot variant's _Model and the jitted batched builder of one TSIDConfig."""

    def __init__(self, closed_chain: bool, cfg):
        import jax

        from mjx_loco.control import tsid as T

        self.cfg = cfg
        base = _model(closed_chain)
        self.m, self.info, self.tm, self.mx = base.m, base.info, base.tm, base.mx
        mx, tm = self.mx, self.tm
        qp_of = jax.jit(jax.vmap(lambda dx, refs, stance: T.build_qp(tm, cfg, mx, dx, refs, stance)[0]))

        def build(dx0, qpos, qvel, refs, stance):
            return qp_of(base.stages(dx0, qpos, qvel), refs, stance)

        self.build = build

    @property
    def shape(self) -> tuple[int, int]:
        """(n, m) of the controller's QP."""
        return self.tm.n_vars(self.cfg), self.tm.rows(self.cfg)


def context(closed_chain: bool = False, cfg=None) -> _Ctx:
    """Cached per (closed_chain, cfg; None = TSIDConfig()): the jitted builder compiles once per
    process (its MJX stages once per robot variant)."""
    from mjx_loco.control.tsid import TSIDConfig

    return _context(bool(closed_chain), TSIDConfig() if cfg is None else cfg)


@functools.lru_cache(maxsize=16)
def _context(closed_chain: bool, cfg) -> _Ctx:
    return _Ctx(closed_chain, cfg)


def random_state(m, info, rng):
    """A state near the crouch in floor contact (loops closed in position and velocity) and its refs.

    `rng`: a seed or a numpy Generator (consumed in the same order as tests/test_tsid.py
    `Setup.random_state(seed)`, which gives the same state for the same seed).
    Returns (mujoco.MjData after mj_forward, TSIDRefs).
    """
    import jax.numpy as jnp
    import mujoco

    from mjx_loco import robot
    from mjx_loco.control import tsid as T

    rng = np.random.default_rng(rng)
    d = mujoco.MjData(m)
    d.qpos[:] = info.key(robot.KEY_CROUCH)
    d.qpos[2] -= 0.002
    d.qpos[np.array(info.leg_qpos_adr)] += rng.normal(size=12) * 0.05
    d.qvel[:] = rng.normal(size=m.nv) * 0.3
    if info.closed_chain:
        for s in range(2):
            ank = info.leg_qpos_adr[6 * s + 4]
            c, r = info.chain_qpos_adr[2 * s:2 * s + 2]
            d.qpos[c], d.qpos[r] = d.qpos[ank], -d.qpos[ank]
        mujoco.mj_forward(m, d)
        N = d.efc_J.reshape(d.nefc, m.nv)[:d.ne]
        d.qvel[:] -= np.linalg.pinv(N) @ (N @ d.qvel)
    mujoco.mj_forward(m, d)
    feet = d.site_xpos[list(info.foot_sites)]
    refs = T.TSIDRefs.standing(info, 0.92, heading=0.1).replace(
        foot_pos=jnp.asarray(feet + np.array([0.05, 0.0, 0.04]), jnp.float32),
        foot_vel=jnp.full((2, 3), 0.1), foot_acc=jnp.full((2, 3), -0.5),
        base_vel=jnp.array([0.3, -0.1, 0.0]))
    return d, refs


def _mix(stance_mix) -> tuple[str, ...]:
    from mjx_loco.common import UsageError

    if stance_mix is True:
        return DEFAULT_MIX
    if stance_mix is False:
        return ("double",)
    names = (stance_mix,) if isinstance(stance_mix, str) else tuple(stance_mix)
    bad = [v for v in names if v not in STANCE_OF]
    if bad or not names:
        raise UsageError(f"stance_mix {stance_mix!r}: need True, False or variant names from {', '.join(VARIANTS)}")
    return names


def controller_batch(n_qps: int, seed: int = 0, closed_chain: bool = False,
                     stance_mix: Union[bool, str, Sequence[str]] = True, cfg=None) -> QPBatch:
    """`n_qps` QPs of the TSID controller (float64 numpy, tsid_like.QPBatch; `variant` indexes
    tsid_like.VARIANTS) at random states (`random_state`), built by a jitted vmapped call per
    BUILD_CHUNK states.

    stance_mix: True (double, left, right single support in equal numbers, shuffled), False (all
    double support), or variant names ("double", "single_left", "single_right", "flight") to
    cycle through. cfg: TSIDConfig (default TSIDConfig(): soft stance rows, no normal rows, n 42, m 50 on the open chain).
    """
    import jax
    import jax.numpy as jnp
    from mujoco import mjx

    from mjx_loco.common import UsageError

    if int(n_qps) <= 0:
        raise UsageError(f"n_qps {n_qps}: must be > 0")
    n_qps = int(n_qps)
    names = _mix(stance_mix)
    if cfg is not None and cfg.single_stance and not set(names) <= {"single_left", "single_right"}:
        raise UsageError(f"TSIDConfig.single_stance needs one stance foot per QP; stance_mix {names!r} has "
                         f"{sorted(set(names) - {'single_left', 'single_right'})} (use ('single_left', 'single_right'))")
    ctx = context(bool(closed_chain), cfg)
    m, info = ctx.m, ctx.info
    rng = np.random.default_rng(seed)
    vid = rng.permutation(np.resize(np.array([VARIANTS.index(v) for v in names]), n_qps))
    stance = np.array([STANCE_OF[VARIANTS[v]] for v in vid], np.float32)
    qpos, qvel, refs = [], [], []
    for _ in range(n_qps):
        d, r = random_state(m, info, rng)
        qpos.append(d.qpos.copy()), qvel.append(d.qvel.copy()), refs.append(r)
    # Built in chunks of BUILD_CHUNK states, the last one padded by repeating its last state and
    # cut after: one compile per (closed_chain, cfg) whatever n_qps is, instead of one per batch
    # size (the tests ask for seven sizes). With test_qp_controller.py's other changes, that file
    # took 37 s against 99 s in session 13's run.
    pad = -n_qps % BUILD_CHUNK
    rep = lambda a: np.concatenate([a, np.repeat(a[-1:], pad, 0)])      # noqa: E731
    qpos, qvel, st = rep(np.stack(qpos)), rep(np.stack(qvel)), rep(stance)
    refs = jax.tree.map(lambda *xs: rep(np.stack([np.asarray(x) for x in xs])), *refs)
    dx0 = mjx.put_data(m, d)   # template: every field the forward pass reads is recomputed from qpos, qvel
    parts = []
    for i in range(0, len(qpos), BUILD_CHUNK):
        sl = slice(i, i + BUILD_CHUNK)
        with jax.default_matmul_precision("highest"):
            qp = ctx.build(dx0, jnp.asarray(qpos[sl], jnp.float32), jnp.asarray(qvel[sl], jnp.float32),
                           jax.tree.map(lambda a: jnp.asarray(a[sl]), refs), jnp.asarray(st[sl]))
        parts.append([np.asarray(a, np.float64) for a in qp])
    P, q, A, l, u = (np.concatenate(a)[:n_qps] for a in zip(*parts))
    return QPBatch(P, q, A, l, u, vid)


def controller_shape(closed_chain: bool = False, cfg=None) -> tuple[int, int]:
    """(n, m) of the controller's QP (TSIDModel.n_vars(cfg), TSIDModel.rows(cfg))."""
    return context(bool(closed_chain), cfg).shape
