"""CNN-VAE (paper II-B/C/D): architecture shapes, the conv arithmetic, eq. (3)/(4) by hand,
a tiny training run that must lower the held-out loss, and a checkpoint that reloads
bit-identically in a fresh process. CPU, smoke-sized (6 x 60 real kinematic maps)."""
import json
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_loco.common import UsageError
from mjx_loco.vae import checkpoint as C
from mjx_loco.vae import losses
from mjx_loco.vae import model as M
from mjx_loco.vae import train

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def smoke_cfg(tmp_path_factory):
    # session-wide cache dir: test_vae_cli.py uses the same smoke dataset
    return train.preset("smoke", {"cache_dir": str(tmp_path_factory.getbasetemp() / "vae_dataset_cache")})


@pytest.fixture(scope="module")
def smoke_data(smoke_cfg):
    return train.load_data(smoke_cfg)


@pytest.fixture(scope="module")
def trained(smoke_cfg, smoke_data, tmp_path_factory):
    """A 4-epoch smoke run (60 Adam steps); (run dir, metrics, initial held-out losses of the untrained net)."""
    cfg = train.replace_config(smoke_cfg, {"epochs": 4})
    run = tmp_path_factory.mktemp("vae_run")
    # held-out loss of the freshly initialised network (same init key as train_and_evaluate)
    k_init, k_train, k_eval = jax.random.split(jax.random.PRNGKey(cfg.seed), 3)
    p0 = M.init_params(cfg.vae, k_init)
    state = train.TrainState(params=p0, opt_state=train.make_optimizer(cfg).init(p0))
    tr_dev, held = train.to_device(smoke_data.train, cfg.vae), train.to_device(smoke_data.held, cfg.vae)
    # the run's own compiled evaluation (train_and_evaluate reuses both compiled functions)
    _, (eval_fn, _) = train.compiled_fns(cfg, state, tr_dev, held, k_train)
    initial = np.asarray(eval_fn(p0, *held, k_eval))
    metrics = train.train_and_evaluate(cfg, run, data=smoke_data)
    return run, metrics, initial


# ---------------------------------------------------------------- architecture (section II-B)

@pytest.mark.parametrize("history,out_maps,m", [(1, 1, 16), (4, 4, 32), (4, 1, 8)])
def test_parameter_shapes_match_section_IIB(history, out_maps, m):
    cfg = M.VAEConfig(latent=m, history=history, out_maps=out_maps)
    p = jax.eval_shape(lambda k: M.init_params(cfg, k), jax.random.PRNGKey(0))  # shapes only: no compile
    shapes = jax.tree.map(lambda a: a.shape, p)
    enc, dec = shapes["encoder"], shapes["decoder"]
    # 3 convs, 32/64/128 channels, kernel 4 (HWIO); input channels = n stacked maps
    assert [enc[f"conv{i}"]["kernel"] for i in range(3)] == [(4, 4, history, 32), (4, 4, 32, 64), (4, 4, 64, 128)]
    assert M.encoder_shapes((20, 40)) == [(20, 40), (10, 20), (5, 10), (2, 5)]  # stride 2, padding 1
    flat = 2 * 5 * 128
    assert enc["fc_mu"]["kernel"] == (flat, m) and enc["fc_logvar"]["kernel"] == (flat, m)
    assert enc["fc_mu"]["bias"] == (m,) and enc["fc_logvar"]["bias"] == (m,)
    # the mirror: FC back to 2x5x128, transposed convs 128 -> 64 -> 32 -> out
    assert dec["fc"]["kernel"] == (m, flat)
    assert [dec[f"deconv{i}"]["kernel"] for i in range(3)] == [(4, 4, 128, 64), (4, 4, 64, 32), (4, 4, 32, out_maps)]
    x = jax.ShapeDtypeStruct((3, 20, 40, history), jnp.float32)
    x_hat, mu, logvar = jax.eval_shape(lambda p, x: M.VAE(cfg).apply({"params": p}, x, jnp.zeros((3, m))), p, x)
    assert x_hat.shape == (3, 20, 40, out_maps) and mu.shape == logvar.shape == (3, m)


