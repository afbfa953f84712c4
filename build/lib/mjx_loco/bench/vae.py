"""Benchmark of the CNN-VAE pipeline (issue 2, section 8). Not a test: it times, it does not assert.

    python -m mjx_loco.bench.vae [--quick] [--out DIR] [--epochs E] [--no-variants]

(a) generating the 360k-map dataset (mjx_loco.dataset.bench_generate: fresh, no cache;
    first call with compilation, warm call on the device, warm call including the copy to host);
(b) training m = 16 at batch 256 for 40 epochs on those maps (the paper preset), compilation
    timed separately (AOT lower+compile), per-epoch times with the device synchronised;
(c) variants, a few epochs each: conv_impl matmul vs lax (cuDNN on GPUs), lax.scan unroll 1 vs 8,
    and HIGHEST vs default (TF32) precision, with the held-out loss they reach.
The whole 7-size ablation is timed by the ablation itself (DIR/ablation.json).

--quick: 6 x 100 maps, 2 epochs, 1-epoch variants (matmul, lax): about a minute on a 2-core CPU.
Writes DIR/vae_bench.json (default runs/bench-vae) after each part and prints a table last.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from mjx_loco.common import UsageError, check, cli_main, replace_config, write_json


class _ArgParser(argparse.ArgumentParser):
    def error(self, message):
        raise UsageError(message)


def time_training(cfg, data, epochs: int, *, eval_every_epoch: bool = False) -> dict:
    """Compile (timed apart) and run `epochs` epochs of cfg on data (a train.VAEData) on the default device."""
    import jax

    from mjx_loco.vae import model as M
    from mjx_loco.vae import train

    cfg = cfg.validate()
    vcfg = cfg.vae
    n_train, n_held = len(data.train), len(data.held)
    t0 = time.perf_counter()
    tr_dev = train.to_device(data.train, vcfg)
    he_dev = train.to_device(data.held, vcfg)
    jax.block_until_ready((tr_dev, he_dev))
    t_put = time.perf_counter() - t0
    key = jax.random.PRNGKey(cfg.seed)
    k_init, k_train, k_eval = jax.random.split(key, 3)
    tx = train.make_optimizer(cfg)
    params = M.init_params(vcfg, k_init)
    state = train.TrainState(params=params, opt_state=tx.init(params))
    t0 = time.perf_counter()
    epoch_fn = jax.jit(train.make_train_epoch(cfg, n_train), donate_argnums=0).lower(state, *tr_dev, k_train).compile()
    t_c_epoch = time.perf_counter() - t0
    t0 = time.perf_counter()
    eval_fn = jax.jit(train.make_evaluate(cfg, n_held)).lower(state.params, *he_dev, k_eval).compile()
    t_c_eval = time.perf_counter() - t0
    times, held = [], []
    for e in range(epochs):
        t0 = time.perf_counter()
        state, tm = epoch_fn(state, *tr_dev, jax.random.fold_in(k_train, e))
        tm = np.asarray(tm)
        times.append(time.perf_counter() - t0)
        if eval_every_epoch or e == epochs - 1:
            held.append(np.asarray(eval_fn(state.params, *he_dev, k_eval)).tolist())
    t0 = time.perf_counter()
    np.asarray(eval_fn(state.params, *he_dev, k_eval))
    t_eval = time.perf_counter() - t0
    steps = n_train // cfg.batch_size
    steady = times[1:] if len(times) > 1 else times
    return {"name": vcfg.name, "conv_impl": M._impl(vcfg), "precision": vcfg.precision,
            "scan_unroll": cfg.scan_unroll, "batch_size": cfg.batch_size, "epochs": epochs,
            "n_train": n_train, "n_heldout": n_held, "steps_per_epoch": steps,
            "device_put_s": t_put, "compile_epoch_s": t_c_epoch, "compile_eval_s": t_c_eval,
            "train_s": float(sum(times)), "epoch_s_median": float(np.median(steady)),
            "epoch_s_first": times[0], "step_ms": 1e3 * float(np.median(steady)) / max(steps, 1),
            "samples_per_s": steps * cfg.batch_size / float(np.median(steady)), "eval_s": t_eval,
            "final_train": dict(zip(("total", "recon", "kl"), map(float, tm))),
            "final_heldout": dict(zip(("total", "recon", "kl", "recon_mu"), held[-1]))}


def _grid(on_cpu: bool) -> list[tuple[str, int, str]]:
    """(conv_impl, scan unroll, precision) variants of (c)."""
    if on_cpu:  # (b) is matmul unroll 1; lax costs ~15x matmul per step on XLA:CPU (model.AUTO_IMPL)
        return [("lax", 1, "default")]
    return [("lax", 1, "default"), ("matmul", 8, "default"), ("lax", 8, "default"), ("matmul", 1, "highest")]


def _main(argv: Sequence[str] | None = None) -> None:
    ap = _ArgParser(prog="python -m mjx_loco.bench.vae", description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="CPU-sized: 6 x 100 maps, 2 epochs, 1-epoch variants")
    ap.add_argument("--out", default="runs/bench-vae")
    ap.add_argument("--epochs", type=int, default=None, help="epochs of (b) (default 40; quick 2)")
    ap.add_argument("--variant-epochs", type=int, default=None, help="epochs per variant (default 3; quick 1)")
    ap.add_argument("--no-variants", action="store_true")
    ap.add_argument("--maps-per-family", type=int, default=None, help="(default 60000; quick 100)")
    a = ap.parse_args(argv)
    quick = a.quick
    mpf = a.maps_per_family or (100 if quick else 60000)
    epochs = a.epochs or (2 if quick else 40)
    vepochs = a.variant_epochs or (1 if quick else 3)
    check(epochs >= 1 and vepochs >= 1, "--epochs and --variant-epochs must be >= 1")
    check(mpf >= 20 and mpf % 20 == 0, f"--maps-per-family {mpf} must be a positive multiple of 20")
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)

    import jax

    from mjx_loco import dataset as D
    from mjx_loco._compat import versions
    from mjx_loco.vae import model as M
    from mjx_loco.vae import train

    t_all = time.perf_counter()
    on_cpu = jax.default_backend() == "cpu"
    result: dict = {"quick": quick, "versions": versions(), "auto_conv_impl": M._impl(M.VAEConfig())}
    print(f"device: {result['versions']['device']} ({jax.default_backend()}), jax {jax.__version__}", flush=True)

    # (a) dataset generation, fresh (no cache): cold = first call incl. compilation, warm = best later call
    chunk = 4096
    print(f"(a) generating {6 * mpf} maps (cold, then warm) ...", flush=True)
    result["dataset"] = D.bench_generate(6 * mpf, chunk_traj=chunk, repeats=1 if quick else 2)
    write_json(out / "vae_bench.json", result)
    dcfg = D.DatasetConfig(maps_per_family=mpf, chunk_traj=chunk)  # same compiled generator as (a)
    ds = D.generate(dcfg, progress=False)
    cfg = train.preset("paper", {"maps_per_family": mpf, "vae.latent": 16})
    train_ds, held_ds = D.split(ds, cfg.heldout_fraction, seed=cfg.data_seed)
    data = train.make_data(train_ds, held_ds, 1, {})
    del ds

    # (b) the paper's training run: m = 16, batch 256, 40 epochs, default (auto) conv impl
    print(f"(b) training m=16, batch 256, {epochs} epochs on {len(data.train)} maps ...", flush=True)
    result["train"] = time_training(cfg, data, epochs)
    write_json(out / "vae_bench.json", result)

    # (c) variants: conv impl, scan unroll, precision
    variants = []
    if not a.no_variants:
        for impl, unroll, prec in _grid(on_cpu):
            print(f"(c) variant conv_impl={impl} unroll={unroll} precision={prec}, {vepochs} epoch(s) ...", flush=True)
            vcfg = replace_config(cfg, {"vae.conv_impl": impl, "vae.precision": prec, "scan_unroll": unroll})
            variants.append(time_training(vcfg, data, vepochs))
            result["variants"] = variants
            write_json(out / "vae_bench.json", result)
    result["variants"] = variants
    result["wall_s"] = time.perf_counter() - t_all
    write_json(out / "vae_bench.json", result)

    d, t = result["dataset"], result["train"]
    print()
    print(f"| what | value | device {result['versions']['device']} |")
    print("|---|---|---|")
    print(f"| generate {d['n_maps']} maps: cold (first call, with compile) | {d['first_s']:.2f} s | |")
    print(f"| generate {d['n_maps']} maps: warm, on device | {d['device_s']:.2f} s | target <= 10 s (360k) |")
    print(f"| generate {d['n_maps']} maps: warm, to host numpy | {d['host_s']:.2f} s | |")
    print(f"| train m=16 b256 {t['epochs']} epochs ({t['n_train']} maps, {t['steps_per_epoch']} steps/epoch) "
          f"| {t['train_s']:.1f} s | target <= 60 s (40 epochs, 360k) |")
    print(f"| compile: epoch / eval | {t['compile_epoch_s']:.1f} s / {t['compile_eval_s']:.1f} s | reported apart |")
    print(f"| step time ({t['conv_impl']}, unroll {t['scan_unroll']}) | {t['step_ms']:.3f} ms | "
          f"{t['samples_per_s']:.0f} samples/s |")
    print(f"| final held-out recon / KL | {t['final_heldout']['recon']:.4g} / {t['final_heldout']['kl']:.4g} | |")
    if variants:
        print()
        print("| conv_impl | unroll | precision | step ms | epoch s | compile s | held-out recon (after epochs) |")
        print("|---|---|---|---|---|---|---|")
        for v in [dict(t, name="(b)")] + variants:
            print(f"| {v['conv_impl']} | {v['scan_unroll']} | {v['precision']} | {v['step_ms']:.3f} | "
                  f"{v['epoch_s_median']:.2f} | {v['compile_epoch_s']:.1f} | {v['final_heldout']['recon']:.4g} ({v['epochs']}) |")
    print(f"\nwall {result['wall_s']:.0f} s; wrote {out / 'vae_bench.json'}")


main = cli_main(_main)

if __name__ == "__main__":
    raise SystemExit(main())
