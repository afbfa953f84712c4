"""Terrain families (Table II): parameter draws, analytic shapes, reproducibility, MuJoCo hfield contract."""
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mjx_loco import terrain as T
from mjx_loco.common import UsageError

CFG = T.TerrainConfig()
# Parameter statistics don't depend on the grid; a small grid keeps the per-step/per-tile arrays small.
STAT = T.TerrainConfig(x0=-0.5, y0=-0.5, nx=41, ny=21, pad_x=-0.5)
STAT_EXT = T.TerrainConfig(x0=-0.5, y0=-0.5, nx=41, ny=21, pad_x=-0.5, extended=True)
N_KEYS = 20000

# Table II, typed in again here so the test doesn't read the module's own copy.
TABLE = {
    "step_length": ("normal", 0.4, 0.1, (0.3, 0.5), (0.25, 0.55)),
    "step_height": ("normal", 0.15, 0.1, (0.05, 0.25), (0.025, 0.275)),
    "hills_amplitude": ("uniform", None, None, (0.3, 0.4), (0.26, 0.44)),
    "hills_octaves": ("normal", 10.0, 2.0, (5.0, 15.0), (3.5, 16.5)),
    "slope_x": ("normal", 0.0, 0.1, (-0.2, 0.2), (-0.22, 0.22)),
    "slope_y": ("normal", 0.0, 0.1, (-0.2, 0.2), (-0.22, 0.22)),
    "square_size": ("uniform", None, None, (0.3, 0.5), (0.25, 0.55)),
    "square_height": ("uniform", None, None, (0.15, 0.25), (0.125, 0.275)),
}


def _params(cfg, n=N_KEYS, seed=0):
    keys = jax.random.split(jax.random.PRNGKey(seed), n)
    return jax.tree.map(np.asarray, jax.jit(jax.vmap(lambda k: T.sample_params(k, 0, cfg)))(keys))


@pytest.fixture(scope="module")
def draws():
    return {False: _params(STAT), True: _params(STAT_EXT)}


def _phi(z):
    return math.exp(-z * z / 2) / math.sqrt(2 * math.pi)


def _Phi(z):
    return 0.5 * (1 + math.erf(z / math.sqrt(2)))


def clipped_normal_moments(mu, sd, a, b):
    """Mean and std of clip(N(mu, sd), a, b) (mass at the bounds), analytically."""
    al, be = (a - mu) / sd, (b - mu) / sd
    pin = _Phi(be) - _Phi(al)
    m1 = mu * pin + sd * (_phi(al) - _phi(be))
    m2 = (mu * mu + sd * sd) * pin + 2 * mu * sd * (_phi(al) - _phi(be)) + sd * sd * (al * _phi(al) - be * _phi(be))
    e1 = a * _Phi(al) + b * (1 - _Phi(be)) + m1
    e2 = a * a * _Phi(al) + b * b * (1 - _Phi(be)) + m2
    return e1, math.sqrt(e2 - e1 * e1)


def test_clipped_normal_reference_is_right():
    x = np.clip(np.random.default_rng(0).normal(0.4, 0.1, 2_000_000), 0.3, 0.5)
    m, s = clipped_normal_moments(0.4, 0.1, 0.3, 0.5)
    assert abs(x.mean() - m) < 2e-4 and abs(x.std() - s) < 2e-4


def test_family_names_and_unknown_name_error():
    assert T.FAMILIES == ("hills", "slopes", "stairs_up", "stairs_down", "random_stairs", "squared_steps")
    assert set(T.TRAIN_FAMILIES) == set(T.FAMILIES) - {"stairs_down"}
    assert [T.family_id(n) for n in T.FAMILIES] == list(range(6))
    with pytest.raises(UsageError) as e:
        T.family_id("stairs")
    msg = str(e.value)
    assert "\n" not in msg and "'stairs'" in msg and all(n in msg for n in T.FAMILIES)
    with pytest.raises(UsageError):
        T.generate(jax.random.PRNGKey(0), "lava", CFG)
    with pytest.raises(UsageError):
        T.generate(jax.random.PRNGKey(0), 6, CFG)