def _np_conv_s2(x, k, b):
    """Reference: PyTorch Conv2d(k=4, stride=2, padding=1) on NHWC with an HWIO kernel, loops."""
    B, H, W, C = x.shape
    xp = np.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)))
    Ho, Wo = (H + 2 - 4) // 2 + 1, (W + 2 - 4) // 2 + 1
    out = np.zeros((B, Ho, Wo, k.shape[-1]))
    for i in range(Ho):
        for j in range(Wo):
            out[:, i, j] = np.einsum("bhwc,hwco->bo", xp[:, 2 * i:2 * i + 4, 2 * j:2 * j + 4], k)
    return out + b


def _np_deconv_s2(x, k, b, out_hw):
    """Reference: PyTorch ConvTranspose2d(k=4, stride=2, padding=1, output_padding) with the
    kernel flipped (flax/lax conv_transpose does not flip): scatter x[i] * w[kk] to 2i - 1 + kk."""
    B, h, w, _ = x.shape
    kf = k[::-1, ::-1]
    out = np.zeros((B, 2 * h + 2, 2 * w + 2, k.shape[-1]))  # index +1: row -1 lands at 0
    for i in range(h):
        for j in range(w):
            for ki in range(4):
                for kj in range(4):
                    out[:, 2 * i + ki, 2 * j + kj] += x[:, i, j] @ kf[ki, kj]
    return out[:, 1:1 + out_hw[0], 1:1 + out_hw[1]] + b


@pytest.mark.parametrize("impl", ["lax", "matmul"])
def test_convs_are_stride2_padding1_and_decoder_mirrors_to_20x40(impl):
    rng = np.random.default_rng(0)
    x = rng.normal(size=(2, 5, 10, 3)).astype(np.float32)
    conv = M.StridedConv(4, impl=impl)
    p = conv.init(jax.random.PRNGKey(1), x)
    got = np.asarray(conv.apply(p, x))
    want = _np_conv_s2(x, np.asarray(p["params"]["kernel"]), np.asarray(p["params"]["bias"]))
    assert got.shape == (2, 2, 5, 4)
    np.testing.assert_allclose(got, want, atol=1e-5)
    # deepest decoder layer: 2x5 -> 5x10 needs one row of output padding (the encoder floored 5 -> 2)
    pads = M._mirror_paddings((20, 40), 3)
    assert pads == [((2, 3), (2, 2)), ((2, 2), (2, 2)), ((2, 2), (2, 2))]
    for shape, pad, out_hw in [((2, 2, 5, 3), pads[0], (5, 10)), ((2, 10, 20, 3), pads[2], (20, 40))]:
        z = rng.normal(size=shape).astype(np.float32)
        d = M.StridedConvTranspose(4, pad, impl=impl)
        p = d.init(jax.random.PRNGKey(2), z)
        got = np.asarray(d.apply(p, z))
        want = _np_deconv_s2(z, np.asarray(p["params"]["kernel"]), np.asarray(p["params"]["bias"]), out_hw)
        assert got.shape == (2, *out_hw, 4)
        np.testing.assert_allclose(got, want, atol=1e-5)


def test_conv_impls_give_the_same_network():
    # "auto" picks the im2col/matmul form on CPU and GPU (measured faster on both; model.AUTO_IMPL)
    assert M._impl(M.VAEConfig()) == "matmul" and M.AUTO_IMPL["gpu"] == M.AUTO_IMPL["cuda"] == "matmul"
    cfg_l, cfg_m = M.VAEConfig(conv_impl="lax", history=4), M.VAEConfig(conv_impl="matmul", history=4)
    p = M.init_params(cfg_l, jax.random.PRNGKey(0))
    x = jax.random.normal(jax.random.PRNGKey(1), (5, 20, 40, 4))
    eps = jax.random.normal(jax.random.PRNGKey(2), (5, 16))
    a = jax.jit(M.VAE(cfg_l).apply)({"params": p}, x, eps)
    b = jax.jit(M.VAE(cfg_m).apply)({"params": p}, x, eps)
    for u, v in zip(a, b):
        np.testing.assert_allclose(np.asarray(u), np.asarray(v), atol=2e-5, rtol=1e-4)


# ---------------------------------------------------------------- eq. (3), eq. (4)

