"""Self-describing CNN-VAE checkpoints (orbax CheckpointManager).

Layout of a run directory:  RUN/checkpoints/<epoch>/{params, opt_state, meta}
  params     the Flax params pytree
  opt_state  the optax Adam state (for --resume)
  meta       JSON: {"format", "epoch", "vae": VAEConfig dict, "train": TrainConfig dict, "dataset": ...}

`load(path)` needs nothing but the path: it reads `meta` first, rebuilds the
VAEConfig, then restores the params into a freshly initialised tree of the right shapes.

    cfg, params = load("runs/vae-paper-m16")
    mu = encode(params, cfg, maps)        # maps: (B, 20, 40) metres relative to the base
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import logging
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp

from mjx_loco.common import UsageError, config_from_dict
from mjx_loco.vae import model as M

FORMAT = "mjx_loco.vae/1"
CKPT_SUBDIR = "checkpoints"

# orbax logs every save/restore at INFO through absl; keep the CLI output readable.
logging.getLogger("absl").setLevel(logging.WARNING)


@contextlib.contextmanager
def _quiet():
    """While restoring, orbax warns about damaged files before raising; we report them in one line."""
    log = logging.getLogger("absl")
    old = log.level
    log.setLevel(logging.ERROR)
    try:
        yield
    finally:
        log.setLevel(old)


def _ocp():
    import orbax.checkpoint as ocp  # imported lazily: it is slow to import and only needed here

    return ocp


def manager(ckpt_dir: str | Path, *, max_to_keep: int | None = 2, read_only: bool = False):
    """read_only: for restoring (never creates the directory; keeps every step)."""
    ocp = _ocp()
    # (orbax's own read_only option logs two warnings per call; create=False + no max_to_keep
    # gives a manager that neither creates nor deletes anything.)
    opts = ocp.CheckpointManagerOptions(max_to_keep=None if read_only else max_to_keep, create=not read_only)
    return ocp.CheckpointManager(Path(ckpt_dir).resolve(), options=opts,
                                 item_names=("params", "opt_state", "meta"))


SUMS = "mjx_sha256.json"


def save(mngr, epoch: int, params, opt_state, meta: dict) -> None:
    """One atomic save of params + optimizer state + the config that rebuilds them.

    Waits for orbax to commit, then records a sha256 of every file of the step in
    <epoch>/mjx_sha256.json, so a damaged checkpoint is refused with one clear line before
    orbax parses it (orbax's own failure on damaged array files is a page of async tracebacks).
    """
    ocp = _ocp()
    meta = dict(meta, format=FORMAT, epoch=int(epoch))
    mngr.save(int(epoch), args=ocp.args.Composite(
        params=ocp.args.StandardSave(params),
        opt_state=ocp.args.StandardSave(opt_state),
        meta=ocp.args.JsonSave(meta)))
    mngr.wait_until_finished()
    step_dir = Path(mngr.directory) / str(int(epoch))
    if step_dir.is_dir():
        tmp = step_dir / (SUMS + ".tmp")
        tmp.write_text(json.dumps(_file_sums(step_dir), indent=0, sort_keys=True))
        tmp.replace(step_dir / SUMS)


def _file_sums(step_dir: Path) -> dict:
    out = {}
    for f in sorted(step_dir.rglob("*")):
        if f.is_file() and f.name not in (SUMS, SUMS + ".tmp"):
            out[str(f.relative_to(step_dir))] = hashlib.sha256(f.read_bytes()).hexdigest()
    return out


def verify(step_dir: Path) -> None:
    """UsageError if the step's files differ from the sums recorded at save time (no sums: no check)."""
    p = step_dir / SUMS
    if not p.exists():
        return
    try:
        want = json.loads(p.read_text())
    except json.JSONDecodeError:
        raise UsageError(f"corrupt checkpoint {str(step_dir)!r}: unreadable {SUMS}") from None
    for rel, digest in want.items():
        f = step_dir / rel
        if not f.is_file():
            raise UsageError(f"corrupt checkpoint {str(step_dir)!r}: missing file {rel}")
        if hashlib.sha256(f.read_bytes()).hexdigest() != digest:
            raise UsageError(f"corrupt checkpoint {str(step_dir)!r}: {rel} does not match its checksum")


def _one_line(e: BaseException) -> str:
    msg = str(e).strip().splitlines()
    return f"{type(e).__name__}: {msg[0][:160]}" if msg else type(e).__name__


def resolve(path: str | Path) -> tuple[Path, int | None]:
    """A run dir, its checkpoints/ dir or one step dir -> (checkpoints dir, step or None = latest)."""
    p = Path(path)
    if not p.exists():
        raise UsageError(f"checkpoint {str(p)!r} not found (expected a run directory with {CKPT_SUBDIR}/)")
    if (p / CKPT_SUBDIR).is_dir():
        return p / CKPT_SUBDIR, None
    if p.is_dir() and p.name.isdigit() and (p / "meta").exists():
        return p.parent, int(p.name)
    if p.is_dir():
        return p, None
    raise UsageError(f"checkpoint {str(p)!r} is not a directory (expected a run directory with {CKPT_SUBDIR}/)")


def latest_epoch(ckpt_dir: str | Path) -> int | None:
    d = Path(ckpt_dir)
    if not d.is_dir():
        return None
    steps = [int(c.name) for c in d.iterdir() if c.is_dir() and c.name.isdigit() and (c / "meta").exists()]
    return max(steps) if steps else None


def read_meta(path: str | Path) -> tuple[Path, int, dict]:
    """(checkpoints dir, epoch, meta dict) of the latest (or the named) checkpoint."""
    ckpt_dir, step = resolve(path)
    step = latest_epoch(ckpt_dir) if step is None else step
    if step is None:
        raise UsageError(f"no checkpoint in {str(path)!r} (no {CKPT_SUBDIR}/<epoch>/ with meta)")
    verify(ckpt_dir / str(step))
    ocp = _ocp()
    try:
        with _quiet():
            mngr = manager(ckpt_dir, max_to_keep=None, read_only=True)
            meta = mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
    except Exception as e:  # orbax raises many types on damaged files
        raise UsageError(f"corrupt checkpoint {str(ckpt_dir / str(step))!r}: {_one_line(e)}") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT or "vae" not in meta:
        raise UsageError(f"corrupt checkpoint {str(ckpt_dir / str(step))!r}: meta is not a {FORMAT} record")
    return ckpt_dir, step, meta


def restore(path: str | Path, opt_state_target: Any = None) -> tuple[int, dict, Any, Any]:
    """-> (epoch, meta, params, opt_state or None). opt_state needs its target tree (from optax init)."""
    ckpt_dir, step, meta = read_meta(path)
    ocp = _ocp()
    try:
        cfg = config_from_dict(M.VAEConfig, meta["vae"]).validate()
        # abstract target (shapes, dtypes, the default device): nothing to compute or compile
        dev = jax.sharding.SingleDeviceSharding(jax.devices()[0])
        target = jax.tree.map(lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=dev), M.param_shapes(cfg))
        items = dict(params=ocp.args.StandardRestore(target))
        if opt_state_target is not None:
            items["opt_state"] = ocp.args.StandardRestore(opt_state_target)
        with _quiet():
            mngr = manager(ckpt_dir, max_to_keep=None, read_only=True)
            out = mngr.restore(step, args=ocp.args.Composite(**items))
        params = out["params"]
        shapes_ok = jax.tree.structure(params) == jax.tree.structure(target) and all(
            a.shape == b.shape for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(target)))
    except UsageError:
        raise
    except Exception as e:
        raise UsageError(f"corrupt checkpoint {str(ckpt_dir / str(step))!r}: {_one_line(e)}") from None
    if not shapes_ok:
        raise UsageError(f"corrupt checkpoint {str(ckpt_dir / str(step))!r}: params do not match its config")
    return step, meta, params, (out.get("opt_state") if opt_state_target is not None else None)


