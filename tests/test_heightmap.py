"""Local height map against analytic terrains: planes, step edges, yaw rotation, the 10 cm variant."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_loco import heightmap as H
from mjx_loco import terrain as T

CFG = T.TerrainConfig()
HCFG = H.HeightMapConfig()


def _grid(cfg=CFG):
    xs, ys = T.grid_xy(cfg)
    return np.meshgrid(xs.astype(np.float64), ys.astype(np.float64))  # (ny, nx) each


def _world_points(base_xy, yaw, rows=20, cols=40, res=0.05, x_start=0.0):
    """The documented layout, written out independently: row 0 = left (+y_body), col 0 = nearest."""
    r, c = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    fwd = x_start + (c + 0.5) * res
    left = (rows / 2 - 0.5 - r) * res
    return (base_xy[0] + math.cos(yaw) * fwd - math.sin(yaw) * left,
            base_xy[1] + math.sin(yaw) * fwd + math.cos(yaw) * left)


def test_config_defaults_match_paper():
    assert HCFG.shape == (20, 40) and HCFG.res == 0.05 and HCFG.x_start == 0.0
    c = H.HeightMapConfig.coarse()
    assert c.shape == (10, 20) and c.res == 0.1
    assert c.rows * c.res == HCFG.rows * HCFG.res == 1.0 and c.cols * c.res == HCFG.cols * HCFG.res == 2.0


@pytest.mark.parametrize("yaw", [0.0, 0.7, -2.3])
def test_tilted_plane_exact(yaw):
    a, b, c = 0.13, -0.21, 0.4
    X, Y = _grid()
    terrain = jnp.asarray(a * X + b * Y + c, jnp.float32)
    base = np.array([1.7, -0.3 if yaw >= 0 else 0.6, 1.1])  # keeps the whole map inside the grid
    m = np.asarray(H.sample(terrain, CFG, base, yaw, HCFG))
    wx, wy = _world_points(base[:2], yaw)
    assert m.shape == (20, 40) and m.dtype == np.float32
    np.testing.assert_allclose(m, a * wx + b * wy + c - base[2], atol=2e-5)


def test_sample_points_exact_at_vertices_and_clamped_outside():
    rng = np.random.default_rng(0)
    h = rng.normal(size=(CFG.ny, CFG.nx)).astype(np.float32)
    xs, ys = T.grid_xy(CFG)
    iy, ix = rng.integers(0, CFG.ny, 50), rng.integers(0, CFG.nx, 50)
    got = np.asarray(H.sample_points(jnp.asarray(h), CFG, np.stack([xs[ix], ys[iy]], -1)))
    np.testing.assert_allclose(got, h[iy, ix], atol=1e-5)  # exact up to float32 rounding of x, y
    far = np.array([[xs[0] - 3.0, ys[5]], [xs[-1] + 1.0, ys[-1] + 2.0]])
    np.testing.assert_allclose(np.asarray(H.sample_points(jnp.asarray(h), CFG, far)), [h[5, 0], h[-1, -1]], atol=1e-6)


def test_single_step_edge_lands_in_the_right_cell():
    X, Y = _grid()
    edge, rise = 1.23, 0.2  # between vertices 1.20 and 1.25
    terrain = jnp.asarray(np.where(X >= edge, rise, 0.0), jnp.float32)
    base = np.array([0.3, 0.1, 0.9])
    m = np.asarray(H.sample(terrain, CFG, base, 0.0, HCFG)) + base[2]
    fwd_x = base[0] + (np.arange(40) + 0.5) * 0.05
    lo_v, hi_v = 1.20, 1.25  # the grid cell holding the edge; bilinear ramps across it
    want = np.clip((fwd_x - lo_v) / (hi_v - lo_v), 0, 1) * rise
    np.testing.assert_allclose(m, np.broadcast_to(want, m.shape), atol=1e-5)
    first_up = int(np.argmax(m[0] > 1e-4))
    assert first_up == 18 and lo_v < fwd_x[18] < hi_v  # column 18 straddles the edge
    assert np.allclose(m[:, :18], 0, atol=1e-6) and np.allclose(m[:, 19:], rise)
    # a step along y: row 0 is the left (+y) side of the robot
    terrain_y = jnp.asarray(np.where(Y >= 0.1 + 0.225, rise, 0.0), jnp.float32)  # 0.325: a vertex-free spot
    my = np.asarray(H.sample(terrain_y, CFG, base, 0.0, HCFG)) + base[2]
    # rows r sit at y = 0.1 + 0.475 - 0.05 r; the edge ramps between vertices y = 0.30 and 0.35
    assert np.allclose(my[:5], rise) and np.allclose(my[5], rise / 2) and np.allclose(my[6:], 0, atol=1e-6)


def test_yaw_rotation_rotates_the_map():
    # square grid symmetric about the origin, so a 90 degree rotation maps vertices to vertices
    cfg = T.TerrainConfig(x0=-2.0, y0=-2.0, nx=81, ny=81, pad_x=-2.0)
    h1 = np.random.default_rng(1).normal(size=(81, 81)).astype(np.float32)
    # terrain rotated by +90 deg about z: h2(x, y) = h1(R^-1 (x, y)) = h1(y, -x)
    h2 = h1[::-1, :].T.copy()
    X, Y = _grid(cfg)
    i = (17, 60)
    assert h2[i] == h1[int(round((-X[i] + 2) / 0.05)), int(round((Y[i] + 2) / 0.05))]
    rot = lambda p: np.array([-p[1], p[0]])  # noqa: E731
    for base_xy, yaw in [((0.1, -0.3), 0.0), ((-0.4, 0.2), 0.5), ((0.37, 0.11), -1.0)]:
        base = np.array([*base_xy, 0.8])
        m1 = H.sample(jnp.asarray(h1), cfg, base, yaw, HCFG)
        m2 = H.sample(jnp.asarray(h2), cfg, np.array([*rot(base_xy), 0.8]), yaw + math.pi / 2, HCFG)
        np.testing.assert_allclose(np.asarray(m1), np.asarray(m2), atol=1e-4)  # N(0, 1) heights
    # the intuitive case on the default grid: an x-step seen at yaw 0 == a y-step seen at yaw 90 deg
    X, Y = _grid()
    mx = H.sample(jnp.asarray(np.where(X >= 1.03, 0.15, 0.0), jnp.float32), CFG, np.array([0.0, 0.0, 0.9]), 0.0, HCFG)
    my = H.sample(jnp.asarray(np.where(Y >= 1.03, 0.15, 0.0), jnp.float32), CFG, np.array([0.0, 0.0, 0.9]),
                  math.pi / 2, HCFG)
    np.testing.assert_allclose(np.asarray(mx), np.asarray(my), atol=1e-5)
    assert float(jnp.ptp(mx)) > 0.1


def _pool2(m):
    return m.reshape(m.shape[0] // 2, 2, m.shape[1] // 2, 2).mean(axis=(1, 3))


def test_coarse_variant_agrees_with_2x2_averaging():
    coarse = H.HeightMapConfig.coarse()
    base, yaw = np.array([1.1, 0.2, 0.95]), 0.4
    # plane: point samples at block centres equal 2x2 averages exactly (the terrain is linear)
    X, Y = _grid()
    plane = jnp.asarray(0.2 * X - 0.1 * Y, jnp.float32)
    fine = np.asarray(H.sample(plane, CFG, base, yaw, HCFG))
    c = np.asarray(H.sample(plane, CFG, base, yaw, coarse))
    assert c.shape == (10, 20)
    np.testing.assert_allclose(c, _pool2(fine), atol=2e-5)
    # smooth hills: they agree to within the bilinear interpolant's curvature bound
    h = np.asarray(T.generate(jax.random.PRNGKey(0), "hills", CFG))
    fine = np.asarray(H.sample(jnp.asarray(h), CFG, base, yaw, HCFG))
    c = np.asarray(H.sample(jnp.asarray(h), CFG, base, yaw, coarse))
    d2 = (np.abs(np.diff(h, 2, axis=0)).max() + np.abs(np.diff(h, 2, axis=1)).max()
          + np.abs(np.diff(np.diff(h, axis=0), axis=1)).max())
    err = np.abs(c - _pool2(fine)).max()
    assert err <= d2 / 4 + 1e-5, (err, d2)
    assert err < 0.01 * np.ptp(fine)
    # a step edge is where point sampling and area averaging part: document, don't hide
    step = jnp.asarray(np.where(X >= 1.9 + 0.0, 0.2, 0.0), jnp.float32)
    fs, cs = (np.asarray(H.sample(step, CFG, np.array([1.0, 0.0, 0.9]), 0.0, k)) for k in (HCFG, coarse))
    assert np.abs(cs - _pool2(fs)).max() > 0.04


def test_batched_sampling_matches_single():
    terr = jnp.asarray(np.random.default_rng(3).normal(size=(4, CFG.ny, CFG.nx)), jnp.float32)
    pos = jnp.array([[0.0, 0.0, 0.9], [1.0, 0.3, 1.0], [2.0, -0.4, 0.8], [3.3, 0.2, 1.2]])
    yaw = jnp.array([0.0, 0.3, -0.2, 1.0])
    mb = jax.jit(lambda t, p, y: H.sample_batch(t, CFG, p, y, HCFG))(terr, pos, yaw)
    assert mb.shape == (4, 20, 40)
    one = jax.jit(lambda t, p, y: H.sample(t, CFG, p, y, HCFG))
    for i in range(4):
        np.testing.assert_allclose(np.asarray(mb[i]), np.asarray(one(terr[i], pos[i], yaw[i])), atol=1e-5)
    # base height: flat ground at z = 0 reads -base_z everywhere
    flat = jnp.zeros((CFG.ny, CFG.nx))
    np.testing.assert_allclose(np.asarray(H.sample(flat, CFG, pos[1], 0.3)), -1.0, atol=1e-7)
