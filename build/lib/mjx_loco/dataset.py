"""Kinematic collection of the height-map dataset (paper II-A), generated on the device and cached.

Paper II-A: with no walking policy yet, a virtual base is moved over random terrains with randomly
sampled velocities, its height following N(0.92, 0.1), and the local height map is recorded;
60,000 maps per terrain type, 360,000 in all.

Our reading, per trajectory (one fresh terrain each, one family per trajectory):
- start (x, y) uniform in the largest box that keeps every map point of the whole trajectory inside
  the terrain grid (``start_box``), start yaw ~ U(yaw0), and constant body-frame velocity
  vx ~ U(vx), vy ~ U(vy), yaw rate ~ U(yaw_rate), integrated with explicit Euler at ``dt``
  (default 1/33 s, the policy rate of paper III-F), so consecutive maps are consecutive policy steps;
- base height ~ N(0.92, 0.1), drawn once per trajectory and measured from the terrain under the base
  (bilinear at the base's (x, y)): on stairs an absolute height is meaningless. The map values are
  terrain minus base z (heightmap.py), so a flat cell reads -base_height.

Storage: ``maps (n_traj, T, rows, cols)`` (float32 by default), ``labels (n_traj,)`` int32 indices into
terrain.FAMILIES (not into cfg.families), ``base_height (n_traj,)``, ``base_pose (n_traj, T, 4)``.
Trajectories are grouped by family in cfg.families order. ``flat_maps()`` gives (N, rows, cols), N = n_traj * T, and
``history_windows(n)`` the n consecutive maps ending at each step t >= n-1 of each trajectory.

Cache: ``load_or_generate`` stores an .npz under cache_dir named by a hash of the generating config
(config_to_dict minus the fields that don't change the data: history, chunk_traj) and DATASET_VERSION.
A cache file that can't be read, or whose stored config differs, is reported on stderr and regenerated
(overwritten).
"""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import os
import sys
import time
from functools import partial
from pathlib import Path
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from mjx_loco import heightmap as hm
from mjx_loco import terrain as tr
from mjx_loco.common import Progress, UsageError, check, cli_main, config_to_dict, write_json

# Bump when the generator changes in a way that changes the data for the same config.
DATASET_VERSION = 1
_NOT_HASHED = ("history", "chunk_traj")


@dataclasses.dataclass(frozen=True)
class DatasetConfig:
    """Paper II-A defaults: 60k maps per family over the 6 families, base height N(0.92, 0.1)."""
    maps_per_family: int = 60000
    families: tuple[str, ...] = tr.FAMILIES
    traj_len: int = 20                    # maps per trajectory (consecutive policy steps)
    history: int = 4                      # default n of history_windows (paper II-D: n = 4)
    seed: int = 0
    extended: bool = False                # Table II ext limits (also on if terrain.extended)
    terrain: tr.TerrainConfig = dataclasses.field(default_factory=tr.TerrainConfig)
    heightmap: hm.HeightMapConfig = dataclasses.field(default_factory=hm.HeightMapConfig)
    dt: float = 1.0 / 33.0                # s between maps (policy at 33 Hz, paper III-F)
    base_height: tuple[float, float] = (0.92, 0.1)   # (mean, std) m above the terrain under the base
    vx: tuple[float, float] = (0.0, 0.6)             # m/s, body frame, uniform range
    vy: tuple[float, float] = (-0.2, 0.2)            # m/s
    yaw_rate: tuple[float, float] = (-0.3, 0.3)      # rad/s
    yaw0: tuple[float, float] = (-0.3, 0.3)          # rad, start heading
    chunk_traj: int = 1024                # trajectories per jitted call (memory knob, not hashed)
    dtype: str = "float32"                # storage dtype of maps: float32 | float16

    def terrain_config(self) -> tr.TerrainConfig:
        return dataclasses.replace(self.terrain, extended=self.extended or self.terrain.extended)

    @property
    def n_traj_per_family(self) -> int:
        return self.maps_per_family // self.traj_len


