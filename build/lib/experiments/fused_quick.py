"""Quick GPU check of the fused QP kernel against the XLA solver on random TSID-sized QPs.

    python experiments/fused_quick.py [--batch 16384] [--n 42] [--m 58] [--iters 50]

Random feasible QPs (equalities, one-sided and free rows), warm-started from a 1 %-perturbed
solution; prints QPs/s of both backends (median of 5 timed calls) and their difference from a
float64 XLA solve (first 256 QPs). A smoke check for the device, not the benchmark (bench.qp).
"""
import argparse
import time

import numpy as np
import jax
import jax.numpy as jnp

from mjx_loco.qp import QPSettings, QPWarmStart, solve


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=16384)
    ap.add_argument("--n", type=int, default=42)
    ap.add_argument("--m", type=int, default=58)
    ap.add_argument("--iters", type=int, default=50)
    ap.add_argument("--warps", default="8,16")
    a = ap.parse_args()
    rng = np.random.default_rng(0)
    B, n, m = 1024, a.n, a.m
    L = rng.normal(size=(B, n, n))
    P = L @ np.swapaxes(L, 1, 2) / n + 1e-2 * np.eye(n)
    q = rng.normal(size=(B, n)) * 3
    A = rng.normal(size=(B, m, n))
    ax = np.einsum("bij,bj->bi", A, rng.normal(size=(B, n)))
    l, u = ax - rng.uniform(0.1, 1, (B, m)), ax + rng.uniform(0.1, 1, (B, m))
    k = m // 6
    l[:, :k] = u[:, :k] = ax[:, :k]
    l[:, k:2 * k] = -np.inf
    u[:, 2 * k:3 * k] = np.inf
    idx = np.arange(a.batch) % B
    f32 = lambda x: jnp.asarray(x[idx], jnp.float32)  # noqa: E731
    args = tuple(f32(x) for x in (P, q, A, l, u))
    prev = solve(args[0], args[1] * 1.01, *args[2:], QPSettings.warm(300, backend="xla"))
    warm = QPWarmStart(x=prev.x, z=prev.z, y=prev.y, rho=prev.rho)
    R = min(256, a.batch)
    with jax.enable_x64(True):
        ref = solve(*(np.asarray(x[:R], np.float64) for x in (P, q, A, l, u)),
                    QPSettings.warm(a.iters, backend="xla", max_cond=1e6),
                    warm=QPWarmStart(*(np.asarray(v[:R], np.float64) for v in (prev.x, prev.z, prev.y)),
                                     rho=np.asarray(prev.rho[:R], np.float64)))
        x64 = np.asarray(ref.x)
    rows = [("xla", QPSettings.warm(a.iters, backend="xla"))] + [
        (f"pallas-w{w}", QPSettings.warm(a.iters, backend="pallas", pallas_warps=int(w))) for w in a.warps.split(",")]
    print(f"{jax.devices()[0].device_kind}, jax {jax.__version__}, batch {a.batch}, n={n}, m={m}, {a.iters} it")
    for name, st in rows:
        t0 = time.perf_counter()
        try:
            s = jax.block_until_ready(solve(*args, st, warm=warm))
        except Exception as e:  # report and go on: one failing kernel variant must not hide the rest
            msg = "".join(ch for ch in repr(e) if ch.isprintable())
            print(f"| {name} | FAILED | {msg[:3000]} |", flush=True)
            continue
        first = time.perf_counter() - t0
        ts = []
        for _ in range(5):
            t0 = time.perf_counter()
            jax.block_until_ready(solve(*args, st, warm=warm))
            ts.append(time.perf_counter() - t0)
        med = float(np.median(ts))
        x = np.asarray(s.x[:R], np.float64)
        err = np.abs(x - x64).max(-1) / np.maximum(1, np.abs(x64).max(-1))
        print(f"| {name} | {a.batch / med:.3g} QPs/s | {med * 1e3:.2f} ms | first {first:.1f} s | "
              f"err vs f64 median {np.median(err):.1e} max {err.max():.1e} | nonfinite "
              f"{int((~np.isfinite(np.asarray(s.x))).sum())} |", flush=True)


if __name__ == "__main__":
    main()
