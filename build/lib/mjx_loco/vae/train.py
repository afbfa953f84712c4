"""Training of the CNN-VAE (section II-C): Adam, lr 1e-3, batch 256, 40 epochs.

One whole epoch is one jitted call: the dataset sits on the device (put there once,
already normalised), the epoch shuffles indices with a key and `lax.scan`s over the
batches with the optimizer step inside, so there is no host round-trip per batch.
The held-out evaluation is a second jitted scan over fixed-size batches (the last one
padded and masked). The host loop only logs, checkpoints and prints progress.

    cfg = preset("default")                      # or "smoke", "paper"
    metrics = train_and_evaluate(cfg, "runs/vae-default-m16")

Run directory: config.json, metrics.json, tb/ (tensorboard), checkpoints/<epoch>/,
reconstructions.png.
"""
from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Any, Callable

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax

from mjx_loco.common import (Progress, UsageError, check, choice, config_from_dict, config_to_dict,
                             replace_config, write_json)
from mjx_loco.terrain import FAMILIES
from mjx_loco.vae import losses
from mjx_loco.vae import model as M

PRESETS = ("default", "smoke", "paper")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Training run. Defaults are the paper's (section II-C); `preset()` gives the named variants.

    maps_per_family: maps of each of the 6 terrain types (paper: 60,000, i.e. 360k in all).
    families: terrain types of the dataset (names of mjx_loco.terrain.FAMILIES; paper: all 6).
    heldout_fraction: share of trajectories held out for evaluation (the paper reports
        training loss only; we add a held-out split, taken by trajectory so consecutive
        maps of one walk never straddle the split).
    checkpoint_every: epochs between orbax saves (the last epoch is always saved).
    scan_unroll: `lax.scan(unroll=)` of the batch loop; on a GPU the per-step work at
        batch 256 is small, so unrolling a few steps cuts loop overhead (see bench.vae).
    """

    vae: M.VAEConfig = M.VAEConfig()
    preset: str = "paper"
    lr: float = 1e-3            # section II-C
    batch_size: int = 256       # section II-C
    epochs: int = 40            # section II-C
    seed: int = 0
    heldout_fraction: float = 0.1
    maps_per_family: int = 60000  # section II-A
    families: tuple = FAMILIES  # Table II: all 6 types
    data_seed: int = 0
    cache_dir: str = "cache/datasets"
    eval_batch_size: int = 2048
    checkpoint_every: int = 5
    keep_checkpoints: int = 2
    scan_unroll: int = 1
    figure_dpi: int = 90

    def validate(self) -> "TrainConfig":
        from mjx_loco import terrain as T

        choice("preset", self.preset, PRESETS)
        check(len(self.families) >= 1, "families is empty; allowed: " + ", ".join(T.FAMILIES))
        for name in self.families:
            T.family_id(name)  # UsageError naming the unknown terrain and the allowed ones
        check(len(set(self.families)) == len(self.families), f"duplicate terrain in families {self.families}")
        self.vae.validate()
        check(self.lr > 0, f"learning rate must be > 0, got {self.lr!r}")
        check(isinstance(self.batch_size, int) and self.batch_size >= 1,
              f"batch size must be a positive integer, got {self.batch_size!r}")
        check(isinstance(self.epochs, int) and self.epochs >= 1, f"epochs must be an integer >= 1, got {self.epochs!r}")
        check(0.0 < self.heldout_fraction < 1.0, f"heldout_fraction must be in (0, 1), got {self.heldout_fraction!r}")
        check(isinstance(self.maps_per_family, int) and self.maps_per_family >= 1,
              f"maps per family must be a positive integer, got {self.maps_per_family!r}")
        check(self.eval_batch_size >= 1, f"eval batch size must be >= 1, got {self.eval_batch_size!r}")
        check(self.checkpoint_every >= 1, f"checkpoint_every must be >= 1, got {self.checkpoint_every!r}")
        check(self.keep_checkpoints >= 1, f"keep_checkpoints must be >= 1, got {self.keep_checkpoints!r}")
        check(self.scan_unroll >= 1, f"scan_unroll must be >= 1, got {self.scan_unroll!r}")
        return self


def preset(name: str, overrides: dict[str, Any] | None = None) -> TrainConfig:
    """Named configurations; `overrides` uses dotted keys, e.g. {"vae.latent": 32, "epochs": 5}.

    paper:   360k maps (60k per type), 40 epochs, batch 256 (section II-A/C). GPU.
    default: what `make train-vae` runs: 6 x 5000 maps, 12 epochs, batch 256; finishes on
             a 2-core CPU within ~15 min including data generation and the figure.
    smoke:   6 x 60 maps, 2 epochs, batch 16: seconds on a CPU (tests).
    """
    choice("preset", name, PRESETS)
    base = {
        "paper": TrainConfig(preset="paper"),
        "default": TrainConfig(preset="default", maps_per_family=5000, epochs=12),
        "smoke": TrainConfig(preset="smoke", maps_per_family=60, epochs=2, batch_size=16,
                             eval_batch_size=256, checkpoint_every=1),
    }[name]
    return replace_config(base, overrides)


# ---------------------------------------------------------------- data

@dataclasses.dataclass
class Split:
    """One split on the host. maps (N, H, W) metres relative to the base (mjx_loco.dataset);
    windows (W, n) int32 indices into maps, oldest first (n = 1: every map once);
    labels (W,) int terrain-family ids (into mjx_loco.terrain.FAMILIES) of each window."""

    maps: np.ndarray
    windows: np.ndarray
    labels: np.ndarray

    def __len__(self) -> int:
        return int(self.windows.shape[0])

    def inputs(self, idx) -> np.ndarray:
        """Windows idx in the dataset's layout: (k, H, W) for n = 1, else (k, n, H, W)."""
        x = self.maps[self.windows[np.asarray(idx)]]
        return x[:, 0] if self.windows.shape[1] == 1 else x