def start_box(cfg: DatasetConfig) -> tuple[tuple[float, float], tuple[float, float]]:
    """((x_lo, x_hi), (y_lo, y_hi)) of start positions keeping every map point of a trajectory in the grid."""
    t, h = cfg.terrain, cfg.heightmap
    dur = (cfg.traj_len - 1) * cfg.dt
    psi = max(abs(cfg.yaw0[0]), abs(cfg.yaw0[1])) + max(abs(cfg.yaw_rate[0]), abs(cfg.yaw_rate[1])) * dur
    travel = math.hypot(max(abs(cfg.vx[0]), abs(cfg.vx[1])), max(abs(cfg.vy[0]), abs(cfg.vy[1]))) * dur
    f = np.array([0.0, h.x_start, h.x_start + h.cols * h.res])
    lat = np.array([0.0, -h.rows * h.res / 2, h.rows * h.res / 2])
    ff, ll = [a.ravel() for a in np.meshgrid(f, lat)]
    yaw = np.linspace(-psi, psi, 2001)[:, None]
    ox = ff * np.cos(yaw) - ll * np.sin(yaw)
    oy = ff * np.sin(yaw) + ll * np.cos(yaw)
    m = 1e-3 + travel  # 1 mm covers the yaw sampling
    box = ((t.x0 - ox.min() + m, t.x_max - ox.max() - m), (t.y0 - oy.min() + m, t.y_max - oy.max() - m))
    check(box[0][0] <= box[0][1] and box[1][0] <= box[1][1],
          f"no start position keeps the maps inside the {t.x_max - t.x0:g} x {t.y_max - t.y0:g} m terrain "
          f"(max yaw {psi:.2f} rad, travel {travel:.2f} m); shrink yaw0/yaw_rate/velocities/traj_len or enlarge the grid")
    return box


def check_config(cfg: DatasetConfig) -> None:
    """UsageError (one line) for any bad field."""
    check(len(cfg.families) > 0, "dataset families is empty; allowed: " + ", ".join(tr.FAMILIES))
    for name in cfg.families:
        tr.family_id(name)
    check(len(set(cfg.families)) == len(cfg.families), f"duplicate families in {cfg.families}")
    check(cfg.traj_len >= 1, f"traj_len {cfg.traj_len} must be >= 1")
    check(cfg.maps_per_family >= 1 and cfg.maps_per_family % cfg.traj_len == 0,
          f"maps_per_family {cfg.maps_per_family} must be a positive multiple of traj_len {cfg.traj_len}")
    check(1 <= cfg.history <= cfg.traj_len, f"history n {cfg.history} must be in [1, traj_len={cfg.traj_len}]")
    check(cfg.dt > 0, f"dt {cfg.dt} must be > 0")
    check(0 <= cfg.seed < 2**32, f"seed {cfg.seed} must be in [0, 2**32)")
    check(cfg.chunk_traj >= 1, f"chunk_traj {cfg.chunk_traj} must be >= 1")
    check(cfg.dtype in ("float32", "float16"), f"dtype {cfg.dtype!r} not allowed; allowed: float32, float16")
    check(cfg.base_height[1] >= 0, f"base_height std {cfg.base_height[1]} must be >= 0")
    for name in ("vx", "vy", "yaw_rate", "yaw0"):
        lo, hi = getattr(cfg, name)
        check(lo <= hi, f"{name} range ({lo}, {hi}) is empty; need min <= max")
    tr.check_config(cfg.terrain)
    hm.check_config(cfg.heightmap)
    start_box(cfg)


# ---------------------------------------------------------------- generation (device, jitted)

