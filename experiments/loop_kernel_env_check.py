"""The loop kernel (QPSettings.loop="pallas") inside the env: one policy step against XLA's loop.

    python -m experiments.loop_kernel_env_check [--envs 2] [--seed 0]

Why: tests/test_qp_fused.py checks the kernel on QPs; this checks it in the env's vmapped step
(30 ms of 1 kHz TSID, warm starts carried) on the CPU, where it is interpreted. Closed-loop
float32 rounding compounds over the 30 ms, so the kernel's qpos difference from XLA's loop is
compared with the difference between two XLA programs of the same math (matvec "einsum" against
"reduce", a speed-only setting). ~5 minutes on 2 CPU cores (three env compiles).
"""
from __future__ import annotations

import argparse
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from mjx_loco.env import EnvConfig, LocoEnv


def _step(cfg: EnvConfig, envs: int, seed: int):
    e = LocoEnv(cfg)
    s = jax.jit(jax.vmap(e.reset))(jax.random.split(jax.random.PRNGKey(seed), envs))
    return jax.jit(jax.vmap(e.step))(s, jnp.zeros((envs, 6)))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--envs", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    if a.envs < 1:
        raise SystemExit(f"--envs {a.envs} must be >= 1")
    base = EnvConfig(terrain_obs="none")
    reduce = dataclasses.replace(base, qp=dataclasses.replace(base.qp, matvec="reduce"),
                                 qp_tick=dataclasses.replace(base.qp_tick, matvec="reduce"))
    out = {"xla": _step(base, a.envs, a.seed), "xla_reduce": _step(reduce, a.envs, a.seed),
           "pallas": _step(base.with_qp(loop="pallas"), a.envs, a.seed)}
    q = {k: np.asarray(v.data.qpos) for k, v in out.items()}
    for k, v in out.items():
        print(f"{k:10s} qp/prim_res mean {float(v.metrics['qp/prim_res'].mean()):.3e}")
    print(f"max |qpos| difference after one policy step: loop kernel vs XLA {np.abs(q['pallas'] - q['xla']).max():.1e}, "
          f"XLA reduce vs einsum {np.abs(q['xla_reduce'] - q['xla']).max():.1e}")


if __name__ == "__main__":
    main()