def test_loss_equals_hand_computation_with_fixed_eps():
    cfg = M.VAEConfig(latent=4, beta=0.05)
    params = M.init_params(cfg, jax.random.PRNGKey(3))
    rng = np.random.default_rng(4)
    x = rng.normal(size=(3, 20, 40, 1)).astype(np.float32)
    eps = rng.normal(size=(3, 4)).astype(np.float32)
    vae = M.VAE(cfg)
    x_hat, mu, logvar = (np.asarray(a, np.float64) for a in jax.jit(vae.apply)({"params": params}, x, eps))
    # eq. (3): the decoder saw z = mu + sigma * eps
    z = mu + np.exp(0.5 * logvar) * eps
    decode = jax.jit(lambda p, z: vae.apply({"params": p}, z, method=M.VAE.decode))
    np.testing.assert_allclose(np.asarray(decode(params, jnp.asarray(z, jnp.float32))), x_hat, atol=1e-5)
    # eq. (4) by hand: MSE mean over the 800 cells, KL summed over the m dims, both batch-averaged
    mse = np.mean([np.mean((x_hat[i] - x[i]) ** 2) for i in range(3)])
    kl = np.mean([-0.5 * sum(1 + logvar[i, j] - mu[i, j] ** 2 - np.exp(logvar[i, j]) for j in range(4))
                  for i in range(3)])
    total, recon, klv = losses.vae_loss(jnp.asarray(x), jnp.asarray(x_hat), jnp.asarray(mu), jnp.asarray(logvar), 0.05)
    np.testing.assert_allclose([float(total), float(recon), float(klv)], [mse + 0.05 * kl, mse, kl], rtol=1e-5)
    # closed-form anchors: KL(N(0,1) || N(0,1)) = 0, KL(N(1,1) || N(0,1)) = 1/2 per dim
    zero = jnp.zeros((2, 4))
    assert float(jnp.max(jnp.abs(losses.kl_per_sample(zero, zero)))) == 0.0
    np.testing.assert_allclose(np.asarray(losses.kl_per_sample(zero + 1.0, zero)), [2.0, 2.0])


def test_nto1_target_is_the_latest_map_and_layout():
    cfg = M.VAEConfig(history=4, out_maps=1)
    w = np.arange(2 * 4 * 20 * 40, dtype=np.float32).reshape(2, 4, 20, 40)   # dataset layout, oldest first
    x = M.to_nhwc(w, cfg)
    assert x.shape == (2, 20, 40, 4)
    np.testing.assert_array_equal(np.asarray(M.target_of(x, cfg))[..., 0], w[:, -1])
    assert M.target_of(x, M.VAEConfig(history=4, out_maps=4)).shape == (2, 20, 40, 4)
    with pytest.raises(UsageError, match="history 4"):
        M.to_nhwc(np.zeros((2, 20, 40)), cfg)


@pytest.mark.parametrize("kw,msg", [({"latent": 0}, "latent size m"), ({"history": 0}, "history n"),
                                    ({"history": 4, "out_maps": 2}, "out_maps"), ({"precision": "x"}, "precision")])
def test_bad_vae_config_is_a_usage_error(kw, msg):
    with pytest.raises(UsageError, match=msg):
        M.VAEConfig(**kw).validate()


def test_unknown_preset_and_batch_larger_than_dataset(smoke_cfg):
    with pytest.raises(UsageError, match="unknown preset 'nope'"):
        train.preset("nope")
    n_train, n_held = train.expected_sizes(smoke_cfg)
    assert (n_train, n_held) == (240, 120)  # 6 families x 3 trajectories of 20; 1 per family held out
    with pytest.raises(UsageError, match="larger than the training set"):
        train.check_sizes(train.replace_config(smoke_cfg, {"batch_size": 241}), n_train, n_held)


# ---------------------------------------------------------------- training and checkpoints