def _trajectory(key, family, cfg: DatasetConfig, box):
    """One trajectory: maps (T, rows, cols) float32, base height above terrain (), pose (T, 4) [x, y, z, yaw]."""
    tcfg = cfg.terrain_config()
    kt, kx, ky, kyaw, kv, kw, kh = jax.random.split(key, 7)
    terrain = tr.render(tr.sample_params(kt, family, tcfg), tcfg)  # lax.switch on an unbatched family
    p0 = jnp.stack([jax.random.uniform(kx, (), jnp.float32, *box[0]),
                    jax.random.uniform(ky, (), jnp.float32, *box[1])])
    yaw0 = jax.random.uniform(kyaw, (), jnp.float32, *cfg.yaw0)
    lo = jnp.array([cfg.vx[0], cfg.vy[0]], jnp.float32)
    hi = jnp.array([cfg.vx[1], cfg.vy[1]], jnp.float32)
    v = jax.random.uniform(kv, (2,), jnp.float32, lo, hi)         # body-frame (vx, vy)
    w = jax.random.uniform(kw, (), jnp.float32, *cfg.yaw_rate)
    hb = cfg.base_height[0] + cfg.base_height[1] * jax.random.normal(kh, (), jnp.float32)
    yaw = yaw0 + w * cfg.dt * jnp.arange(cfg.traj_len, dtype=jnp.float32)              # (T,)
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    vw = jnp.stack([c * v[0] - s * v[1], s * v[0] + c * v[1]], axis=-1)                # (T, 2) world
    pos = p0 + jnp.concatenate([jnp.zeros((1, 2)), jnp.cumsum(vw[:-1] * cfg.dt, axis=0)])  # explicit Euler
    bz = hm.sample_points(terrain, tcfg, pos) + hb                                       # (T,)
    base = jnp.concatenate([pos, bz[:, None]], axis=-1)
    maps = jax.vmap(lambda b, y: hm.sample(terrain, tcfg, b, y, cfg.heightmap))(base, yaw)
    return maps, hb, jnp.concatenate([base, yaw[:, None]], axis=-1)


@partial(jax.jit, static_argnums=(0, 1))
def _chunk(cfg: DatasetConfig, n: int, seed: jax.Array, family: jax.Array, start: jax.Array):
    """Trajectories start..start+n-1 of one family: maps (n, T, rows, cols), base_height (n,), pose (n, T, 4)."""
    box = start_box(cfg)
    kf = jax.random.fold_in(jax.random.PRNGKey(seed), family)
    keys = jax.vmap(lambda i: jax.random.fold_in(kf, i))(start + jnp.arange(n))
    maps, hb, pose = jax.vmap(lambda k: _trajectory(k, family, cfg, box))(keys)
    return maps.astype(jnp.dtype(cfg.dtype)), hb, pose


def _chunk_cfg(cfg: DatasetConfig) -> DatasetConfig:
    """The part of cfg the jitted chunk depends on statically (seed, family, counts are traced/looped)."""
    return dataclasses.replace(cfg, history=1, chunk_traj=1, maps_per_family=cfg.traj_len, seed=0,
                               families=tr.FAMILIES)


@dataclasses.dataclass
class Dataset:
    """Height-map trajectories. Arrays are numpy (host) unless generated with to_host=False (jax).

    maps (n_traj, T, rows, cols); labels (n_traj,) int32 FAMILIES ids; base_height (n_traj,) m above the
    terrain under the base; base_pose (n_traj, T, 4) world [x, y, z, yaw] of the base at each map.
    """
    maps: np.ndarray
    labels: np.ndarray
    base_height: np.ndarray
    base_pose: np.ndarray
    config: DatasetConfig | None = None

    @property
    def n_traj(self) -> int:
        return int(self.maps.shape[0])

    @property
    def traj_len(self) -> int:
        return int(self.maps.shape[1])

    def __len__(self) -> int:
        return self.n_traj * self.traj_len

    def flat_maps(self):
        """(maps (N, rows, cols), labels (N,)), N = n_traj * T; map i is step i % T of trajectory i // T."""
        m = self.maps.reshape((-1,) + tuple(self.maps.shape[2:]))
        return m, np.repeat(np.asarray(self.labels), self.traj_len)

    def window_indices(self, n: int | None = None) -> np.ndarray:
        """(W, n) int32 indices into flat_maps: row j*(T-n+1)+s holds maps s..s+n-1 of trajectory j (oldest first).

        W = n_traj * (T - n + 1). Gather windows cheaply on either backend with ``flat[idx]``.
        """
        n = self._n(n)
        span = self.traj_len - n + 1
        first = (np.arange(self.n_traj)[:, None] * self.traj_len + np.arange(span)[None, :]).reshape(-1)
        return (first[:, None] + np.arange(n)[None, :]).astype(np.int32)

    def history_windows(self, n: int | None = None):
        """(windows (W, n, rows, cols), labels (W,)): n consecutive maps, the last one the newest.

        Materialises W*n maps; for big n prefer window_indices and gather per batch.
        """
        idx = self.window_indices(n)
        flat, _ = self.flat_maps()
        labels = np.repeat(np.asarray(self.labels), self.traj_len - idx.shape[1] + 1)
        return flat[idx], labels

    def subset(self, traj: np.ndarray) -> "Dataset":
        traj = np.asarray(traj)
        return Dataset(self.maps[traj], np.asarray(self.labels)[traj], np.asarray(self.base_height)[traj],
                       self.base_pose[traj], self.config)

    def to_host(self) -> "Dataset":
        return Dataset(np.asarray(self.maps), np.asarray(self.labels), np.asarray(self.base_height),
                       np.asarray(self.base_pose), self.config)

    def _n(self, n: int | None) -> int:
        n = (self.config.history if self.config is not None else 1) if n is None else int(n)
        check(1 <= n <= self.traj_len, f"history n {n} must be in [1, traj_len={self.traj_len}]")
        return n