@pytest.mark.parametrize("extended", [False, True])
def test_every_draw_within_its_limits(draws, extended):
    p, cfg = draws[extended], (STAT_EXT if extended else STAT)
    for name, row in TABLE.items():
        lo, hi = row[4] if extended else row[3]
        x = getattr(p, name)
        assert x.min() >= np.float32(lo) and x.max() <= np.float32(hi), name
        if row[0] == "normal":  # clipping puts mass exactly on both bounds
            assert np.isclose(x.min(), lo) and np.isclose(x.max(), hi), name
    s_lo, s_hi = TABLE["step_length"][4 if extended else 3]
    h_lo, h_hi = TABLE["step_height"][4 if extended else 3]
    assert p.steps_length.min() >= np.float32(s_lo) and p.steps_length.max() <= np.float32(s_hi)
    assert p.steps_height.min() >= np.float32(h_lo) and p.steps_height.max() <= np.float32(h_hi)
    assert set(np.unique(p.steps_sign)) == {-1.0, 1.0}
    assert p.tile_size_frac.min() >= cfg.squares_min_size_frac and p.tile_size_frac.max() <= 1.0
    assert p.tile_height_frac.min() >= cfg.squares_min_height_frac and p.tile_height_frac.max() <= 1.0


@pytest.mark.parametrize("extended", [False, True])
def test_means_and_stds_match_table_ii(draws, extended):
    p = draws[extended]
    for name, (dist, mu, sd, lim, ext) in TABLE.items():
        lo, hi = ext if extended else lim
        x = getattr(p, name).astype(np.float64)
        if dist == "normal":
            m, s = clipped_normal_moments(mu, sd, lo, hi)
            # the bounds carry the clipped tails: P(x = lo) = Phi((lo - mu) / sd)
            assert abs(np.mean(x <= lo + 1e-6) - _Phi((lo - mu) / sd)) < 0.01, name
        else:
            m, s = (lo + hi) / 2, (hi - lo) / math.sqrt(12)
        se = s / math.sqrt(len(x))
        assert abs(x.mean() - m) < 5 * se, (name, x.mean(), m)
        assert abs(x.std() - s) < 0.03 * s, (name, x.std(), s)
    # per-step draws of random stairs follow the same distributions
    m, s = clipped_normal_moments(0.4, 0.1, *(TABLE["step_length"][4 if extended else 3]))
    assert abs(p.steps_length.mean() - m) < 2e-3 and abs(p.steps_length.std() - s) < 0.02 * s


def test_extended_switch_widens_exactly_table_ii_bounds(draws):
    for name, row in TABLE.items():
        assert T.limits(CFG)[name] == row[3]
        assert T.limits(T.TerrainConfig(extended=True))[name] == row[4]
        assert row[4][0] < row[3][0] and row[4][1] > row[3][1]  # Table II widens both ends
    # same key, same underlying normal draw: the two differ only where the default clip acted
    a, b = draws[False], draws[True]
    for name in ("step_length", "step_height", "hills_octaves", "slope_x", "slope_y"):
        lo, hi = TABLE[name][3]
        inside = (getattr(a, name) > lo + 1e-6) & (getattr(a, name) < hi - 1e-6)
        np.testing.assert_array_equal(getattr(a, name)[inside], getattr(b, name)[inside])
        assert (~inside).mean() > 0.01 and np.any(getattr(b, name)[~inside] != getattr(a, name)[~inside])


@pytest.mark.parametrize("family", T.FAMILIES)
def test_key_reproduces_terrain(family):
    k0, k1 = jax.random.PRNGKey(3), jax.random.PRNGKey(4)
    h0 = np.asarray(T.generate(k0, family, CFG))
    assert h0.shape == (CFG.ny, CFG.nx) and h0.dtype == np.float32 and np.isfinite(h0).all()
    np.testing.assert_array_equal(h0, np.asarray(T.generate(k0, family, CFG)))
    assert np.abs(h0 - np.asarray(T.generate(k1, family, CFG))).max() > 1e-3
    xs, _ = T.grid_xy(CFG)
    assert np.all(h0[:, xs < CFG.pad_x] == 0.0)  # flat start pad


