"""Kinematic height-map dataset (paper II-A): balance, history windows, kinematics, cache, split."""
import dataclasses
import math

import numpy as np
import pytest

from mjx_loco import dataset as D
from mjx_loco import heightmap as H
from mjx_loco import terrain as T
from mjx_loco.common import UsageError

CFG = D.DatasetConfig(maps_per_family=60, traj_len=10, chunk_traj=4)  # 6 trajectories/family, 2 chunks


@pytest.fixture(scope="module")
def ds():
    return D.generate(CFG, progress=False)


def test_shapes_and_label_balance(ds):
    n_traj = 6 * 6
    assert ds.maps.shape == (n_traj, 10, 20, 40) and ds.maps.dtype == np.float32
    assert ds.labels.shape == (n_traj,) and ds.labels.dtype == np.int32
    assert ds.base_pose.shape == (n_traj, 10, 4) and ds.base_height.shape == (n_traj,)
    flat, lab = ds.flat_maps()
    assert flat.shape == (360, 20, 40) and lab.shape == (360,)
    np.testing.assert_array_equal(np.bincount(lab, minlength=6), [60] * 6)  # 60 maps per family
    np.testing.assert_array_equal(ds.labels, np.repeat(np.arange(6), 6))
    assert np.isfinite(flat).all()
    # maps differ between families (not one terrain relabelled)
    assert len({float(np.round(ds.maps[ds.labels == f].std(), 4)) for f in range(6)}) == 6


def test_labels_are_global_family_ids_for_a_subset():
    cfg = dataclasses.replace(CFG, families=T.TRAIN_FAMILIES, maps_per_family=40)
    sub = D.generate(cfg, progress=False)
    want = [T.family_id(n) for n in T.TRAIN_FAMILIES]
    np.testing.assert_array_equal(sub.labels, np.repeat(want, 4))
    np.testing.assert_array_equal(np.bincount(sub.flat_maps()[1], minlength=6)[want], [40] * 5)


@pytest.mark.parametrize("n", [1, 4, 10])
def test_history_windows_shapes_and_content(ds, n):
    win, lab = ds.history_windows(n)
    span = 10 - n + 1
    assert win.shape == (36 * span, n, 20, 40) and lab.shape == (36 * span,)
    flat, flat_lab = ds.flat_maps()
    idx = ds.window_indices(n)
    assert idx.shape == (36 * span, n)
    for i in [0, 1, span - 1, span, 7 * span + 2, 36 * span - 1]:
        j, s = divmod(i, span)  # trajectory j, window start s
        np.testing.assert_array_equal(win[i, -1], flat[j * 10 + s + n - 1])  # newest map last
        np.testing.assert_array_equal(win[i], ds.maps[j, s:s + n])             # consecutive, in order
        assert lab[i] == ds.labels[j] == flat_lab[j * 10 + s + n - 1]
    np.testing.assert_array_equal(win, flat[idx])


def test_history_default_and_bad_n(ds):
    assert ds.history_windows()[0].shape[1] == CFG.history == 4
    for bad in (0, 11):
        with pytest.raises(UsageError):
            ds.history_windows(bad)


def test_kinematics_base_height_and_maps_inside_grid(ds):
    tcfg = CFG.terrain
    pose = ds.base_pose
    v = np.diff(pose[:, :, :2], axis=1) / CFG.dt  # world velocity
    speed_max = math.hypot(0.6, 0.2)
    assert np.linalg.norm(v, axis=-1).max() <= speed_max + 1e-4
    yaw_rate = np.diff(pose[:, :, 3], axis=1) / CFG.dt
    assert np.abs(yaw_rate).max() <= 0.3 + 1e-4
    np.testing.assert_allclose(yaw_rate, yaw_rate[:, :1].repeat(9, 1), atol=1e-4)  # constant per trajectory
    assert np.abs(pose[:, 0, 3]).max() <= 0.3 + 1e-6
    # every map point of every step lies inside the terrain grid (no clamped border reads)
    for j in range(0, 36, 5):
        for t in (0, 9):
            pts = np.asarray(H.map_points(pose[j, t, :2], pose[j, t, 3], CFG.heightmap))
            assert pts[..., 0].min() >= tcfg.x0 and pts[..., 0].max() <= tcfg.x_max
            assert pts[..., 1].min() >= tcfg.y0 and pts[..., 1].max() <= tcfg.y_max
    # base height is measured from the terrain under the base: on slopes (smooth) the 4 map cells
    # nearest the base (2.5 cm ahead, +-2.5 cm lateral) read -base_height up to gradient (< 1.2, also
    # in the blend after the pad) x 3.5 cm; with absolute heights the error would be ~0.9 m
    slopes = ds.labels == T.family_id("slopes")
    near = ds.maps[slopes][:, :, 9:11, 0].mean(axis=-1)  # (n, T)
    hb = ds.base_height[slopes][:, None]
    assert np.abs(near + hb).max() < 0.05