def generate(cfg: DatasetConfig = DatasetConfig(), *, to_host: bool = True, progress: bool = True) -> Dataset:
    """Generate the dataset on the default device in ceil(n_traj/chunk_traj) jitted calls per family.

    Trajectory j of family f uses key fold_in(fold_in(PRNGKey(seed), f), j): chunking doesn't change the data.
    """
    check_config(cfg)
    ccfg = _chunk_cfg(cfg)
    nf, T = cfg.n_traj_per_family, cfg.traj_len
    B = min(cfg.chunk_traj, nf)
    jobs = [(tr.family_id(name), s) for name in cfg.families for s in range(0, nf, B)]
    prog = Progress(len(jobs), "dataset", every_s=5.0) if progress else None
    out_maps, out_hb, out_pose = [], [], []
    pending = None

    def collect(res, take):
        m, h, q = res
        if to_host:
            m, h, q = np.asarray(m), np.asarray(h), np.asarray(q)
        out_maps.append(m[:take])
        out_hb.append(h[:take])
        out_pose.append(q[:take])

    for i, (fid, s) in enumerate(jobs):
        res = _chunk(ccfg, B, jnp.uint32(cfg.seed), jnp.int32(fid), jnp.int32(s))  # async dispatch: overlaps the copy below
        if pending is not None:
            collect(*pending)
            if prog:
                prog.update(i, f"({len(out_maps) * B * T} maps)")
        pending = (res, min(B, nf - s))
    collect(*pending)
    if prog:
        prog.update(len(jobs), f"({cfg.maps_per_family * len(cfg.families)} maps)", force=True)
    cat = np.concatenate if to_host else jnp.concatenate
    labels = np.repeat(np.array([tr.family_id(n) for n in cfg.families], np.int32), nf)
    return Dataset(cat(out_maps), labels, cat(out_hb), cat(out_pose), cfg)


def split(ds: Dataset, heldout_frac: float = 0.1, seed: int = 0) -> tuple[Dataset, Dataset]:
    """(train, held-out) by whole trajectories (so history windows never straddle), stratified by label."""
    check(0.0 <= heldout_frac < 1.0, f"heldout_frac {heldout_frac} must be in [0, 1)")
    rng = np.random.default_rng(seed)
    labels = np.asarray(ds.labels)
    train, held = [], []
    for lab in np.unique(labels):
        idx = rng.permutation(np.flatnonzero(labels == lab))
        k = int(round(heldout_frac * len(idx)))
        if heldout_frac > 0 and len(idx) > 1:
            k = min(max(k, 1), len(idx) - 1)
        held.append(idx[:k])
        train.append(idx[k:])
    return ds.subset(np.sort(np.concatenate(train))), ds.subset(np.sort(np.concatenate(held)))


# ---------------------------------------------------------------- cache

def cache_key(cfg: DatasetConfig) -> str:
    d = config_to_dict(cfg)
    for k in _NOT_HASHED:
        d.pop(k, None)
    d["_version"] = DATASET_VERSION
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


def cache_path(cfg: DatasetConfig, cache_dir: str | Path = "cache/datasets") -> Path:
    return Path(cache_dir) / f"dataset-{cache_key(cfg)}.npz"


class CacheError(UsageError):
    """A dataset file that can't be read or doesn't match its config."""


