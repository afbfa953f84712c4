"""Is the env's jitted policy step bound by the device, or does the GPU wait on the host? (a GPU probe)

    python experiments/env_trace.py [--envs 4096] [--steps 2] [--reps 3] [--out FILE]

Why: in session 28 the controller's warm QP solve, called alone one batch at a time, left the GPU
idle for ~1.6 ms of each 5.5 ms call while the host dispatched its ~100 kernels
(experiments/warm_gap.py). The env runs that solve 30 times per policy step inside one jitted
program (a scan over the substeps), with MJX's physics in between. XLA runs such a loop by
launching each kernel of its body from the host, iteration after iteration, so if the host's
launches are slower than the kernels the GPU waits there too. This traces `--steps` policy steps
of bench.env's full env (the default closed chain, per-env terrain, the heuristic planner) and
of its bare physics, and reports device kernel time against the device's busy span and the wall
time per call, so the idle share is a measurement rather than a guess.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import jax
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from experiments.warm_gap import trace_summary  # noqa: E402
from mjx_loco.bench.env import _canon, bare_runner, env_runner, make_envs  # noqa: E402
from mjx_loco.env import EnvConfig  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--envs", type=int, default=4096)
    ap.add_argument("--steps", type=int, default=2, help="policy steps per timed call")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--variants", default="full,bare", help="comma-separated: full, bare")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    for k in ("envs", "steps", "reps"):
        if getattr(a, k) < 1:
            raise SystemExit(f"--{k} {getattr(a, k)} must be >= 1")
    variants = [v.strip() for v in a.variants.split(",") if v.strip()]
    for v in variants:
        if v not in ("full", "bare"):
            raise SystemExit(f"--variants: {v!r} is not one of full, bare")
    E = make_envs(EnvConfig(), variants)
    env = E["_reset_primary"]
    st = jax.block_until_ready(jax.jit(lambda k: _canon(jax.vmap(env.reset)(k)))(
        jax.random.split(jax.random.PRNGKey(0), a.envs)).replace(metrics={}))   # as the runners return it
    out = {"device": jax.devices()[0].device_kind, "jax": jax.__version__, "envs": a.envs, "steps": a.steps,
           "n_substeps": env.cfg.n_substeps, "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "rows": {}}
    for v in variants:
        run = bare_runner(E[v], a.steps) if v == "bare" else env_runner(E[v], a.steps, [])
        t0 = time.perf_counter()
        fn = jax.jit(lambda s: run(s)[0]).lower(st).compile()
        compile_s = time.perf_counter() - t0
        jax.block_until_ready(fn(st))
        ts = []
        for _ in range(a.reps):
            t0 = time.perf_counter()
            jax.block_until_ready(fn(st))
            ts.append(time.perf_counter() - t0)
        tr = trace_summary(fn, (st,), 1, top=15)
        tr.pop("device_lines", None)
        row = {"compile_s": compile_s, "median_s": float(np.median(ts)), "times_s": ts,
               "ms_per_policy_step": float(np.median(ts)) / a.steps * 1e3, "trace": tr}
        if "error" not in tr and tr["device_span_s_per_call"]:
            row["idle_frac_of_span"] = 1.0 - tr["kernel_s_per_call"] / tr["device_span_s_per_call"]
            print(f"{v:5s} {a.envs} envs: {row['ms_per_policy_step']:.1f} ms per policy step; trace: kernels "
                  f"{tr['kernel_s_per_call'] * 1e3:.1f} ms in {tr['kernels_per_call']:.0f} launches over a span of "
                  f"{tr['device_span_s_per_call'] * 1e3:.1f} ms (idle {100 * row['idle_frac_of_span']:.1f} %), "
                  f"wall {tr['wall_s_per_call'] * 1e3:.1f} ms; compile {compile_s:.0f} s", flush=True)
            for k in tr["top_kernels"][:8]:
                print(f"    {k['s_per_call'] * 1e3:8.2f} ms  x{k['count_per_call']:.0f}  {k['name'][:80]}", flush=True)
        else:
            print(f"{v}: {row['ms_per_policy_step']:.1f} ms per policy step; no device kernels in the trace "
                  f"({tr.get('error', 'no GPU plane')})", flush=True)
        out["rows"][v] = row
        if a.out:
            with open(a.out, "w") as f:
                json.dump(out, f, indent=1)
    if a.out:
        print("wrote", a.out)


if __name__ == "__main__":
    main()