def load(path: str | Path) -> tuple[M.VAEConfig, dict]:
    """Path of a run dir (or its checkpoints/ or one checkpoints/<epoch>/) -> (VAEConfig, params).

    Works in a fresh process with no flags: the config comes from the checkpoint itself.
    Missing or damaged checkpoints raise UsageError with a one-line message.
    """
    _, meta, params, _ = restore(path)
    return config_from_dict(M.VAEConfig, meta["vae"]), params


def _encode(params, x, cfg: M.VAEConfig):
    return M.VAE(cfg).apply({"params": params}, x, method=M.VAE.encode)


def _reconstruct(params, x, cfg: M.VAEConfig):
    mu, logvar = M.VAE(cfg).apply({"params": params}, x, method=M.VAE.encode)
    return M.VAE(cfg).apply({"params": params}, mu, method=M.VAE.decode), mu, logvar


_encode_jit = jax.jit(_encode, static_argnums=2)
_reconstruct_jit = jax.jit(_reconstruct, static_argnums=2)


def encode(params, cfg: M.VAEConfig, maps, *, with_logvar: bool = False):
    """Raw maps (metres relative to the base; (B,20,40), or (B,n,20,40) for history n) -> mu (B, m).

    mu is the latent the policy observes (deterministic; no sampling).
    """
    x = M.normalize(M.to_nhwc(maps, cfg), cfg)
    mu, logvar = _encode_jit(params, jnp.asarray(x), cfg)
    return (mu, logvar) if with_logvar else mu


def reconstruct(params, cfg: M.VAEConfig, maps) -> tuple[jax.Array, jax.Array]:
    """Raw maps -> (reconstruction from mu in metres, (B, H, W, out_maps); mu (B, m))."""
    x = M.normalize(M.to_nhwc(maps, cfg), cfg)
    x_hat, mu, _ = _reconstruct_jit(params, jnp.asarray(x), cfg)
    return M.denormalize(x_hat, cfg), mu


__all__ = ["load", "encode", "reconstruct", "read_meta", "restore", "save", "manager", "latest_epoch"]


def _main(argv=None) -> None:
    """`python -m mjx_loco.vae.checkpoint RUN_DIR`: load a checkpoint with no other flags and describe it."""
    import argparse
    import sys

    class _AP(argparse.ArgumentParser):
        def error(self, message):
            raise UsageError(message)

    ap = _AP(prog="python -m mjx_loco.vae.checkpoint", description=_main.__doc__)
    ap.add_argument("path", help="run directory, its checkpoints/ or one checkpoints/<epoch>/")
    a = ap.parse_args(argv)
    _, meta, params, _ = restore(a.path)
    cfg = config_from_dict(M.VAEConfig, meta["vae"])
    n = sum(int(x.size) for x in jax.tree.leaves(params))
    print(f"{cfg.name}: epoch {meta['epoch']}, {n} parameters, latent {cfg.latent}, history {cfg.history}, "
          f"out_maps {cfg.out_maps}, beta {cfg.beta}, normalisation (x - {cfg.offset}) / {cfg.scale}",
          file=sys.stdout)


def main(argv=None) -> int:
    from mjx_loco.common import cli_main

    return cli_main(_main)(argv)


if __name__ == "__main__":
    raise SystemExit(main())
