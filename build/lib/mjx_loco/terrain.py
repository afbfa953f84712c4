"""Table II terrain families as height arrays, in pure JAX (jit- and vmap-able).

Frame and units (fixed; env, height map and dataset rely on it, see docs/HELPERS.md)
- A terrain is a float32 array ``h[iy, ix]`` of shape ``(ny, nx)``, heights in metres, z up, world frame.
- Row index ``iy`` runs along +y, column ``ix`` along +x (MuJoCo hfield convention: nrow along y,
  ncol along x). Cell (iy, ix) is the *vertex* at ``x = x0 + ix*res``, ``y = y0 + iy*res``.
- Default grid: x in [-1.5, 8.5], y in [-2, 2] at 5 cm (201 x 81 vertices, 10 m x 4 m). The robot starts
  near (0, 0) facing +x; a 9 s episode at <= 0.6 m/s ends before x = 5.4 and its 2 m map ahead stays
  inside the grid. 5 cm matches the height-map resolution (paper II-A) and the foot width; finer cells
  would make hfield collisions dearer (../shared/notes/platform.md).
- Everything with x < ``pad_x`` (default 0.5 m) is flat at z = 0, so the robot starts in double support
  on flat ground. Continuous families (hills, slopes) blend in over ``pad_blend`` metres with a smoothstep;
  discrete families (stairs, squares) start with a sharp edge at x = pad_x.
- Heights are clipped to [z_min, z_max] (default +-4 m), the fixed range of the MuJoCo hfield
  (``to_hfield_data``). Long steep staircases therefore end in a flat landing at +-4 m, which lies
  beyond what a 9 s episode reaches for most draws.

Families (Table II), parameter reading
- hills: Perlin gradient noise, a fractal sum of octaves k = 0, 1, ... with wavelength
  ``hills_wavelength / L**k`` and amplitude ``hills_persistence**k``. The lacunarity L is chosen so that
  octave 16 (the last one the extended limit 16.5 can reach) has wavelength ``hills_min_wavelength``
  (0.2 m = 4 cells, twice the grid's Nyquist wavelength): every octave count in Table II then changes the
  terrain, and no octave aliases on the grid. The octave count is real-valued: octave k has weight
  ``clip(octaves - k, 0, 1)`` (fractional octave weighting). The sum is scaled so that max |h| over
  the grid equals the drawn max amplitude exactly.
- slopes: the plane z = 0 rotated by ``slope_x`` radians about +x then by ``slope_y`` radians about +y
  (right-hand rule; both are *angles of tilt in radians*, not gradients), through the point
  (pad_x, 0, 0): ``h = tan(sx)/cos(sy) * y - tan(sy) * (x - pad_x)``. So slope_x > 0 rises towards +y
  and slope_y > 0 descends towards +x.
- stairs_up / stairs_down: constant step length (tread, along x) and height (rise); the first riser is
  at x = pad_x and steps repeat to the end of the grid.
- random_stairs: every step's length and height drawn separately from the stairs distributions; each
  step goes up with probability ``random_stairs_p_up`` (default 0.5, i.e. up or down at random; set
  1.0 for monotonic stairs with random dimensions).
- squared_steps: per terrain, a max size S ~ U and max height Hm ~ U (Table II). The region x >= pad_x is
  tiled by an S x S grid (random phase along y); each tile holds one axis-aligned square block of side
  ``U(squares_min_size_frac*S, S)`` at a random position inside the tile, of height
  ``U(squares_min_height_frac*Hm, Hm)`` above the ground (z = 0 between blocks).

Normal parameters are sampled then *clipped* (not truncated) to the limits, so the bounds carry mass.
``extended=True`` uses Table II's last column instead (the OOD limits; they widen both ends).
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from mjx_loco.common import UsageError, check

FAMILIES = ("hills", "slopes", "stairs_up", "stairs_down", "random_stairs", "squared_steps")
# Paper III-F: the training set of terrains (stairs down is held out of training).
TRAIN_FAMILIES = ("hills", "slopes", "random_stairs", "squared_steps", "stairs_up")


def family_id(name: str) -> int:
    """Index of a family name in FAMILIES; UsageError for unknown names."""
    if name not in FAMILIES:
        raise UsageError(f"unknown terrain {name!r}; allowed: {', '.join(FAMILIES)}")
    return FAMILIES.index(name)


@dataclasses.dataclass(frozen=True)
class ParamSpec:
    """One row of Table II. `dist` is 'normal' (sample N(mean, std), then clip) or 'uniform' (U(lo, hi))."""
    dist: str
    mean: float | None
    std: float | None
    limits: tuple[float, float]
    ext_limits: tuple[float, float]

    def bounds(self, extended: bool) -> tuple[float, float]:
        return self.ext_limits if extended else self.limits


# Table II, verbatim. Units: metres, except octaves (count) and slopes (radians of tilt, our reading).
TABLE_II: dict[str, ParamSpec] = {
    "step_length": ParamSpec("normal", 0.4, 0.1, (0.3, 0.5), (0.25, 0.55)),
    "step_height": ParamSpec("normal", 0.15, 0.1, (0.05, 0.25), (0.025, 0.275)),
    "hills_amplitude": ParamSpec("uniform", None, None, (0.3, 0.4), (0.26, 0.44)),
    "hills_octaves": ParamSpec("normal", 10.0, 2.0, (5.0, 15.0), (3.5, 16.5)),
    "slope_x": ParamSpec("normal", 0.0, 0.1, (-0.2, 0.2), (-0.22, 0.22)),
    "slope_y": ParamSpec("normal", 0.0, 0.1, (-0.2, 0.2), (-0.22, 0.22)),
    "square_size": ParamSpec("uniform", None, None, (0.3, 0.5), (0.25, 0.55)),
    "square_height": ParamSpec("uniform", None, None, (0.15, 0.25), (0.125, 0.275)),
}


def limits(cfg: "TerrainConfig") -> dict[str, tuple[float, float]]:
    """The (min, max) of every Table II parameter under cfg.extended."""
    return {k: v.bounds(cfg.extended) for k, v in TABLE_II.items()}


@dataclasses.dataclass(frozen=True)
class TerrainConfig:
    """Grid shared by every env (static shapes) and generator settings. Lengths in metres."""
    x0: float = -1.5          # x of column 0
    y0: float = -2.0          # y of row 0
    res: float = 0.05         # vertex spacing (paper II-A: 5 cm)
    nx: int = 201             # columns (along x): 10 m
    ny: int = 81              # rows (along y): 4 m
    extended: bool = False    # Table II's last column (OOD limits)
    pad_x: float = 0.5        # flat start pad for x < pad_x
    pad_blend: float = 0.5    # smoothstep length of hills/slopes after the pad
    z_min: float = -4.0       # fixed hfield range; heights are clipped to it
    z_max: float = 4.0
    hfield_base: float = 0.1  # MuJoCo hfield base thickness below z_min
    hills_wavelength: float = 4.0      # octave 0
    hills_min_wavelength: float = 0.2  # octave 16 (the finest the ext limit 16.5 reaches)
    hills_persistence: float = 0.8     # amplitude ratio between octaves
    random_stairs_p_up: float = 0.5
    squares_min_size_frac: float = 0.5
    squares_min_height_frac: float = 0.0

    @property
    def x_max(self) -> float:
        return self.x0 + (self.nx - 1) * self.res

    @property
    def y_max(self) -> float:
        return self.y0 + (self.ny - 1) * self.res


def check_config(cfg: TerrainConfig) -> None:
    check(cfg.nx >= 2 and cfg.ny >= 2, f"terrain grid {cfg.ny}x{cfg.nx} too small; need nx, ny >= 2")
    check(cfg.res > 0, f"terrain res {cfg.res} must be > 0")
    check(cfg.z_max > cfg.z_min, f"terrain z range [{cfg.z_min}, {cfg.z_max}] is empty; need z_max > z_min")
    check(cfg.x0 <= cfg.pad_x < cfg.x_max, f"pad_x {cfg.pad_x} outside the grid [{cfg.x0}, {cfg.x_max})")
    check(cfg.pad_blend > 0, f"pad_blend {cfg.pad_blend} must be > 0")
    check(0.0 <= cfg.random_stairs_p_up <= 1.0, f"random_stairs_p_up {cfg.random_stairs_p_up} not in [0, 1]")
    check(0.0 < cfg.squares_min_size_frac <= 1.0, f"squares_min_size_frac {cfg.squares_min_size_frac} not in (0, 1]")
    check(0.0 <= cfg.squares_min_height_frac <= 1.0,
          f"squares_min_height_frac {cfg.squares_min_height_frac} not in [0, 1]")
    check(0 < cfg.hills_min_wavelength < cfg.hills_wavelength,
          "need 0 < hills_min_wavelength < hills_wavelength")


def grid_xy(cfg: TerrainConfig) -> tuple[np.ndarray, np.ndarray]:
    """Vertex coordinates: xs (nx,), ys (ny,) float32, computed in float64 (so 0.5 is exactly 0.5)."""
    xs = cfg.x0 + np.arange(cfg.nx, dtype=np.float64) * cfg.res
    ys = cfg.y0 + np.arange(cfg.ny, dtype=np.float64) * cfg.res
    return xs.astype(np.float32), ys.astype(np.float32)


# ---------------------------------------------------------------- static sizes (same for extended or not)

_N_OCTAVES = int(math.ceil(TABLE_II["hills_octaves"].ext_limits[1]))  # 17: octaves 0..16


def _n_steps(cfg: TerrainConfig) -> int:
    """Most steps that fit between pad_x and the grid end (shortest step of either limit set)."""
    return int(math.ceil((cfg.x_max - cfg.pad_x) / TABLE_II["step_length"].ext_limits[0])) + 1


def _n_tiles(cfg: TerrainConfig) -> tuple[int, int]:
    s = TABLE_II["square_size"].ext_limits[0]
    return (int(math.ceil((cfg.y_max - cfg.y0) / s)) + 2, int(math.ceil((cfg.x_max - cfg.pad_x) / s)) + 1)


def lacunarity(cfg: TerrainConfig) -> float:
    """Wavelength ratio between hills octaves, so octave 16 sits at hills_min_wavelength."""
    return (cfg.hills_wavelength / cfg.hills_min_wavelength) ** (1.0 / (_N_OCTAVES - 1))


# ---------------------------------------------------------------- parameters

@flax.struct.dataclass
class TerrainParams:
    """All random draws of one terrain (every field is drawn whatever the family; render uses its own).

    Shapes: scalars (), steps (S,), tiles (TY, TX) / (TY, TX, 2), noise_offset (17, 2); see _n_steps/_n_tiles.
    """
    family: jax.Array            # () int32, index into FAMILIES
    hills_amplitude: jax.Array   # () m, max |h|
    hills_octaves: jax.Array     # () real-valued octave count
    noise_seed: jax.Array        # () uint32
    noise_offset: jax.Array      # (17, 2) lattice offsets per octave, in [0, 1)
    slope_x: jax.Array           # () rad, tilt about +x
    slope_y: jax.Array           # () rad, tilt about +y
    step_length: jax.Array       # () m (stairs up/down)
    step_height: jax.Array       # () m
    steps_length: jax.Array      # (S,) m (random stairs, each drawn separately)
    steps_height: jax.Array      # (S,) m, >= 0
    steps_sign: jax.Array        # (S,) +1 up / -1 down
    square_size: jax.Array       # () m, max side S
    square_height: jax.Array     # () m, max height Hm
    tile_size_frac: jax.Array    # (TY, TX) side / S in [squares_min_size_frac, 1]
    tile_pos: jax.Array          # (TY, TX, 2) position of the block in the free part of its tile, in [0, 1)
    tile_height_frac: jax.Array  # (TY, TX) height / Hm in [squares_min_height_frac, 1]
    tile_phase_y: jax.Array      # () tile-grid phase along y, in [0, 1)


def _clip_or_scale(name: str, cfg: TerrainConfig, z: jax.Array, u: jax.Array) -> jax.Array:
    """Table II draw from a standard normal z (normal rows: sample then clip) or a U(0,1) u (uniform rows)."""
    spec = TABLE_II[name]
    lo, hi = spec.bounds(cfg.extended)
    if spec.dist == "uniform":
        return lo + (hi - lo) * u
    return jnp.clip(spec.mean + spec.std * z, lo, hi)


def sample_params(key: jax.Array, family: Any, cfg: TerrainConfig = TerrainConfig()) -> TerrainParams:
    """Draw a terrain's parameters (Table II). `family`: a name, an int or a traced int32 index into FAMILIES.

    Three random calls in all (one normal, one uniform, one bits vector), sliced: threefry is slow to
    compile, so fewer, larger draws keep the jitted dataset/env programs quick to build.
    """
    f = _static_family(family)
    family = f if f is not None else family
    ns = _n_steps(cfg)
    ty, tx = _n_tiles(cfg)
    nt = ty * tx
    kz, ku, kb = jax.random.split(key, 3)
    z = jax.random.normal(kz, (5 + 2 * ns,), jnp.float32)
    u = jax.random.uniform(ku, (4 + 2 * _N_OCTAVES + ns + 4 * nt,), jnp.float32)
    o = np.cumsum([0, 4, 2 * _N_OCTAVES, ns, nt, 2 * nt, nt])
    us = [u[o[i]:o[i + 1]] for i in range(len(o) - 1)]
    u4, u_off, u_sign, u_frac, u_pos, u_hgt = us
    z_steps_len, z_steps_hgt = z[5:5 + ns], z[5 + ns:]
    return TerrainParams(
        family=jnp.asarray(family, jnp.int32),
        hills_amplitude=_clip_or_scale("hills_amplitude", cfg, None, u4[0]),
        hills_octaves=_clip_or_scale("hills_octaves", cfg, z[0], None),
        noise_seed=jax.random.bits(kb, (), jnp.uint32),
        noise_offset=u_off.reshape(_N_OCTAVES, 2),
        slope_x=_clip_or_scale("slope_x", cfg, z[1], None),
        slope_y=_clip_or_scale("slope_y", cfg, z[2], None),
        step_length=_clip_or_scale("step_length", cfg, z[3], None),
        step_height=_clip_or_scale("step_height", cfg, z[4], None),
        steps_length=_clip_or_scale("step_length", cfg, z_steps_len, None),
        steps_height=_clip_or_scale("step_height", cfg, z_steps_hgt, None),
        steps_sign=jnp.where(u_sign < cfg.random_stairs_p_up, 1.0, -1.0),
        square_size=_clip_or_scale("square_size", cfg, None, u4[1]),
        square_height=_clip_or_scale("square_height", cfg, None, u4[2]),
        tile_size_frac=(cfg.squares_min_size_frac + (1 - cfg.squares_min_size_frac) * u_frac).reshape(ty, tx),
        tile_pos=u_pos.reshape(ty, tx, 2),
        tile_height_frac=(cfg.squares_min_height_frac + (1 - cfg.squares_min_height_frac) * u_hgt).reshape(ty, tx),
        tile_phase_y=u4[3],
    )


# ---------------------------------------------------------------- rendering, one function per family

def _smoothstep(t):
    t = jnp.clip(t, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _ramp(xs, cfg):
    """(nx,) 0 on the pad, smoothstep up to 1 at pad_x + pad_blend."""
    return _smoothstep((xs - cfg.pad_x) / cfg.pad_blend)


def _mix(h):
    """32-bit integer finaliser (murmur3 fmix32)."""
    h = h ^ (h >> 16)
    h = h * jnp.uint32(0x85EBCA6B)
    h = h ^ (h >> 13)
    h = h * jnp.uint32(0xC2B2AE35)
    return h ^ (h >> 16)


def _u32(i):
    return lax.bitcast_convert_type(i.astype(jnp.int32), jnp.uint32)


def _perlin(xs, ys, wavelength, seed, offset):
    """2-D Perlin gradient noise on the grid: (ny, nx), roughly in [-0.7, 0.7], zero mean.

    Gradients come from a hash of the lattice corner and `seed` (uint32), so no lattice array is stored.
    """
    u = xs / wavelength + offset[0]
    v = ys / wavelength + offset[1]
    iu, iv = jnp.floor(u), jnp.floor(v)
    fu, fv = (u - iu)[None, :], (v - iv)[:, None]
    iu, iv = iu.astype(jnp.int32), iv.astype(jnp.int32)

    def grad_dot(du, dv):
        hx = _mix(_u32(iu + du) * jnp.uint32(0x27D4EB2D) ^ seed)        # (nx,)
        hy = _mix(_u32(iv + dv) * jnp.uint32(0x165667B1) + jnp.uint32(0x9E3779B9))  # (ny,)
        h = _mix(hx[None, :] ^ hy[:, None])                                # (ny, nx)
        gx = (h & jnp.uint32(0xFFFF)).astype(jnp.float32) * (2.0 / 65535.0) - 1.0
        gy = (h >> 16).astype(jnp.float32) * (2.0 / 65535.0) - 1.0
        return gx * (fu - du) + gy * (fv - dv)

    su, sv = fu * fu * fu * (fu * (fu * 6 - 15) + 10), fv * fv * fv * (fv * (fv * 6 - 15) + 10)
    n0 = grad_dot(0, 0) * (1 - su) + grad_dot(1, 0) * su
    n1 = grad_dot(0, 1) * (1 - su) + grad_dot(1, 1) * su
    return n0 * (1 - sv) + n1 * sv


def hills_noise(p: TerrainParams, cfg: TerrainConfig) -> jax.Array:
    """Un-normalised fractal noise (ny, nx) with fractional octave weights (see module docstring)."""
    xs, ys = grid_xy(cfg)
    lac = lacunarity(cfg)
    k = np.arange(_N_OCTAVES)
    wavelength = jnp.asarray(cfg.hills_wavelength / lac ** k, jnp.float32)
    gain = jnp.asarray(cfg.hills_persistence ** k, jnp.float32)
    salt = jnp.asarray((k * 0x9E3779B9) & 0xFFFFFFFF, jnp.uint32)

    def octave(total, xs_k):  # a scan, not an unrolled loop: 17x smaller program to compile
        kk, lam, g, sa, off = xs_k
        w = jnp.clip(p.hills_octaves - kk, 0.0, 1.0) * g
        return total + w * _perlin(xs, ys, lam, p.noise_seed + sa, off), None

    total, _ = lax.scan(octave, jnp.zeros((cfg.ny, cfg.nx), jnp.float32),
                        (jnp.asarray(k, jnp.float32), wavelength, gain, salt, p.noise_offset))
    return total


def _hills(p, cfg):
    xs, _ = grid_xy(cfg)
    n = hills_noise(p, cfg) * _ramp(xs, cfg)[None, :]
    return p.hills_amplitude * n / jnp.maximum(jnp.max(jnp.abs(n)), 1e-9)


def slope_plane(xs, ys, slope_x, slope_y, pad_x):
    """Exact rotated plane (see module docstring); broadcasts xs (..., nx) against ys (..., ny, 1)."""
    return jnp.tan(slope_x) / jnp.cos(slope_y) * ys - jnp.tan(slope_y) * (xs - pad_x)


def _slopes(p, cfg):
    xs, ys = grid_xy(cfg)
    plane = slope_plane(xs[None, :], ys[:, None], p.slope_x, p.slope_y, cfg.pad_x)
    return plane * _ramp(xs, cfg)[None, :]


def _stairs_profile(xs, lengths, dh, pad_x):
    """Height along x (nx,) of steps with treads `lengths` (S,) and rises `dh` (S,); first riser at pad_x."""
    edges = pad_x + jnp.concatenate([jnp.zeros((1,), jnp.float32), jnp.cumsum(lengths)[:-1]])  # (S,)
    return jnp.sum(jnp.where(xs[:, None] >= edges[None, :], dh[None, :], 0.0), axis=1)


def _stairs(p, cfg, sign):
    xs, _ = grid_xy(cfg)
    ns = _n_steps(cfg)
    prof = _stairs_profile(xs, jnp.full((ns,), p.step_length), jnp.full((ns,), sign * p.step_height), cfg.pad_x)
    return jnp.broadcast_to(prof[None, :], (cfg.ny, cfg.nx))


def _random_stairs(p, cfg):
    xs, _ = grid_xy(cfg)
    prof = _stairs_profile(xs, p.steps_length, p.steps_sign * p.steps_height, cfg.pad_x)
    return jnp.broadcast_to(prof[None, :], (cfg.ny, cfg.nx))


def _squared_steps(p, cfg):
    xs, ys = grid_xy(cfg)
    nty, ntx = _n_tiles(cfg)
    s = p.square_size
    u = (xs - cfg.pad_x) / s                      # (nx,) tile units along x, 0 at the pad edge
    v = (ys - cfg.y0) / s + p.tile_phase_y        # (ny,)
    tx = jnp.clip(jnp.floor(u), 0, ntx - 1).astype(jnp.int32)
    ty = jnp.clip(jnp.floor(v), 0, nty - 1).astype(jnp.int32)
    fu, fv = (u - jnp.floor(u))[None, :], (v - jnp.floor(v))[:, None]
    frac = p.tile_size_frac[ty[:, None], tx[None, :]]          # (ny, nx)
    pos = p.tile_pos[ty[:, None], tx[None, :]]                 # (ny, nx, 2)
    ax, ay = pos[..., 0] * (1 - frac), pos[..., 1] * (1 - frac)
    inside = (fu >= ax) & (fu < ax + frac) & (fv >= ay) & (fv < ay + frac) & (xs >= cfg.pad_x)[None, :]
    return jnp.where(inside, p.tile_height_frac[ty[:, None], tx[None, :]] * p.square_height, 0.0)


_RENDER = (
    _hills,
    _slopes,
    lambda p, c: _stairs(p, c, 1.0),
    lambda p, c: _stairs(p, c, -1.0),
    _random_stairs,
    _squared_steps,
)
assert len(_RENDER) == len(FAMILIES)


def _static_family(family) -> int | None:
    if isinstance(family, (int, np.integer)) and not isinstance(family, bool):
        check(0 <= int(family) < len(FAMILIES), f"family id {family} out of range; allowed: 0..{len(FAMILIES) - 1}")
        return int(family)
    if isinstance(family, str):
        return family_id(family)
    return None


def render(p: TerrainParams, cfg: TerrainConfig = TerrainConfig(), family: Any = None) -> jax.Array:
    """Heights (ny, nx) float32 of params p. `family` (int/name) picks the branch statically;
    None uses p.family through lax.switch (under vmap with per-env families every branch is evaluated)."""
    check_config(cfg)
    f = _static_family(family) if family is not None else None
    if f is not None:
        h = _RENDER[f](p, cfg)
    else:
        h = lax.switch(jnp.clip(p.family, 0, len(FAMILIES) - 1), [lambda q, r=r: r(q, cfg) for r in _RENDER], p)
    return jnp.clip(h, cfg.z_min, cfg.z_max).astype(jnp.float32)


def generate(key: jax.Array, family: Any, cfg: TerrainConfig = TerrainConfig()) -> jax.Array:
    """Terrain (ny, nx) float32 heights in metres from a PRNG key. `family`: name, int, or traced int32.

    The same key and family always give the same terrain.
    """
    f = _static_family(family)
    p = sample_params(key, f if f is not None else family, cfg)
    return render(p, cfg, f)


def generate_batch(keys: jax.Array, family_ids: jax.Array, cfg: TerrainConfig = TerrainConfig()) -> jax.Array:
    """(B, ny, nx) terrains from keys (B, 2) and per-terrain family ids (B,) int32. jit-able, cfg static.

    With mixed families every branch runs for every terrain (lax.switch under vmap); the dearest is hills.
    """
    return jax.vmap(lambda k, f: generate(k, f, cfg))(keys, jnp.asarray(family_ids, jnp.int32))


# ---------------------------------------------------------------- MuJoCo hfield

def hfield_spec(cfg: TerrainConfig = TerrainConfig()) -> dict:
    """What MuJoCo needs so that hfield vertex (row iy, col ix) lies at (x0 + ix*res, y0 + iy*res).

    MuJoCo spreads ncol vertices over [-rx, rx] and nrow over [-ry, ry] about the geom position, with
    vertex height pos_z + data * size[2]; data row 0 is at -ry. Hence rx = (nx-1)*res/2, the geom at the
    grid centre and z = z_min, size[2] = z_max - z_min, and data = (h - z_min) / (z_max - z_min).
    Returns nrow, ncol, size (rx, ry, z_top, base) and pos (x, y, z) of the hfield geom.
    """
    check_config(cfg)
    rx = (cfg.nx - 1) * cfg.res / 2.0
    ry = (cfg.ny - 1) * cfg.res / 2.0
    return {
        "nrow": cfg.ny,
        "ncol": cfg.nx,
        "size": (rx, ry, cfg.z_max - cfg.z_min, cfg.hfield_base),
        "pos": (cfg.x0 + rx, cfg.y0 + ry, cfg.z_min),
    }


def hfield_xml(cfg: TerrainConfig = TerrainConfig(), name: str = "terrain") -> tuple[str, str]:
    """MJCF snippets (asset, geom) for the terrain hfield; put the first in <asset>, the second in <worldbody>."""
    s = hfield_spec(cfg)
    size = " ".join(f"{v:.9g}" for v in s["size"])
    pos = " ".join(f"{v:.9g}" for v in s["pos"])
    return (f'<hfield name="{name}" nrow="{s["nrow"]}" ncol="{s["ncol"]}" size="{size}"/>',
            f'<geom name="{name}" type="hfield" hfield="{name}" pos="{pos}"/>')


def to_hfield_data(h: jax.Array, cfg: TerrainConfig = TerrainConfig()) -> jax.Array:
    """Heights (..., ny, nx) in metres -> MuJoCo hfield_data (..., ny*nx) in [0, 1], row-major (row = y).

    Uses the fixed range [z_min, z_max] of cfg, so every env's data has one static size and scale.
    """
    h = jnp.asarray(h, jnp.float32)
    flat = h.reshape(h.shape[:-2] + (cfg.ny * cfg.nx,))
    return jnp.clip((flat - cfg.z_min) / (cfg.z_max - cfg.z_min), 0.0, 1.0)