def test_generate_batch_traced_families_match_static_and_scales_to_4096():
    keys = jax.random.split(jax.random.PRNGKey(1), 12)
    fam = jnp.arange(12) % 6
    hb = np.asarray(jax.jit(lambda k, f: T.generate_batch(k, f, CFG))(keys, fam))
    for i in range(12):
        np.testing.assert_allclose(hb[i], np.asarray(T.generate(keys[i], int(fam[i]), CFG)), atol=1e-6)
    small = T.TerrainConfig(x0=-0.5, y0=-0.5, nx=21, ny=11, pad_x=0.0)  # 4096 in one call, CPU-sized
    keys = jax.random.split(jax.random.PRNGKey(2), 4096)
    out = jax.jit(lambda k, f: T.generate_batch(k, f, small))(keys, jnp.arange(4096) % 6)
    assert out.shape == (4096, 11, 21) and bool(jnp.isfinite(out).all())


def _p(family, cfg=CFG, seed=0):
    return T.sample_params(jax.random.PRNGKey(seed), family, cfg)


def test_slopes_are_the_rotated_plane():
    p = _p("slopes", seed=5)
    h = np.asarray(T.render(p, CFG))
    ax, ay = float(p.slope_x), float(p.slope_y)
    cx, sx, cy, sy = math.cos(ax), math.sin(ax), math.cos(ay), math.sin(ay)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    n = ry @ rx @ np.array([0.0, 0.0, 1.0])  # normal of the tilted plane through (pad_x, 0, 0)
    xs, ys = np.meshgrid(*T.grid_xy(CFG))
    want = -(n[0] * (xs - CFG.pad_x) + n[1] * ys) / n[2]
    far = xs >= CFG.pad_x + CFG.pad_blend
    assert abs(ax) > 0.01 and abs(ay) > 0.01
    np.testing.assert_allclose(h[far], want[far], atol=2e-5)
    assert np.all(h[xs < CFG.pad_x] == 0)


@pytest.mark.parametrize("family,sign", [("stairs_up", 1.0), ("stairs_down", -1.0)])
def test_stairs_profile(family, sign):
    p = _p(family, seed=7)
    h = np.asarray(T.render(p, CFG))
    L, H = float(p.step_length), float(p.step_height)
    xs, _ = T.grid_xy(CFG)
    assert np.all(h == h[:1])  # constant along y
    k = np.floor((xs - CFG.pad_x) / L) + 1  # step number; 0 on the pad
    want = sign * H * np.maximum(k, 0)
    away = np.abs(((xs - CFG.pad_x) / L) - np.round((xs - CFG.pad_x) / L)) > 1e-3  # off the edges
    np.testing.assert_allclose(h[0, away], np.clip(want[away], CFG.z_min, CFG.z_max), atol=1e-5)


def test_random_stairs_steps_drawn_separately():
    p = _p("random_stairs", seed=11)
    h = np.asarray(T.render(p, CFG))[0]
    xs, _ = T.grid_xy(CFG)
    edges = CFG.pad_x + np.concatenate([[0.0], np.cumsum(np.asarray(p.steps_length))[:-1]])
    rises = np.asarray(p.steps_sign * p.steps_height)
    n_seen = 0
    for i, e in enumerate(edges):
        if e + 0.06 > xs[-1]:
            break
        before, after = h[np.searchsorted(xs, e - 1e-4) - 1], h[np.searchsorted(xs, e + 1e-4)]
        np.testing.assert_allclose(after - before, rises[i], atol=1e-5)
        n_seen += 1
    assert n_seen >= 10 and np.std(np.asarray(p.steps_length)[:n_seen]) > 0.01
    mag = np.abs(rises[:n_seen])
    inner = mag[(mag > 0.05 + 1e-6) & (mag < 0.25 - 1e-6)]  # clipped draws repeat at the bounds
    assert len(inner) >= 5 and len(np.unique(inner)) == len(inner)  # each step its own height
    assert (rises[:n_seen] > 0).any() and (rises[:n_seen] < 0).any()  # p_up = 0.5: up and down


