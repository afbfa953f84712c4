"""Host-side references for the batched ADMM: OSQP (C) and a float64 NumPy loop.

`osqp_solve` wraps the OSQP 1.x Python API (a test/benchmark dependency, imported
lazily). `numpy_admm` runs the same condensed iteration as `admm._admm_loop` in
float64 with plain loops, so tests can check the JAX (and Pallas) iteration count
and arithmetic step by step.
"""
from __future__ import annotations

import time
from typing import NamedTuple

import numpy as np


class OSQPResult(NamedTuple):
    x: np.ndarray        # (B, n) OSQP's last iterate (check `solved`)
    y: np.ndarray        # (B, m)
    status: list         # OSQP status strings
    solved: np.ndarray   # (B,) bool: status == "solved"
    iters: np.ndarray    # (B,) int
    solve_time: np.ndarray  # (B,) s, OSQP's own solve timer (setup excluded)
    wall_time: float     # s, setup + solve of the whole batch, host clock


def osqp_solve(P, q, A, l, u, eps: float = 1e-9, polish: bool = True, max_iter: int = 1_000_000,
               **settings) -> OSQPResult:
    """Solve each QP of a batch with OSQP (C), one at a time, on one CPU core.

    P (B,n,n), q (B,n), A (B,m,n), l/u (B,m), float64. `eps` sets eps_abs = eps_rel.
    Extra keyword arguments go to OSQP's setup (e.g. adaptive_rho=False).
    """
    import osqp
    import scipy.sparse as sp

    P, q, A, l, u = (np.asarray(a, np.float64) for a in (P, q, A, l, u))
    B, n = q.shape
    m = l.shape[1]
    X = np.full((B, n), np.nan)
    Y = np.full((B, m), np.nan)
    status, iters, st = [], np.zeros(B, int), np.zeros(B)
    t0 = time.perf_counter()
    for i in range(B):
        s = osqp.OSQP()
        Pi = 0.5 * (P[i] + P[i].T)
        s.setup(sp.csc_matrix(np.triu(Pi)), q[i], sp.csc_matrix(A[i]), l[i], u[i], eps_abs=eps,
                eps_rel=eps, polishing=polish, max_iter=max_iter, verbose=False, **settings)
        r = s.solve()
        status.append(r.info.status)
        iters[i] = r.info.iter
        st[i] = r.info.solve_time
        if r.x is not None:
            X[i], Y[i] = r.x, r.y
    wall = time.perf_counter() - t0
    solved = np.array([s == "solved" for s in status])
    return OSQPResult(X, Y, status, solved, iters, st, wall)


def rel_err(x, x_ref):
    """Per-QP ||x - x_ref||_inf / max(1, ||x_ref||_inf) (the issue's accuracy measure)."""
    x = np.asarray(x, np.float64)
    x_ref = np.asarray(x_ref, np.float64)
    return np.abs(x - x_ref).max(-1) / np.maximum(1.0, np.abs(x_ref).max(-1))


def numpy_admm(P, q, A, l, u, iters, rho=0.1, sigma=1e-6, alpha=1.6, rho_eq_scale=1e3, rho_min=1e-6,
               z0=None, y0=None, inf_bound=1e20, max_cond=None):
    """Unscaled condensed ADMM (no Ruiz scaling, no ρ update) for one QP, float64.

    Same iteration as admm._admm_loop with QPSettings(scaling=0, rho_updates=()), including its
    conditioning guard when `max_cond` is given (σ raised to ||K||_inf / max_cond, see admm._factor).
    Returns (x, z, y).
    """
    P, q, A, l, u = (np.asarray(a, np.float64) for a in (P, q, A, l, u))
    n, m = q.shape[0], l.shape[0]
    l = np.clip(l, -inf_bound, inf_bound)
    u = np.clip(u, -inf_bound, inf_bound)
    free = (l <= -inf_bound) & (u >= inf_bound)
    eq = (u - l < 1e-4) & ~free
    r = np.where(free, rho_min, np.where(eq, rho_eq_scale * rho, rho))
    K0 = 0.5 * (P + P.T) + A.T @ (r[:, None] * A)
    if max_cond is not None:
        sigma = max(sigma, np.abs(K0).sum(axis=1).max() / max_cond)
    K = K0 + sigma * np.eye(n)
    Kinv = np.linalg.inv(K)
    S = A @ Kinv @ A.T
    c = -A @ Kinv @ q
    z = np.clip(np.zeros(m) if z0 is None else np.asarray(z0, np.float64), l, u)   # as admm: z0 in [l, u]
    y = np.zeros(m) if y0 is None else np.asarray(y0, np.float64)
    for _ in range(iters):
        zt = S @ (r * z - y) + c
        v = alpha * zt + (1 - alpha) * z
        zn = np.clip(v + y / r, l, u)
        y = y + r * (v - zn)
        z = zn
    x = Kinv @ (A.T @ (r * z - y) - q)
    return x, z, y
