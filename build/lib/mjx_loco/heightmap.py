"""Local height map of paper II-A: 20 x 40 cells at 5 cm, 1 m lateral x 2 m ahead, yaw-aligned.

Frame and layout of a map ``m`` of shape (rows, cols):
- The frame is the robot's yaw frame: origin at the base (x, y), forward = (cos yaw, sin yaw), left =
  (-sin yaw, cos yaw). Roll and pitch are ignored (the paper's map is gravity-aligned).
- Column c is forward distance ``x_start + (c + 0.5) * res`` (c = 0 nearest the robot).
- Row r is lateral offset ``(rows/2 - 0.5 - r) * res``: **row 0 is the leftmost (+y_body)**, the last row
  the rightmost. So for a robot at yaw 0, ``m`` viewed as an image has +x to the right and +y up.
- Values are terrain height minus base z (metres), "relative to the robot's base" as in the paper;
  on flat ground with the base at 0.92 m every cell reads -0.92.
- Heights are sampled *bilinearly* from the terrain array (terrain.py frame), points outside the grid
  are clamped to its border. (MuJoCo triangulates hfield cells; both agree exactly at the vertices and
  differ inside a cell by at most |h00 + h11 - h01 - h10| / 4.)

The 10 cm variant (``HeightMapConfig.coarse()``, 10 x 20 over the same area) point-samples at the centre
of each 2 x 2 block of the 5 cm map. It therefore equals the 2 x 2 average of the 5 cm map exactly where
the terrain is linear over the block (planes, and the interior of flat treads), and differs from it by
O(res^2 * curvature) on smooth terrain; near a step edge they differ (no anti-aliasing), as a coarser
sensor would.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from mjx_loco.common import check
from mjx_loco.terrain import TerrainConfig


@dataclasses.dataclass(frozen=True)
class HeightMapConfig:
    """Paper II-A: a 20 x 40 grid at 5 cm covering 1 m lateral x 2 m ahead of the base."""
    rows: int = 20         # lateral cells
    cols: int = 40         # forward cells
    res: float = 0.05      # metres per cell
    x_start: float = 0.0   # forward offset of the map's near edge from the base (m)

    @staticmethod
    def coarse() -> "HeightMapConfig":
        """The 10 cm variant over the same area (grid-resolution ablation)."""
        return HeightMapConfig(rows=10, cols=20, res=0.1)

    @property
    def shape(self) -> tuple[int, int]:
        return (self.rows, self.cols)


def check_config(hcfg: HeightMapConfig) -> None:
    check(hcfg.rows >= 1 and hcfg.cols >= 1, f"height map {hcfg.rows}x{hcfg.cols} needs rows, cols >= 1")
    check(hcfg.res > 0, f"height map res {hcfg.res} must be > 0")


def local_offsets(hcfg: HeightMapConfig = HeightMapConfig()) -> np.ndarray:
    """(rows, cols, 2) float32 [forward, left] offsets of the sample points in the yaw frame (m)."""
    check_config(hcfg)
    fwd = hcfg.x_start + (np.arange(hcfg.cols) + 0.5) * hcfg.res
    lat = (hcfg.rows / 2.0 - 0.5 - np.arange(hcfg.rows)) * hcfg.res
    f, l = np.meshgrid(fwd, lat)  # (rows, cols)
    return np.stack([f, l], axis=-1).astype(np.float32)


def sample_points(terrain: jax.Array, tcfg: TerrainConfig, xy: jax.Array) -> jax.Array:
    """Bilinear terrain heights (...,) at world points xy (..., 2); clamped to the grid outside it.

    terrain: (ny, nx) heights in the terrain.py frame. Exact at grid vertices. For a batch of envs vmap
    over (terrain, xy).
    """
    xy = jnp.asarray(xy, jnp.float32)
    fx = (xy[..., 0] - tcfg.x0) / tcfg.res
    fy = (xy[..., 1] - tcfg.y0) / tcfg.res
    ix = jnp.clip(jnp.floor(fx), 0, tcfg.nx - 2)
    iy = jnp.clip(jnp.floor(fy), 0, tcfg.ny - 2)
    tx = jnp.clip(fx - ix, 0.0, 1.0)
    ty = jnp.clip(fy - iy, 0.0, 1.0)
    flat = terrain.reshape(-1)
    i00 = iy.astype(jnp.int32) * tcfg.nx + ix.astype(jnp.int32)
    h00, h01 = flat[i00], flat[i00 + 1]                  # (iy, ix), (iy, ix+1)
    h10, h11 = flat[i00 + tcfg.nx], flat[i00 + tcfg.nx + 1]
    return (h00 * (1 - tx) + h01 * tx) * (1 - ty) + (h10 * (1 - tx) + h11 * tx) * ty


def map_points(base_xy: jax.Array, yaw: jax.Array, hcfg: HeightMapConfig = HeightMapConfig()) -> jax.Array:
    """World (x, y) of the map's sample points, (rows, cols, 2), for a base at base_xy (2,) with yaw (rad)."""
    off = jnp.asarray(local_offsets(hcfg))
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    wx = base_xy[0] + c * off[..., 0] - s * off[..., 1]
    wy = base_xy[1] + s * off[..., 0] + c * off[..., 1]
    return jnp.stack([wx, wy], axis=-1)


def sample(terrain: jax.Array, tcfg: TerrainConfig, base_pos: jax.Array, yaw: jax.Array,
           hcfg: HeightMapConfig = HeightMapConfig()) -> jax.Array:
    """Local height map (rows, cols) float32: terrain height minus base z, in the yaw-aligned frame.

    terrain (ny, nx); base_pos (3,) world position of the base (m); yaw () rad. Batch with jax.vmap
    (or ``sample_batch``).
    """
    base_pos = jnp.asarray(base_pos, jnp.float32)
    pts = map_points(base_pos[:2], jnp.asarray(yaw, jnp.float32), hcfg)
    return sample_points(terrain, tcfg, pts) - base_pos[2]


def sample_batch(terrains: jax.Array, tcfg: TerrainConfig, base_pos: jax.Array, yaw: jax.Array,
                 hcfg: HeightMapConfig = HeightMapConfig()) -> jax.Array:
    """vmap of ``sample``: terrains (B, ny, nx), base_pos (B, 3), yaw (B,) -> (B, rows, cols)."""
    return jax.vmap(lambda t, p, y: sample(t, tcfg, p, y, hcfg))(terrains, base_pos, yaw)
