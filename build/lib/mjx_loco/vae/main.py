"""Train one CNN-VAE on the kinematic height-map dataset (`make train-vae`).

    python -m mjx_loco.vae.main --preset {default,smoke,paper} [--latent M] [--history N]
        [--out-maps {1,N}] [--run DIR] [--resume | --force] [--epochs E] [--maps-per-family K]
        [--families hills,slopes,...] [--batch-size B] [--beta B] [--seed S] [--cache-dir DIR]

Writes DIR (default runs/vae-<preset>-m<M>[-h<N>x<out>]): config.json, metrics.json,
tb/, checkpoints/<epoch>/ (reload with mjx_loco.vae.checkpoint.load(DIR)), reconstructions.png.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Sequence

from mjx_loco.common import UsageError, cli_main, prepare_run_dir


class ArgParser(argparse.ArgumentParser):
    """argparse that reports bad arguments as one-line UsageErrors (exit 2 via cli_main)."""

    def error(self, message):
        raise UsageError(message)


def add_common_args(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--preset", default=None, help="default | smoke | paper (default: default; with --resume: the run's)")
    ap.add_argument("--run", default=None, help="run directory")
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--resume", action="store_true", help="continue the run in --run from its newest checkpoint")
    g.add_argument("--force", action="store_true", help="delete --run and start again")
    ap.add_argument("--epochs", type=int, default=None)
    ap.add_argument("--maps-per-family", type=int, default=None, help="dataset size per terrain type (multiple of 20)")
    ap.add_argument("--batch-size", type=int, default=None)
    ap.add_argument("--beta", type=float, default=None, help="KL weight of eq. (4)")
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument("--cache-dir", default=None, help="dataset cache (default cache/datasets)")
    ap.add_argument("--families", default=None,
                    help="comma-separated terrain types of the dataset (default: all 6 of Table II)")


def common_overrides(a: argparse.Namespace) -> dict:
    keys = {"epochs": "epochs", "maps_per_family": "maps_per_family", "batch_size": "batch_size",
            "beta": "vae.beta", "seed": "seed", "cache_dir": "cache_dir"}
    ov = {dst: getattr(a, src) for src, dst in keys.items() if getattr(a, src) is not None}
    if a.families is not None:
        ov["families"] = tuple(f.strip() for f in a.families.split(",") if f.strip())
    return ov


def build_config(a: argparse.Namespace, overrides: dict, run_arg: str | None, run_dir_fn):
    """(TrainConfig, run dir). With --resume of an existing run the run's own config.json is the
    base and only the options given explicitly override it (a changed architecture is refused
    later; --epochs may grow). Sizes are checked here, before any work or any file is touched."""
    from mjx_loco.common import replace_config
    from mjx_loco.vae import train

    cfg = train.preset(a.preset or "default", overrides).validate()
    run = Path(run_arg) if run_arg else run_dir_fn(cfg)
    if a.resume and (run / "config.json").exists():
        stored = train.read_config(run)
        if a.preset is not None and a.preset != stored.preset:
            raise UsageError(f"--preset {a.preset} differs from the run's preset {stored.preset!r}; "
                             "drop --preset to resume it or use --force")
        cfg = replace_config(stored, overrides).validate()
    train.check_sizes(cfg, *train.expected_sizes(cfg))
    return cfg, run


def default_run_dir(cfg) -> Path:
    v = cfg.vae
    tag = f"-h{v.history}x{v.out_maps}" if v.history > 1 else ""
    return Path("runs") / f"vae-{cfg.preset}-m{v.latent}{tag}"


def _main(argv: Sequence[str] | None = None) -> None:
    ap = ArgParser(prog="python -m mjx_loco.vae.main", description=__doc__.splitlines()[0])
    add_common_args(ap)
    ap.add_argument("--latent", type=int, default=None, help="latent size m (default 16)")
    ap.add_argument("--history", type=int, default=None, help="maps stacked as channels, n (default 1)")
    ap.add_argument("--out-maps", type=int, default=None, help="1 (n-to-1, the default) or n (n-to-n)")
    a = ap.parse_args(argv)
    ov = common_overrides(a)
    for src, dst in (("latent", "vae.latent"), ("history", "vae.history"), ("out_maps", "vae.out_maps")):
        if getattr(a, src) is not None:
            ov[dst] = getattr(a, src)
    cfg, run = build_config(a, ov, a.run, default_run_dir)
    prepare_run_dir(run, resume=a.resume, force=a.force)

    from mjx_loco.vae import train

    t0 = time.perf_counter()
    m = train.train_and_evaluate(cfg, run, resume=a.resume)
    f = m["final"]["heldout"]
    print(f"done in {time.perf_counter() - t0:.0f} s: {m['name']} held-out total {f['total']:.4g} "
          f"recon {f['recon']:.4g} ({m['final']['heldout_recon_m2']:.3g} m^2) kl {f['kl']:.4g}; "
          f"compile {sum(m['compile_time_s'].values()):.1f} s, training {m['train_time_s']:.1f} s")
    print(f"run dir {run}: config.json metrics.json tb/ checkpoints/ reconstructions.png")


main = cli_main(_main)

if __name__ == "__main__":
    raise SystemExit(main())