def test_tiny_training_lowers_heldout_loss_and_writes_run_dir(trained):
    run, metrics, initial = trained
    ep = metrics["epochs"]
    assert [e["epoch"] for e in ep] == [1, 2, 3, 4] and metrics["finished"]
    final = ep[-1]["heldout"]
    assert np.all(np.isfinite([final[k] for k in ("total", "recon", "kl", "recon_mu")]))
    # untrained: recon ~ the normalised maps' variance (0.78); 60 steps must at least halve it
    # (measured on this CPU: 0.74, 0.51, 0.44, 0.30 after epochs 1-4)
    assert final["recon"] < 0.5 * initial[1], (final, initial)
    assert final["total"] < 0.5 * initial[0]
    saved = json.loads((run / "metrics.json").read_text())
    assert saved["epochs"] == ep and set(saved["compile_time_s"]) == {"train_epoch", "evaluate"}
    assert set(ep[0]) >= {"train", "heldout", "train_time_s", "eval_time_s"}
    cfgd = json.loads((run / "config.json").read_text())
    assert cfgd["train"]["vae"]["latent"] == 16 and cfgd["dataset"]["maps_per_family"] == 60
    assert list((run / "tb").glob("events.out.tfevents.*"))
    assert (run / "reconstructions.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert C.latest_epoch(run / "checkpoints") == 4


def test_checkpoint_reloads_identically_in_a_fresh_process(trained, smoke_data, tmp_path):
    run, _, _ = trained
    maps = smoke_data.held.inputs(np.arange(12))
    np.save(tmp_path / "maps.npy", maps)
    cfg, params = C.load(run)
    mu = np.asarray(C.encode(params, cfg, maps))
    rec, _ = C.reconstruct(params, cfg, maps)
    code = ("import numpy as np, sys; from mjx_loco.vae import checkpoint as C; "
            "cfg, p = C.load(sys.argv[1]); x = np.load(sys.argv[2]); "
            "np.save(sys.argv[3], np.asarray(C.encode(p, cfg, x))); "
            "np.save(sys.argv[4], np.asarray(C.reconstruct(p, cfg, x)[0]))")
    r = subprocess.run([sys.executable, "-c", code, str(run), str(tmp_path / "maps.npy"), str(tmp_path / "mu.npy"),
                        str(tmp_path / "rec.npy")], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    np.testing.assert_array_equal(np.load(tmp_path / "mu.npy"), mu)
    np.testing.assert_array_equal(np.load(tmp_path / "rec.npy"), np.asarray(rec))
    assert mu.shape == (12, 16) and np.asarray(rec).shape == (12, 20, 40, 1)


def test_missing_and_corrupt_checkpoints_are_one_line_usage_errors(trained, tmp_path):
    run, _, _ = trained
    with pytest.raises(UsageError, match="not found") as e:
        C.load(tmp_path / "nope")
    assert "\n" not in str(e.value)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(UsageError, match="no checkpoint"):
        C.load(empty)
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(run, bad)
    for f in (bad / "checkpoints" / "4" / "params").rglob("*"):
        if f.is_file() and f.parent.name == "d":
            f.write_bytes(f.read_bytes()[:10])
    with pytest.raises(UsageError, match="corrupt checkpoint") as e:
        C.load(bad)
    assert "\n" not in str(e.value)


def test_history_variant_trains_on_windows_and_encodes(smoke_cfg, tmp_path):
    """4x4 (n-to-n) on real history windows for one epoch; shapes of mu and the reconstruction.
    (4x1 shapes: test_parameter_shapes_match_section_IIB and test_nto1_target_is_the_latest_map.)"""
    tr_ds, he_ds, info = train.load_dataset(smoke_cfg)
    for out_maps in (4,):
        cfg = train.replace_config(smoke_cfg, {"epochs": 1, "vae.history": 4, "vae.out_maps": out_maps,
                                               "vae.latent": 8})
        data = train.make_data(tr_ds, he_ds, 4, info)
        assert data.train.windows.shape == (len(data.train), 4)
        assert len(data.train) == 12 * (20 - 4 + 1)  # 2 train trajectories x 6 types, 17 windows each
        m = train.train_and_evaluate(cfg, tmp_path / f"h4x{out_maps}", data=data)
        assert np.isfinite(m["final"]["heldout"]["total"]) and m["name"] == f"4x{out_maps} L8"
        vcfg, params = C.load(tmp_path / f"h4x{out_maps}")
        w = data.held.inputs(np.arange(5))
        assert w.shape == (5, 4, 20, 40)
        assert C.encode(params, vcfg, w).shape == (5, 8)
        assert C.reconstruct(params, vcfg, w)[0].shape == (5, 20, 40, out_maps)