def test_squared_steps_blocks():
    p = _p("squared_steps", seed=2)
    h = np.asarray(T.render(p, CFG))
    xs, _ = T.grid_xy(CFG)
    hm_ = float(p.square_height)
    assert h.min() == 0.0 and h.max() <= hm_ + 1e-6 and np.all(h[:, xs < CFG.pad_x] == 0)
    heights = np.unique(h[h > 0])
    want = np.unique(np.asarray(p.tile_height_frac) * hm_)
    assert len(heights) > 50 and np.all(np.isin(np.round(heights, 5), np.round(want, 5)))
    # a block's side never exceeds S: along rows and columns, a run of one nonzero height spans <= S / res + 1 cells
    s_cells = float(p.square_size) / CFG.res
    longest = 0
    for line in list(h) + list(h.T):
        start = np.concatenate([[0], np.flatnonzero(np.diff(line) != 0) + 1])
        lengths = np.diff(np.concatenate([start, [len(line)]]))
        nonzero = line[start] > 0
        longest = max(longest, lengths[nonzero].max(initial=0))
    assert s_cells / 2 <= longest <= s_cells + 1


def test_hills_amplitude_and_octaves():
    p = _p("hills", seed=9)
    h = np.asarray(T.render(p, CFG))
    assert np.isclose(np.abs(h).max(), float(p.hills_amplitude), rtol=1e-5)
    xs, _ = T.grid_xy(CFG)
    assert np.all(h[:, xs < CFG.pad_x] == 0)

    def roughness(octaves):
        q = p.replace(hills_octaves=jnp.float32(octaves))
        g = np.asarray(T.hills_noise(q, CFG))
        g = g / np.abs(g).max()
        return np.mean(np.diff(g, 2, axis=1) ** 2)  # high-frequency energy

    r = [roughness(o) for o in (3.5, 5, 10, 15, 16.5)]
    assert all(b > a * 1.2 for a, b in zip(r, r[1:])), r
    assert 1.0 < T.lacunarity(CFG) < 1.5


def test_hfield_vertices_match_array_in_mujoco():
    """MuJoCo C ray casts hit the hfield at exactly the array's height at every vertex."""
    cfg = T.TerrainConfig(x0=-0.4, y0=-0.3, nx=17, ny=9, pad_x=-0.4)
    h = np.random.default_rng(0).uniform(-0.3, 0.3, (cfg.ny, cfg.nx)).astype(np.float32)  # no symmetry to hide behind
    asset, geom = T.hfield_xml(cfg)
    m = mujoco.MjModel.from_xml_string(f"<mujoco><asset>{asset}</asset><worldbody>{geom}</worldbody></mujoco>")
    spec = T.hfield_spec(cfg)
    assert (m.hfield_nrow[0], m.hfield_ncol[0]) == (cfg.ny, cfg.nx)
    np.testing.assert_allclose(m.hfield_size[0], spec["size"])
    data = np.asarray(T.to_hfield_data(h, cfg))
    assert data.shape == (cfg.ny * cfg.nx,) and data.min() >= 0 and data.max() <= 1
    m.hfield_data[:] = data
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    xs, ys = T.grid_xy(cfg)
    eps = 1e-5  # rays exactly on the border miss; nudge border vertices inward
    gid = np.zeros(1, np.int32)
    err = np.zeros_like(h)
    for iy in range(cfg.ny):
        for ix in range(cfg.nx):
            x = np.clip(xs[ix], xs[0] + eps, xs[-1] - eps)
            y = np.clip(ys[iy], ys[0] + eps, ys[-1] - eps)
            dist = mujoco.mj_ray(m, d, np.array([x, y, 10.0]), np.array([0.0, 0.0, -1.0]), None, 1, -1, gid)
            assert dist > 0
            err[iy, ix] = (10.0 - dist) - h[iy, ix]
    assert np.abs(err[1:-1, 1:-1]).max() < 1e-5  # interior vertices: exact up to float32
    assert np.abs(err).max() < 1e-3  # border: moved by eps times the local slope
    # batched data keeps the leading axes
    assert T.to_hfield_data(jnp.stack([h, h]), cfg).shape == (2, cfg.ny * cfg.nx)
