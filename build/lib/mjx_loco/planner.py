"""A heuristic high-level planner (LIP / Raibert foot placement) on the env's action interface.

It reads only the observation (paper III-B layout, `LocoEnv.obs_layout`), like a policy would, and
returns a = (p_X, p_Y, p_Z, h_sw, xdot_off, ydot_off) (III-C), so `make walk-demo` shows that the
low level walks before any learning.

Foot placement, relative to the base in the yaw frame (the action's p_X, p_Y):
    p_X = v_x T / 2 + k_x (v_x - v_x^d) + k_avg e_vbar,x + b_x
    p_Y = +-w + v_y T / 2 + k_y (v_y - v_y^d) + k_avg e_vbar,y      (+w when the left foot swings)
v = (x_b's xdot, ydot): the base velocity in the stance-foot frame. v T / 2 is the neutral point of
the LIP (the base travels v T per step, centred over the stance foot); the gain term is Raibert's
correction that steps further out when the base is faster than commanded; k_avg acts on the
observation's step-averaged velocity error e_vbar, which the instantaneous velocity hides under the
LIP's within-step swing; b_x is a constant forward bias, tuned (with the gains) on flat ground at
0.5 m/s with the default TSID so that the steady speed matches the command (the sole-centre site is
ahead of the ankle and the centre of pressure is not the LIP's point foot). Which foot swings is read
from the sign of the swing foot's lateral position p_sw,y in the stance-foot frame.
Blind (default): p_Z = 0 (land at the stance foot's level), fixed clearance, no velocity offsets.
Perceptive (`perceptive=True`, needs the env's terrain_obs='map'): p_Z = the observed height map at
the landing point (nearest cell; map values are terrain minus base z) plus h_b, i.e. the terrain
height there relative to the stance foot. Landing points behind the map's near edge use its first
column.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from mjx_loco.common import check
from mjx_loco.env import LocoEnv


@dataclasses.dataclass(frozen=True)
class PlannerConfig:
    k_x: float = 0.3           # s, Raibert gain along x
    k_y: float = 0.2           # s, Raibert gain along y
    k_avg: float = 0.2         # s, gain on the step-averaged velocity error e_vbar
    b_x: float = 0.05          # m, forward bias of the landing point
    half_width: float = 0.1    # m, lateral offset of the landing point from the base (+-0.1)
    clearance: float = 0.08    # m, h_sw above the higher of start and target
    p_z: float = 0.0           # m, landing height relative to the stance foot (blind: flat)
    perceptive: bool = False   # p_Z from the observed 20x40 height map (terrain_obs='map')


class HeuristicPlanner:
    """`planner(obs) -> action` for one env (vmap for a batch); reads the layout from the env."""

    def __init__(self, env: LocoEnv, config: PlannerConfig = PlannerConfig()):
        self.cfg = config
        self.T = env.cfg.step_duration
        lay = env.obs_layout()
        self._xb, self._cmd, self._psw, self._ev = lay["x_b"], lay["command"], lay["p_sw"], lay["e_vbar"]
        self._hb, self._map = lay["h_b"], lay["terrain"]
        self.hm = env.cfg.heightmap
        if config.perceptive:
            check(env.cfg.terrain_obs == "map" and env.map_history == 1,
                  f"the perceptive planner reads the raw height map: needs terrain_obs 'map' (got "
                  f"{env.cfg.terrain_obs!r}) and map_history 1")

    def __call__(self, obs: jax.Array) -> jax.Array:
        c = self.cfg
        xb, cmd, psw, ev = obs[self._xb], obs[self._cmd], obs[self._psw], obs[self._ev]
        v = xb[2:4]                                    # base velocity, stance-foot frame
        side = jnp.where(psw[1] >= 0.0, 1.0, -1.0)     # +1: the left foot swings
        px = v[0] * self.T / 2 + c.k_x * (v[0] - cmd[0]) + c.k_avg * ev[0] + c.b_x
        py = side * c.half_width + v[1] * self.T / 2 + c.k_y * (v[1] - cmd[1]) + c.k_avg * ev[1]
        pz = jnp.asarray(c.p_z)
        if c.perceptive:
            hm = self.hm
            m = obs[self._map].reshape(hm.rows, hm.cols)
            col = jnp.clip(jnp.round((px - hm.x_start) / hm.res - 0.5), 0, hm.cols - 1).astype(jnp.int32)
            row = jnp.clip(jnp.round(hm.rows / 2 - 0.5 - py / hm.res), 0, hm.rows - 1).astype(jnp.int32)
            pz = m[row, col] + obs[self._hb][0]
        return jnp.stack([px, py, pz, jnp.asarray(c.clearance),
                          jnp.zeros(()), jnp.zeros(())])
