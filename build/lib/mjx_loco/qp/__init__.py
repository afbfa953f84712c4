"""Batched OSQP-style ADMM for small dense QPs (the TSID solver).

    from mjx_loco.qp import solve, QPSettings
    sol = solve(P, q, A, l, u)                                   # cold, default settings
    sol = solve(P, q, A, l, u, QPSettings.warm(), warm=sol)      # warm-started, few iterations

See `admm.py` for the algorithm, `tsid_like.py` for TSID-shaped test QPs and
`reference.py` for the OSQP (C) reference used by the tests and the benchmark.
"""
from mjx_loco.qp.admm import (FLAG_BOUNDS_INVERTED, FLAG_FACTOR_FAILED, FLAG_NONFINITE_INPUT,
                              FLAG_NONFINITE_OUTPUT, FLAG_NOT_CONVERGED, FLAG_PRIMAL_INFEASIBLE, FLAG_POLISHED,
                              FLAGS_FAILED, QPSettings, QPSolution, QPWarmStart, solve)

__all__ = ["solve", "QPSettings", "QPSolution", "QPWarmStart", "FLAG_NONFINITE_INPUT",
           "FLAG_BOUNDS_INVERTED", "FLAG_FACTOR_FAILED", "FLAG_NONFINITE_OUTPUT", "FLAG_NOT_CONVERGED",
           "FLAG_PRIMAL_INFEASIBLE", "FLAG_POLISHED", "FLAGS_FAILED"]