@dataclasses.dataclass
class VAEData:
    train: Split
    held: Split
    families: tuple
    info: dict = dataclasses.field(default_factory=dict)  # dataset config, generation time, ...


def dataset_config(cfg: TrainConfig):
    """The mjx_loco.dataset config this run trains on (paper II-A defaults but the size and seed)."""
    from mjx_loco import dataset as D

    return D.DatasetConfig(maps_per_family=cfg.maps_per_family, families=tuple(cfg.families), seed=cfg.data_seed)


def _split_of(ds, cfg: TrainConfig):
    from mjx_loco import dataset as D

    return D.split(ds, cfg.heldout_fraction, seed=cfg.data_seed)


def expected_sizes(cfg: TrainConfig) -> tuple[int, int]:
    """(train, held-out) sample counts of cfg without generating any map (same split code on a
    map-less stand-in), so bad batch sizes are refused before any work starts."""
    from mjx_loco import dataset as D
    from mjx_loco import terrain as T

    dcfg = dataset_config(cfg)
    D.check_config(dcfg)
    nf, tl = dcfg.n_traj_per_family, dcfg.traj_len
    labels = np.repeat(np.array([T.family_id(f) for f in dcfg.families], np.int32), nf)
    stub = D.Dataset(np.zeros((len(labels), tl, 0, 0), np.float32), labels, np.zeros(len(labels)),
                     np.zeros((len(labels), tl, 0)), dcfg)
    n = cfg.vae.history
    check(n <= tl, f"history n {n} must be <= the dataset's trajectory length {tl}")
    tr_, he = _split_of(stub, cfg)
    return tr_.n_traj * (tl - n + 1), he.n_traj * (tl - n + 1)


def check_sizes(cfg: TrainConfig, n_train: int, n_held: int) -> None:
    check(cfg.batch_size <= n_train,
          f"batch size {cfg.batch_size} is larger than the training set ({n_train} samples); "
          "lower the batch size or raise --maps-per-family")
    check(n_held >= 1, "the held-out split is empty; raise --maps-per-family or heldout_fraction")