def test_base_height_distribution():
    cfg = D.DatasetConfig(maps_per_family=400, traj_len=1, history=1, families=("slopes",), chunk_traj=400)
    hb = D.generate(cfg, progress=False).base_height
    assert abs(hb.mean() - 0.92) < 4 * 0.1 / math.sqrt(400) and abs(hb.std() - 0.1) < 0.015


def test_same_seed_same_data_chunking_invariant_other_seed_differs(ds):
    again = D.generate(dataclasses.replace(CFG, chunk_traj=6), progress=False)  # 1 chunk instead of 2
    np.testing.assert_array_equal(again.maps, ds.maps)
    other = D.generate(dataclasses.replace(CFG, seed=1), progress=False)
    assert np.abs(other.maps - ds.maps).max() > 0.05


def test_split_by_trajectory(ds):
    tr_, ho = D.split(ds, heldout_frac=0.34, seed=0)
    assert tr_.n_traj + ho.n_traj == ds.n_traj
    np.testing.assert_array_equal(np.bincount(ho.labels, minlength=6), [2] * 6)  # stratified: 2 of 6 each
    # whole trajectories: each held-out trajectory appears intact and not in train
    keys = lambda d: {d.maps[i].tobytes() for i in range(d.n_traj)}  # noqa: E731
    assert keys(tr_) | keys(ho) == keys(ds) and not keys(tr_) & keys(ho)
    assert ho.history_windows(4)[0].shape == (12 * 7, 4, 20, 40)
    a, b = D.split(ds, 0.34, seed=0), D.split(ds, 0.34, seed=1)
    np.testing.assert_array_equal(a[1].maps, D.split(ds, 0.34, seed=0)[1].maps)
    assert not np.array_equal(a[1].maps, b[1].maps)
    with pytest.raises(UsageError):
        D.split(ds, 1.0)


def test_cache_reuse_key_and_corrupt_file(ds, tmp_path, monkeypatch, capsys):
    first = D.load_or_generate(CFG, tmp_path)
    path = D.cache_path(CFG, tmp_path)
    assert path.exists()
    np.testing.assert_array_equal(first.maps, ds.maps)

    def boom(*a, **k):
        raise AssertionError("regenerated although cached")

    monkeypatch.setattr(D, "generate", boom)
    again = D.load_or_generate(dataclasses.replace(CFG, history=2, chunk_traj=5), tmp_path)  # same data
    np.testing.assert_array_equal(again.maps, ds.maps)
    np.testing.assert_array_equal(again.labels, ds.labels)
    assert "reusing" in capsys.readouterr().out
    assert D.cache_key(dataclasses.replace(CFG, seed=3)) != D.cache_key(CFG)
    assert D.cache_key(dataclasses.replace(CFG, extended=True)) != D.cache_key(CFG)
    monkeypatch.undo()
    path.write_bytes(b"not a zip file")
    with pytest.raises(D.CacheError):
        D.load(path, CFG)
    regen = D.load_or_generate(CFG, tmp_path)
    assert "regenerating" in capsys.readouterr().err
    np.testing.assert_array_equal(regen.maps, ds.maps)
    D.load(path, CFG)  # the file was rewritten and now loads
    with pytest.raises(D.CacheError):
        D.load(path, dataclasses.replace(CFG, seed=5))  # stored config differs


def test_config_errors_are_one_line():
    bad = [dict(families=("hills", "lava")), dict(families=()), dict(maps_per_family=65),
           dict(history=0), dict(history=11), dict(dtype="int8"), dict(vx=(0.5, 0.1)), dict(seed=-1),
           dict(yaw0=(-1.5, 1.5))]  # the last: no start keeps a 2 m map inside a 4 m wide grid
    for kw in bad:
        with pytest.raises(UsageError) as e:
            D.check_config(dataclasses.replace(CFG, **kw))
        assert "\n" not in str(e.value), kw
    with pytest.raises(UsageError, match="unknown terrain 'lava'"):
        D.generate(dataclasses.replace(CFG, families=("lava",)), progress=False)


def test_bench_generate_runs():
    r = D.bench_generate(240, chunk_traj=4, traj_len=10, repeats=1)
    assert r["n_maps"] == 240 and r["finite"] and r["device_s"] > 0 and r["host_s"] > 0


def test_config_round_trips_through_json_dict():
    from mjx_loco.common import config_from_dict, config_to_dict
    cfg = dataclasses.replace(CFG, extended=True, families=("hills", "squared_steps"),
                              heightmap=H.HeightMapConfig.coarse())
    back = config_from_dict(D.DatasetConfig, config_to_dict(cfg))
    assert back == cfg and D.cache_key(back) == D.cache_key(cfg)