def save(ds: Dataset, path: str | Path) -> None:
    """Atomic .npz write (tmp + rename) with the generating config stored inside."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.name + ".tmp")
    cfg_json = json.dumps(config_to_dict(ds.config), sort_keys=True) if ds.config is not None else ""
    with open(tmp, "wb") as f:
        np.savez(f, maps=np.asarray(ds.maps), labels=np.asarray(ds.labels),
                 base_height=np.asarray(ds.base_height), base_pose=np.asarray(ds.base_pose),
                 config_json=np.array(cfg_json), version=np.array(DATASET_VERSION))
    os.replace(tmp, p)


def load(path: str | Path, cfg: DatasetConfig | None = None) -> Dataset:
    """Read a saved dataset; CacheError if unreadable, of another version, or (given cfg) another config."""
    p = Path(path)
    try:
        with np.load(p, allow_pickle=False) as z:
            version = int(z["version"])
            stored = str(z["config_json"])
            maps, labels, hb, pose = z["maps"], z["labels"], z["base_height"], z["base_pose"]
    except Exception as e:  # zip/format/key errors all mean the same thing here
        raise CacheError(f"dataset file {str(p)!r} is unreadable ({type(e).__name__}: {e})") from None
    if version != DATASET_VERSION:
        raise CacheError(f"dataset file {str(p)!r} has version {version}; expected {DATASET_VERSION}")
    if cfg is not None:
        want = json.dumps(config_to_dict(cfg), sort_keys=True)
        a, b = json.loads(stored or "{}"), json.loads(want)
        for k in _NOT_HASHED:
            a.pop(k, None), b.pop(k, None)
        if a != b:
            raise CacheError(f"dataset file {str(p)!r} was made by another config")
        n = cfg.n_traj_per_family * len(cfg.families)
        shape = (n, cfg.traj_len, cfg.heightmap.rows, cfg.heightmap.cols)
        if maps.shape != shape or labels.shape != (n,) or hb.shape != (n,) or pose.shape != (n, cfg.traj_len, 4):
            raise CacheError(f"dataset file {str(p)!r} has maps {maps.shape}; expected {shape}")
    return Dataset(maps, labels, hb, pose, cfg)


def load_or_generate(cfg: DatasetConfig = DatasetConfig(), cache_dir: str | Path = "cache/datasets",
                     *, progress: bool = True) -> Dataset:
    """The cached dataset for cfg, generating and saving it first if absent or corrupt (then regenerated)."""
    check_config(cfg)
    p = cache_path(cfg, cache_dir)
    if p.exists():
        try:
            ds = load(p, cfg)
            if progress:
                print(f"dataset: reusing {p} ({len(ds)} maps)", flush=True)
            return ds
        except CacheError as e:
            print(f"warning: {e}; regenerating it", file=sys.stderr, flush=True)
    if progress:
        print(f"dataset: generating {cfg.maps_per_family * len(cfg.families)} maps -> {p}", flush=True)
    ds = generate(cfg, progress=progress)
    save(ds, p)
    return ds


# ---------------------------------------------------------------- benchmark / CLI

def bench_generate(n_maps: int = 360_000, *, chunk_traj: int = 4096, traj_len: int = 20,
                   families: Sequence[str] = tr.FAMILIES, repeats: int = 2) -> dict:
    """Time generating n_maps (split evenly over families) on the default device.

    first_s includes compilation; device_s is the best warm run with the maps left on the device;
    host_s the best warm run including the copy to host numpy (what load_or_generate does, minus disk).
    """
    per = max(traj_len, (n_maps // len(families)) // traj_len * traj_len)
    cfg = DatasetConfig(maps_per_family=per, families=tuple(families), traj_len=traj_len, chunk_traj=chunk_traj)
    check_config(cfg)

    def run(to_host):
        t0 = time.perf_counter()
        ds = generate(cfg, to_host=to_host, progress=False)
        jax.block_until_ready(ds.maps)
        return time.perf_counter() - t0, ds

    first, ds = run(False)
    dev = min(run(False)[0] for _ in range(repeats))
    host = min(run(True)[0] for _ in range(repeats))
    n = len(ds)
    from mjx_loco._compat import versions
    return {"n_maps": n, "maps_per_family": per, "traj_len": traj_len, "chunk_traj": chunk_traj,
            "first_s": first, "device_s": dev, "host_s": host, "maps_per_s_device": n / dev,
            "finite": bool(np.isfinite(np.asarray(ds.maps[:, -1])).all()), **versions()}


def bench_env_side(n_envs: int = 4096, *, repeats: int = 3) -> dict:
    """What the env pays: one generate_batch of n_envs mixed-family terrains (reset) and one batched
    height-map sample of n_envs x 800 points (every policy step). Best of `repeats` warm runs, seconds."""
    tcfg, hcfg = tr.TerrainConfig(), hm.HeightMapConfig()
    keys = jax.random.split(jax.random.PRNGKey(0), n_envs)
    fam = jnp.arange(n_envs, dtype=jnp.int32) % len(tr.FAMILIES)
    gen = jax.jit(lambda k, f: tr.generate_batch(k, f, tcfg))
    pos = jnp.stack([jnp.linspace(0.0, 4.0, n_envs), jnp.zeros(n_envs), jnp.full(n_envs, 0.92)], axis=-1)
    yaw = jnp.linspace(-0.5, 0.5, n_envs)
    smp = jax.jit(lambda t, p, y: hm.sample_batch(t, tcfg, p, y, hcfg))

    def best(fn, *args):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        first = time.perf_counter() - t0
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(fn(*args))
            times.append(time.perf_counter() - t0)
        return out, first, min(times)

    terr, gen_first, gen_s = best(gen, keys, fam)
    _, smp_first, smp_s = best(smp, terr, pos, yaw)
    return {"n_envs": n_envs, "terrain_batch_first_s": gen_first, "terrain_batch_s": gen_s,
            "heightmap_first_s": smp_first, "heightmap_s": smp_s,
            "terrain_batch_bytes": int(terr.size * terr.dtype.itemsize)}


def _main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m mjx_loco.dataset", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    b = sub.add_parser("bench", help="time dataset generation; writes DIR/dataset_bench.json")
    b.add_argument("--maps", type=int, default=360_000)
    b.add_argument("--chunk", type=int, default=4096)
    b.add_argument("--traj-len", type=int, default=20)
    b.add_argument("--envs", type=int, default=4096, help="terrains / height maps for the env-side timing")
    b.add_argument("--out", default=None)
    g = sub.add_parser("generate", help="generate (or reuse) the cached dataset")
    g.add_argument("--maps-per-family", type=int, default=60000)
    g.add_argument("--extended", action="store_true")
    g.add_argument("--cache-dir", default="cache/datasets")
    a = ap.parse_args(argv)
    if a.cmd == "bench":
        check(a.maps >= 1, f"--maps {a.maps} must be >= 1")
        check(a.envs >= 1, f"--envs {a.envs} must be >= 1")
        r = bench_generate(a.maps, chunk_traj=a.chunk, traj_len=a.traj_len)
        r.update(bench_env_side(a.envs))
        if a.out:
            Path(a.out).mkdir(parents=True, exist_ok=True)
            write_json(Path(a.out) / "dataset_bench.json", r)
        print(f"{'what':<40} {'first_s':>8} {'warm_s':>8}   ({r['device']}, jax {r['jax']})")
        print(f"{'dataset ' + str(r['n_maps']) + ' maps (on device)':<40} {r['first_s']:>8.2f} {r['device_s']:>8.3f}")
        print(f"{'dataset ' + str(r['n_maps']) + ' maps (to host numpy)':<40} {'':>8} {r['host_s']:>8.3f}")
        print(f"{'generate_batch ' + str(a.envs) + ' terrains':<40} {r['terrain_batch_first_s']:>8.2f} "
              f"{r['terrain_batch_s']:>8.4f}")
        print(f"{'height maps ' + str(a.envs) + ' x 800 points':<40} {r['heightmap_first_s']:>8.2f} "
              f"{r['heightmap_s']:>8.5f}")
    else:
        ds = load_or_generate(DatasetConfig(maps_per_family=a.maps_per_family, extended=a.extended), a.cache_dir)
        m, lab = ds.flat_maps()
        print(f"{len(ds)} maps {tuple(m.shape)}, per family: "
              + ", ".join(f"{tr.FAMILIES[i]}={int((lab == i).sum())}" for i in np.unique(lab)))


main = cli_main(_main)

if __name__ == "__main__":
    sys.exit(main())