def load_dataset(cfg: TrainConfig):
    """(train, held-out, info): the kinematic dataset of section II-A (generated or read from the
    cache), split by whole trajectories (mjx_loco.dataset.split, stratified by terrain type)."""
    from mjx_loco import dataset as D

    dcfg = dataset_config(cfg)
    t0 = time.perf_counter()
    ds = D.load_or_generate(dcfg, cfg.cache_dir)
    info = {"dataset": config_to_dict(dcfg), "dataset_time_s": time.perf_counter() - t0,
            "cache": str(D.cache_path(dcfg, cfg.cache_dir))}
    train_ds, held_ds = _split_of(ds, cfg)
    return train_ds, held_ds, info


def make_data(train_ds, held_ds, history: int, info: dict | None = None) -> VAEData:
    """Splits of history-n windows (n = 1: single maps) from mjx_loco.dataset.Dataset objects."""
    from mjx_loco import terrain as T

    def split(d) -> Split:
        maps, _ = d.flat_maps()
        win = d.window_indices(history)
        labels = np.repeat(np.asarray(d.labels), d.traj_len - history + 1)
        return Split(np.asarray(maps, np.float32), win, labels)

    return VAEData(split(train_ds), split(held_ds), tuple(T.FAMILIES), info=dict(info or {}))


def load_data(cfg: TrainConfig) -> VAEData:
    """load_dataset + make_data for cfg's history."""
    train_ds, held_ds, info = load_dataset(cfg)
    return make_data(train_ds, held_ds, cfg.vae.history, info)


def to_device(split: Split, cfg: M.VAEConfig) -> tuple[jax.Array, jax.Array]:
    """-> (normalised maps (N, H, W) float32, windows (W, n) int32) on the default device, one transfer each."""
    maps = M.normalize(jax.device_put(np.asarray(split.maps, np.float32)), cfg)
    return maps, jax.device_put(np.asarray(split.windows, np.int32))


def gather(maps, windows, idx):
    """Device gather of a batch: windows[idx] of the normalised maps -> (B, H, W, n) NHWC."""
    x = jnp.take(maps, jnp.take(windows, idx, axis=0), axis=0)  # (B, n, H, W)
    return jnp.moveaxis(x, 1, -1)


# ---------------------------------------------------------------- jitted steps

@flax.struct.dataclass
class TrainState:
    params: Any
    opt_state: Any


def make_optimizer(cfg: TrainConfig):
    return optax.adam(cfg.lr)  # section II-C: Adam, lr 0.001


def make_train_epoch(cfg: TrainConfig, n_train: int) -> Callable:
    """(state, maps (N,H,W), windows (n_train,n), key) -> (state, [total, recon, kl] epoch means).

    Shuffles with `key`, drops the last partial batch (like a drop_last DataLoader), and
    runs the Adam steps in one lax.scan.
    """
    vcfg, B = cfg.vae, cfg.batch_size
    nb = n_train // B
    model, tx = M.VAE(vcfg), make_optimizer(cfg)

    def loss_fn(params, x, eps):
        x_hat, mu, logvar = model.apply({"params": params}, x, eps)
        total, recon, kl = losses.vae_loss(M.target_of(x, vcfg), x_hat, mu, logvar, vcfg.beta)  # eq. (4)
        return total, (recon, kl)

    grad_fn = jax.value_and_grad(loss_fn, has_aux=True)

    def train_epoch(state: TrainState, maps, windows, key):
        kperm, keps = jax.random.split(key)
        perm = jax.random.permutation(kperm, n_train)[: nb * B].reshape(nb, B)

        def step(carry, inp):
            params, opt_state = carry
            i, idx = inp
            x = gather(maps, windows, idx)
            eps = jax.random.normal(jax.random.fold_in(keps, i), (B, vcfg.latent), x.dtype)  # eq. (3)
            (total, (recon, kl)), g = grad_fn(params, x, eps)
            updates, opt_state = tx.update(g, opt_state, params)
            return (optax.apply_updates(params, updates), opt_state), jnp.stack([total, recon, kl])

        (params, opt_state), ms = jax.lax.scan(step, (state.params, state.opt_state),
                                               (jnp.arange(nb), perm), unroll=cfg.scan_unroll)
        return TrainState(params=params, opt_state=opt_state), jnp.mean(ms, axis=0)

    return train_epoch


