"""Shims over the jax versions we support (0.10.x on CPU, 0.11.x on CUDA).

Keep every version-dependent call here so the rest of the code is plain jax.
"""
from __future__ import annotations

import jax

JAX_VERSION = tuple(int(x) for x in jax.__version__.split(".")[:3] if x.isdigit())


def on_gpu() -> bool:
    return jax.default_backend() in ("gpu", "cuda", "rocm")


def versions() -> dict:
    """Versions and device, for BENCHMARKS.md and run metadata."""
    import importlib.metadata as md

    out = {"jax": jax.__version__, "backend": jax.default_backend(),
           "device": str(jax.devices()[0].device_kind)}
    for pkg in ("jaxlib", "mujoco", "mujoco-mjx", "brax", "flax", "optax", "orbax-checkpoint"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            out[pkg] = None
    return out