def make_evaluate(cfg: TrainConfig, n: int) -> Callable:
    """(params, maps (N,H,W), windows (n,hist), key) -> [total, recon, kl, recon_mu] means over all n windows.

    total/recon/kl use a sampled z with eps from `key` (the training objective, eq. (4));
    recon_mu reconstructs from mu, the deterministic latent the policy uses.
    """
    vcfg = cfg.vae
    EB = min(cfg.eval_batch_size, n)
    nb = -(-n // EB)
    model = M.VAE(vcfg)

    def evaluate(params, maps, windows, key):
        idx = jnp.minimum(jnp.arange(nb * EB), n - 1).reshape((nb, EB))  # last batch padded, masked
        w_all = (jnp.arange(nb * EB) < n).astype(maps.dtype).reshape((nb, EB))

        def body(acc, inp):
            i, ix, w = inp
            x = gather(maps, windows, ix)
            eps = jax.random.normal(jax.random.fold_in(key, i), (EB, vcfg.latent), x.dtype)
            x_hat, mu, logvar = model.apply({"params": params}, x, eps)
            tgt = M.target_of(x, vcfg)
            total, recon, kl = losses.per_sample(tgt, x_hat, mu, logvar, vcfg.beta)
            x_mu = model.apply({"params": params}, mu, method=M.VAE.decode)
            recon_mu = losses.mse_per_sample(tgt, x_mu)
            return acc + jnp.stack([jnp.sum(w * v) for v in (total, recon, kl, recon_mu)]), None

        acc, _ = jax.lax.scan(body, jnp.zeros(4, maps.dtype), (jnp.arange(nb), idx, w_all))
        return acc / n

    return evaluate


_COMPILED: dict = {}


def compiled_fns(cfg: TrainConfig, state: TrainState, train_dev, held_dev, key):
    """AOT-compiled (epoch, evaluate) with their compile times; reused within a process for the
    same shapes and traced config (a resumed or repeated run in one process compiles once)."""
    shapes = (tuple(train_dev[0].shape), tuple(train_dev[1].shape), tuple(held_dev[0].shape),
              tuple(held_dev[1].shape), jax.default_backend())
    k_ep = ("epoch", cfg.vae, cfg.lr, cfg.batch_size, cfg.scan_unroll, shapes)
    k_ev = ("eval", cfg.vae, cfg.eval_batch_size, shapes)
    if k_ep not in _COMPILED:
        t0 = time.perf_counter()
        fn = jax.jit(make_train_epoch(cfg, int(train_dev[1].shape[0])), donate_argnums=0)
        _COMPILED[k_ep] = (fn.lower(state, *train_dev, key).compile(), time.perf_counter() - t0)
    else:
        _COMPILED[k_ep] = (_COMPILED[k_ep][0], 0.0)
    if k_ev not in _COMPILED:
        t0 = time.perf_counter()
        fn = jax.jit(make_evaluate(cfg, int(held_dev[1].shape[0])))
        _COMPILED[k_ev] = (fn.lower(state.params, *held_dev, key).compile(), time.perf_counter() - t0)
    else:
        _COMPILED[k_ev] = (_COMPILED[k_ev][0], 0.0)
    out = _COMPILED[k_ep], _COMPILED[k_ev]
    if len(_COMPILED) > 16:  # an ablation compiles one pair per run; keep memory bounded
        for k in list(_COMPILED)[:-2]:
            del _COMPILED[k]
    return out


# ---------------------------------------------------------------- run directory

def _load_metrics(workdir: Path) -> dict | None:
    p = workdir / "metrics.json"
    if not p.exists():
        return None
    try:
        return json.loads(p.read_text())
    except json.JSONDecodeError:
        return None


def _check_resumable(stored: dict, cfg: TrainConfig, workdir: Path) -> None:
    """A resumed run must keep its config; only `epochs` (and where the cache lives) may change."""
    now = config_to_dict(cfg)
    ignore = {"epochs", "cache_dir"}
    diff = sorted(k for k in set(now) | set(stored) if k not in ignore and now.get(k) != stored.get(k))
    check(not diff, f"--resume of {str(workdir)!r} with a different config ({', '.join(diff)}); "
                    "pass the run's own settings or use --force")


def _write_config(workdir: Path, cfg: TrainConfig, data: VAEData) -> None:
    from mjx_loco._compat import versions

    write_json(workdir / "config.json", {"train": config_to_dict(cfg), "dataset": data.info.get("dataset"),
                                         "families": list(data.families), "versions": versions()})


def train_and_evaluate(config: TrainConfig, workdir: str | Path, resume: bool = False,
                       data: VAEData | None = None, log: Callable[[str], None] = print,
                       progress_every_s: float = 0.0) -> dict:
    """Train one CNN-VAE; write config, metrics, tensorboard, checkpoints and the figure into workdir.

    resume=True continues from the newest checkpoint in workdir (epoch k -> k+1). `data`
    (host arrays) may be passed to share one dataset across runs (the ablation does).
    progress_every_s: seconds between epoch progress lines (0: every epoch; the last always prints).
    Returns the metrics dict (also in metrics.json).
    """
    from mjx_loco.vae import checkpoint as C
    from mjx_loco.vae import figures

    cfg = config.validate()
    workdir = Path(workdir)
    t_wall = time.perf_counter()
    if resume and (workdir / "config.json").exists():
        _check_resumable(json.loads((workdir / "config.json").read_text())["train"], cfg, workdir)

    vcfg = cfg.vae
    key = jax.random.PRNGKey(cfg.seed)
    k_init, k_train, k_eval = jax.random.split(key, 3)
    tx = make_optimizer(cfg)
    params = M.init_params(vcfg, k_init)
    state = TrainState(params=params, opt_state=tx.init(params))

    # Resume first (a damaged checkpoint is refused before anything is written).
    ckpt_dir = workdir / C.CKPT_SUBDIR
    start, history = 0, []
    prev = _load_metrics(workdir) if resume else None
    if resume and C.latest_epoch(ckpt_dir) is not None:
        start, _, params, opt_state = C.restore(workdir, opt_state_target=state.opt_state)
        state = TrainState(params=params, opt_state=opt_state)
        history = [e for e in (prev or {}).get("epochs", []) if e["epoch"] <= start]
        check(len(history) == start, f"metrics.json of {str(workdir)!r} lacks epochs 1..{start} of its checkpoint; "
                                     "use --force to start again")
        log(f"resuming {vcfg.name} from epoch {start}")

    t0 = time.perf_counter()
    if data is None:
        check_sizes(cfg, *expected_sizes(cfg))
        data = load_data(cfg)
    data_time = time.perf_counter() - t0
    n_train, n_held = len(data.train), len(data.held)
    check_sizes(cfg, n_train, n_held)
    check(data.train.windows.shape[1] == cfg.vae.history,
          f"data windows hold {data.train.windows.shape[1]} maps but the VAE's history is {cfg.vae.history}")

    workdir.mkdir(parents=True, exist_ok=True)
    _write_config(workdir, cfg, data)

    # Dataset on the device once, normalised (section II-B input), NHWC.
    train_dev = to_device(data.train, vcfg)
    held_dev = to_device(data.held, vcfg)

    (epoch_fn, t_epoch_compile), (eval_fn, t_eval_compile) = compiled_fns(cfg, state, train_dev, held_dev, k_train)

    metrics = {
        "name": vcfg.name, "latent": vcfg.latent, "history": vcfg.history, "out_maps": vcfg.out_maps,
        "n_train": n_train, "n_heldout": n_held, "batches_per_epoch": n_train // cfg.batch_size,
        "compile_time_s": {"train_epoch": t_epoch_compile, "evaluate": t_eval_compile},
        "data_time_s": data_time, "data_info": {k: v for k, v in data.info.items() if k != "dataset"},
        "units": "losses in normalised units; *_m2 = recon * scale^2 in m^2",
        "scale": vcfg.scale, "epochs": history, "finished": False,
    }
    if prev and "compile_time_s" in prev:
        metrics["earlier_sessions"] = prev.get("earlier_sessions", []) + [
            {k: prev.get(k) for k in ("compile_time_s", "data_time_s", "wall_time_s")}]

    from tensorboardX import SummaryWriter

    writer = SummaryWriter(str(workdir / "tb"))
    mngr = C.manager(ckpt_dir, max_to_keep=cfg.keep_checkpoints)
    meta = {"vae": config_to_dict(vcfg), "train": config_to_dict(cfg), "dataset": data.info.get("dataset"),
            "families": list(data.families)}
    prog = Progress(max(cfg.epochs - start, 1), label=f"vae {vcfg.name} epoch", every_s=progress_every_s)
    try:
        for epoch in range(start, cfg.epochs):
            t0 = time.perf_counter()
            state, tm = epoch_fn(state, *train_dev, jax.random.fold_in(k_train, epoch))
            tm = np.asarray(tm)  # blocks: the epoch's compute ends here
            t_train = time.perf_counter() - t0
            t0 = time.perf_counter()
            hm = np.asarray(eval_fn(state.params, *held_dev, k_eval))
            t_eval = time.perf_counter() - t0
            if not np.all(np.isfinite(tm)):
                raise FloatingPointError(f"non-finite training loss at epoch {epoch + 1}: {tm}")
            rec = {"epoch": epoch + 1,
                   "train": dict(zip(("total", "recon", "kl"), map(float, tm))),
                   "heldout": dict(zip(("total", "recon", "kl", "recon_mu"), map(float, hm))),
                   "train_time_s": t_train, "eval_time_s": t_eval}
            history.append(rec)
            for split in ("train", "heldout"):
                for k, v in rec[split].items():
                    writer.add_scalar(f"{split}/{k}", v, epoch + 1)
            writer.add_scalar("time/train_epoch_s", t_train, epoch + 1)
            writer.flush()
            write_json(workdir / "metrics.json", metrics)  # before the save: a kill between leaves metrics ahead
            if (epoch + 1) % cfg.checkpoint_every == 0 or epoch + 1 == cfg.epochs:
                C.save(mngr, epoch + 1, state.params, state.opt_state, meta)
            prog.update(epoch + 1 - start, extra=f"(epoch {epoch + 1}) train {tm[0]:.4g} held-out {hm[0]:.4g} "
                                                  f"recon {hm[1]:.4g} kl {hm[2]:.4g} [{t_train:.2f}s]")
    finally:
        mngr.close()
        writer.close()

    last = history[-1]
    metrics.update(
        finished=len(history) == cfg.epochs and history[-1]["epoch"] == cfg.epochs,
        final={"train": last["train"], "heldout": last["heldout"],
               "heldout_recon_m2": last["heldout"]["recon"] * vcfg.scale ** 2,
               "heldout_recon_mu_m2": last["heldout"]["recon_mu"] * vcfg.scale ** 2},
        train_time_s=sum(e["train_time_s"] for e in history),
        wall_time_s=time.perf_counter() - t_wall,
    )
    t0 = time.perf_counter()
    figures.reconstructions(state.params, vcfg, data.held, data.families,
                            workdir / "reconstructions.png", seed=cfg.seed, dpi=cfg.figure_dpi)
    metrics["figure_time_s"] = time.perf_counter() - t0
    write_json(workdir / "metrics.json", metrics)
    return metrics


def read_config(workdir: str | Path) -> TrainConfig:
    """TrainConfig stored in a run's config.json."""
    p = Path(workdir) / "config.json"
    if not p.exists():
        raise UsageError(f"no config.json in {str(workdir)!r}")
    return config_from_dict(TrainConfig, json.loads(p.read_text())["train"])
