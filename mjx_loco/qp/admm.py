"""Batched, fixed-iteration, OSQP-style ADMM for small dense QPs (the TSID solver).

Problem (OSQP form, Stellato et al. 2020, eq. (1)), for every QP of a batch:

    minimise   1/2 x^T P x + q^T x
    subject to l <= A x <= u

Shapes: P (..., n, n), q (..., n), A (..., m, n), l and u (..., m); the leading
axes are batch axes (broadcast against each other). Bounds may be +-inf; a row
with l == u is an equality.

Algorithm: OSQP's ADMM (Stellato et al. 2020, Algorithm 1) with ρ per row
(equality rows ρ_eq = 1e3·ρ, free rows RHO_MIN) and over-relaxation α. In its
*condensed* form: because the x-update is linear in (z, y),

    x̃  = K^-1 (-q + A^T (ρ∘z - y)),          K = P + σI + A^T diag(ρ) A
    z̃  = A x̃ = S (ρ∘z - y) + c,              S = A K^-1 A^T,  c = -A K^-1 q
    v   = α z̃ + (1-α) z
    z⁺  = Π_[l,u](v + y/ρ)
    y⁺  = y + ρ∘(v - z⁺)

so one iteration is a single m×m matvec plus elementwise work. K is factored
once per QP (and once more at each ρ update); S, c and L^-1 are formed then.
OSQP's x-update also has σ·x^k on its right-hand side; the condensed loop
carries no x, so it uses a lagged proximal centre x_c (q_eff = q - σ x_c),
refreshed every `prox_every` iterations, at each ρ update, and taken from the
warm start's x. The fixed point is therefore the QP's own solution. (Dropping
the term instead solves P + σI, whose bias is large on the TSID QPs: after
scaling their force block has eigenvalues near σ.)

After the iterations, optional polishing (OSQP section 4.2, static-shaped, with
primal-dual active-set rounds, see `_polish`) gives the accuracy of the cold
default; the controller's warm-started setting skips it.

Also as OSQP: modified Ruiz equilibration of the KKT matrix plus cost scaling
(`scaling` iterations), and ρ adaptation at fixed iterations (`rho_updates`;
OSQP's rule ρ ← ρ·sqrt(r_prim_rel / r_dual_rel)), which keeps every shape
static so the whole solve is one jit-able, vmap-free batched program.

Robustness: inputs are sanitised (non-finite P, q, A entries -> 0; NaN bounds ->
free), bounds are clipped to ±`inf_bound`, a failed factorisation is replaced by
a diagonal one, and outputs are made finite. Each case sets a bit in
`QPSolution.flags`; nothing returned is ever NaN or inf.

All matrix products use precision=HIGHEST: JAX's default float32 matmul on NVIDIA
GPUs is TF32, which destroys ADMM accuracy (see shared/notes/platform.md).
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Any, Optional, Tuple

import jax
import jax.numpy as jnp
from flax import struct

from mjx_loco.common import UsageError

HIGHEST = jax.lax.Precision.HIGHEST

# OSQP constants (osqp/include/constants.h)
RHO_MIN = 1e-6          # ρ of free rows (both bounds infinite)
RHO_MAX = 1e6
RHO_TOL = 1e-4          # u - l below this (scaled) => equality row
MIN_SCALING = 1e-4
MAX_SCALING = 1e4
DIVISION_TOL = 1e-30
_TINY = 1e-30           # |v| below this is flushed to 0 before LAPACK calls (subnormals)

# Bits of QPSolution.flags
FLAG_NONFINITE_INPUT = 1     # NaN/inf in P, q or A, or NaN in l/u: replaced (entries -> 0, NaN bound -> free)
FLAG_BOUNDS_INVERTED = 2     # some row has l > u: the QP is infeasible by its bounds alone
FLAG_FACTOR_FAILED = 4       # K was not numerically positive definite (non-convex P, overflow): replaced
FLAG_NONFINITE_OUTPUT = 8    # an iterate overflowed; returned values were zeroed / clipped
FLAG_NOT_CONVERGED = 16      # residuals above eps_abs + eps_rel * scale (OSQP's termination test)
FLAG_PRIMAL_INFEASIBLE = 32  # the last y step is a primal infeasibility certificate (OSQP's test)
FLAG_POLISHED = 64           # informational: the polished solution was accepted (settings.polish_rounds > 0)
# Flags that mean "x is not a solution of the QP that was asked".
FLAGS_FAILED = (FLAG_NONFINITE_INPUT | FLAG_BOUNDS_INVERTED | FLAG_FACTOR_FAILED
                | FLAG_NONFINITE_OUTPUT | FLAG_PRIMAL_INFEASIBLE)


# QPSettings.factor_halves values: XLA's recursion, or the halves in the top-level kernels at a precision
HALVES = ("off", "ieee", "x3")
# QPSettings.backend values: XLA ops, the fused Pallas kernel (qp/fused.py), or pallas on a GPU when allowed
BACKENDS = ("xla", "pallas", "auto")
TRIANGULAR = ("trsm", "blocked", "blocked_chol", "auto")   # QPSettings.triangular
LOOPS = ("xla", "pallas", "auto")          # QPSettings.loop
SCALES = ("xla", "pallas", "auto")         # QPSettings.scale
MATVECS = ("einsum", "reduce", "symmetric")   # QPSettings.matvec
FACTOR_PRODUCTS = ("einsum", "reduce")        # QPSettings.factor_products
FACTOR_TOPS = ("xla", "pallas", "auto")       # QPSettings.factor_top
FACTOR_GEMMS = ("xla", "pallas", "pallas_x3", "pallas_x3_gram", "auto")  # QPSettings.factor_gemms

@dataclasses.dataclass(frozen=True)
class QPSettings:
    """Solver settings. Hashable: `solve` treats them as static (one compile per settings).

    The defaults are the cold-start setting: they meet the issue's float32 accuracy target on
    the TSID-shaped QPs of tsid_like (tests/test_qp.py::test_tsid_cold_default_accuracy).
    Why they differ from OSQP's: those QPs are badly scaled (forces in N next to accelerations,
    a force regulariser of ~1e-3), so after Ruiz + cost scaling the force block of P has
    eigenvalues near σ = 1e-6. ADMM alone converges slowly along those flat directions, so
    accuracy comes from polishing (an active-set KKT solve) seeded by ADMM: a smaller initial ρ
    (1e-2; OSQP's 0.1 + its ρ rule converged worse on them) with five ρ re-estimations and
    1200 iterations to recover on other QPs (random box-constrained ones need ρ ~ 0.4 and
    200 iterations left too many with a wrong active set; on the controller's own QPs in single
    support, whose swing-leg directions are flat, 400 and 800 iterations left the p99 error
    above 1e-2 in tests/test_qp_controller.py's draw), six polishing rounds
    (primal-dual active-set updates) and ten refinement steps (δ = 1e-6 is also near those
    eigenvalues, so OSQP's 3 steps leave a visible bias).
    """
    iters: int = 1200                # total ADMM iterations (fixed; no early exit)
    rho: float = 1e-2                # initial ρ of inequality rows (scaled problem); OSQP: 0.1 (see below)
    sigma: float = 1e-6              # proximal regularisation of K (scaled problem); OSQP default
    # cap on cond(K) (σ is raised per QP to reach it, see _factor); None = 1e6 in float32
    # (error of S ~ ε·cond ≈ 0.06, far from the divergence at 2/α - 1), 1e12 in float64
    max_cond: Optional[float] = None
    alpha: float = 1.6               # over-relaxation; OSQP default
    rho_eq_scale: float = 1e3        # ρ_eq = rho_eq_scale·ρ on equality rows; OSQP's RHO_EQ_OVER_RHO_INEQ
    rho_min: float = RHO_MIN         # ρ of free rows
    scaling: int = 10                # Ruiz equilibration iterations (0 = off); OSQP default 10
    # Start the equilibration from the warm start's scaling (QPSolution.scale_d/e/c) instead of
    # the identity, then run `scaling` Ruiz steps from there. Any positive diagonal scaling
    # leaves the QP's solution unchanged; only conditioning depends on it. For a QP that changes
    # little between calls (the 1 kHz loop), one step from the last call's scaling stays near
    # the Ruiz fixed point at a tenth of the passes over P and A, except for a few calls after a
    # jump in P (a touchdown). Off here (a cold solve has nothing to start from); the controller
    # turns it on with scaling=1 (control.tsid.controller_qp_settings has the closed-loop
    # numbers). A warm start without a scaling starts from the identity. XLA backend only.
    warm_scaling: bool = False
    rho_updates: Tuple[int, ...] = (50, 100, 150, 200, 300, 400, 600, 800, 1000)  # ρ re-estimated (refactors K)
    eps_abs: float = 1e-3            # only for FLAG_NOT_CONVERGED (OSQP defaults)
    eps_rel: float = 1e-3
    eps_prim_inf: float = 1e-4       # only for FLAG_PRIMAL_INFEASIBLE (OSQP default)
    inf_bound: float = 1e20          # |bound| >= this is infinite; all bounds are clipped to it
    polish_rounds: int = 6           # polishing solves (one (n+m)² KKT LU each; 0 = off), see _polish
    polish_delta: float = 1e-6       # KKT regularisation δ of polishing (scaled problem); OSQP default
    polish_refine: int = 10          # iterative-refinement steps of polishing (OSQP: 3), see below
    prox_every: int = 25             # refresh the proximal centre every k iterations (0 = only at ρ updates)
    unroll: int = 1                  # lax.fori_loop unroll factor (speed only)
    # "einsum" (batched dot) or "reduce" (multiply + sum): speed only. "symmetric": the loop kernel
    # (loop="pallas") alternates S w and Sᵀ w between iterations (S is symmetric; qp/fused.py
    # _runner); XLA's loop runs it as einsum. In either form the loop kernel loads L⁻¹Aᵀ and L⁻¹
    # only at the proximal refreshes, in row chunks (qp/fused.py _loop_kernel, session 22).
    matvec: str = "einsum"
    # How _factor gets L⁻¹ and L⁻¹Aᵀ from L = chol(K): "trsm" (one batched triangular solve for
    # [Aᵀ, I], jax.scipy.linalg.solve_triangular) or "blocked" (L⁻¹ by recursive 2×2 blocking with
    # batched matmuls, `tri_inv_blocked`, then L⁻¹Aᵀ as one matmul). Same algebra; the same cold
    # accuracy in the tests. "auto": blocked_chol (below) on a GPU, trsm elsewhere. Why: on an H100 (session 8,
    # experiments/setup_breakdown.py, 16384 closed-chain QPs) the two products took 116 ns per QP
    # blocked against 240 trsm, and the warm 50-iteration solve 814 against 931 ns; on the CPU
    # blocked was slower (43 against 33 ms as a stage, session 7) and costs ~3 s more compile per
    # solve program (BENCHMARKS.md). "blocked_chol": L⁻¹ straight from K by a recursive blocked
    # Cholesky fused with the same recursion (`chol_inv_blocked`), so no library Cholesky (104 ns
    # per QP of the 814 above) runs at all. Session 9, H100, same probe: 119.5 ns for the stage
    # against 99.1 + 92.4 for the Cholesky and the blocked inverse, the controller's warm solve 618
    # against 667 ns (with the loop kernel 410 against 488); auto picks it since. The default stays trsm so that the cold default is one program
    # everywhere; the controller's settings use "auto" (control.tsid.controller_qp_settings).
    # A Pallas factorisation kernel (K, L⁻¹, L⁻¹Aᵀ, S in 16×16 tiles) and a one-kernel
    # factor+iterations solve were tried and timed slower than XLA's factor on an H100
    # (BENCHMARKS.md, "The factor kernel and the one-kernel solve, timed"), so they were removed;
    # the code is in git history at commit cf4c826. "lanes" (sessions 15-20: one QP per GPU thread
    # in unrolled scalar code) was removed in session 21: Triton cannot compile it in practical time
    # at the controller's size (BENCHMARKS.md, "The lanes kernels do not compile"; code at 31ea918).
    triangular: str = "trsm"
    # How the blocked factorisations (triangular="blocked", "blocked_chol") form the products of
    # their recursion (L21 = K21 X11ᵀ, the Schur complement, X21 = -X22 L21 X11): "einsum" (batched
    # dots at HIGHEST precision; on an H100, by their sizes in session 29's trace, cuBLAS FFMA gemms
    # with 32 × 32 tiles for these 19 × 19 and 9 × 10 blocks) or "reduce" (multiply + sum, which
    # XLA emits as its own fused loops). Same algebra, the sums in another order; speed only. On an
    # H100, 16384 controller QPs (n 38, m 42), the controller's warm solve took 2.84 against 3.03 ms
    # streamed with "reduce", three alternations on one machine (session 32, BENCHMARKS.md). The controller sets "reduce"
    # (control.tsid.controller_qp_settings); the default stays "einsum", the product the blocked
    # factorisations were first timed with.
    factor_products: str = "einsum"
    # How triangular="blocked_chol" runs the top level of its recursion (K split in two halves):
    # "xla" (chol_inv_blocked's products, then L⁻¹'s finiteness check and fallback as XLA ops) or
    # "pallas" (two kernels per QP with in-register float32 dots: qp/fused.py chol_top_schur and
    # chol_top_assemble, which also does the check, the fallback and, for the loop kernel, L⁻¹
    # padded to its tile; interpreted off the GPU). The levels below stay XLA's. "auto": pallas on
    # a GPU in float32. Same algebra, the sums in another order. On an H100 (session 33, 16384
    # controller QPs) the warm solve took 2.43 against 2.64 ms streamed with the top level's
    # products as einsums, and 2.42 against 2.82 for the session's starting code (BENCHMARKS.md).
    # The controller uses "auto"; the default stays "xla" (the cold default is then one program
    # everywhere).
    factor_top: str = "xla"
    # How the factor forms its three products K0 = P̄ + Āᵀdiag(ρ)Ā (with the conditioning guard's σ
    # and dK), L⁻¹Āᵀ and S = (L⁻¹Āᵀ)ᵀ(L⁻¹Āᵀ): "xla" (einsums: cuBLAS gemms and XLA fusions on a GPU),
    # or one Pallas kernel per QP for K0 and one for L⁻¹Āᵀ with S (qp/fused.py k_call, gram_call),
    # with IEEE float32 dots ("pallas") or 3xTF32 dots on the tensor cores ("pallas_x3"; emulated in
    # float32 off the GPU). L⁻¹Āᵀ and S by the kernel only with triangular "blocked" or
    # "blocked_chol" (trsm makes L⁻¹Āᵀ in its solve). Float32 only; interpreted off the GPU.
    # "pallas_x3_gram": L⁻¹Āᵀ and S by the 3xTF32 kernel, K0 by XLA (cuBLAS, with diag(ρ)Ā from the
    # scale kernel). "auto": pallas_x3_gram on a GPU in float32, xla elsewhere.
    # Why (H100, session 35, 16384 controller QPs, one process, alternated): pallas 12.28 ms and
    # pallas_x3 2.388 against xla 2.421 streamed; in pallas_x3's trace the K kernel took 422 µs
    # against XLA's 311 (gemm 204 + K0 fusion 107), the Gram kernel 324 against cuBLAS's 407
    # (238 + 169). Hence this mode: K stays XLA's and only the Gram products move. Timed in a second
    # call: 2.349 ms against 2.439 for xla and 2.372 for pallas_x3, alternated in one process. The
    # solver's default stays "xla"; the controller uses "auto" (BENCHMARKS.md, session 35).
    factor_gemms: str = "xla"
    # With factor_gemms "pallas" or "pallas_x3", and the scale kernel running for the loop kernel
    # (Ā padded to its tile: QPSettings.scale/loop/residuals on the kernels, iters > 0, no polishing):
    # True makes K0, σ and dK inside the scale kernel (fused.scale_call's k_out, 8 warps) instead of
    # in k_call, so P̄ is never written and read back. Elsewhere K0 comes from k_call. Session 34,
    # after a ptxas screen (136 registers at 8 warps with 3xTF32 dots). Timed on an H100 in session 35
    # (16384 controller QPs, alternated in one process): 2.440 ms streamed against 2.388 for pallas_x3
    # without it, and 13.34 against 12.28 with pallas; slower both ways, so nothing sets it.
    factor_k_in_scale: bool = False
    # With the scale, loop and residual kernels and the Gram kernel (factor_gemms "pallas",
    # "pallas_x3" or "pallas_x3_gram" with a blocked triangular), how the factor's products reach
    # the loop kernel's tiles: True, Ā padded with zero rows to the tile height M (as the cuBLAS
    # gemms of factor_gemms="xla" need, so L⁻¹Āᵀ (n, M) and S (M, M) come out padded); False, Ā and
    # diag(ρ)Ā at their true m rows, the Gram kernel writes L⁻¹Āᵀ (n, M) and S (m, M) with zero
    # columns past m, and kernel B of the factor's top level writes only the padded L⁻¹ (the
    # unpadded one is read by nothing then). Same numbers (zeros either way); speed only. Why
    # (session 36): at n 38, m 42, 16384 QPs, the zero rows and the unread L⁻¹ were ~0.55 GB of
    # the warm solve's ~3.3 GB of HBM traffic, and every stage but the loop kernel ran near the
    # card's bandwidth. On two H100s, alternated in one process: 2.234 -> 2.138 and 2.183 -> 2.083 ms
    # streamed (the Gram kernel 325 -> 297 µs, K's gemm 202 -> 171, kernel B 159 -> 134, the scale
    # kernel 289 -> 276). The controller sets False (BENCHMARKS.md, session 36).
    pad_a_rows: bool = True
    # With pad_a_rows=False in effect and factor_top's kernels (elsewhere ignored): True pads the
    # columns of S and L⁻¹Āᵀ (m of them) and of L⁻¹ (n) only to a multiple of 4, so rows stay 16-byte
    # aligned, not to the loop kernel's power-of-2 tiles; the loop kernel masks the columns past
    # them (ptxas: 196 registers against 193, the same 4-wide loads). Same numbers; speed only. At
    # n 38, m 42 the zero columns to 64 are ~2.5k floats a QP. On an H100, alternated in one process:
    # 2.139 -> 2.117 ms streamed (kernel B 134 -> 127 µs; the Gram kernel's time did not move, so
    # its writes do not bound it). The controller sets True (BENCHMARKS.md, session 36).
    narrow_cols: bool = False
    # Leaf size of blocked_chol's recursion below the top level (chol_inv_blocked's `leaf`): blocks
    # of at most this many rows are factored by unrolled scalar code. Speed only. 8 splits the
    # controller's 19-row halves into leaves of 4-5 rows; 10 (leaves of 9-10, one level fewer) took
    # 2.196 against 2.083 ms streamed, and 20 (the halves as leaves) 2.257 against 2.092, on an H100
    # in session 36 (BENCHMARKS.md).
    factor_leaf: int = 8
    # With factor_top's kernels, how the top level's two halves are factored: "off", by XLA's
    # recursion (chol_inv_blocked); "ieee" or "x3", inside the two kernels, kernel A making
    # X11 = chol(K11 + σI)⁻¹ and kernel B X22 from the Schur complement, each by one more level of
    # 2 × 2 blocking over leaves factored in registers (qp/fused.py _half_inv_chol; for 32 < n ≤ 64),
    # with the kernels' products at IEEE float32 or as 3xTF32. Same algebra, other rounding (leaves
    # of 9-10 rows, not 4-5). Why (session 36's trace, H100): the recursion ran as ~28 small XLA
    # fusions, ~260 µs per 16384 controller QPs.
    # On an H100 (session 37, BENCHMARKS.md) "ieee" with top_warps=1 streamed the warm solve in
    # 2.100 against 2.120 and 2.108 against 2.141 ms (two calls; 2.207 and 2.505 at 2 and 4 warps,
    # "x3" 2.135), with bench.qp's accuracy unchanged; but in one closed-loop env run the fraction of
    # policy steps whose worst ms had a primal residual ≤ 1e-3 fell from 0.825 to 0.773, so nothing
    # sets it until a second run settles that.
    factor_halves: str = "off"
    # The first `eq_rows` rows of A are equalities (l = u; u is not read), kept exactly in every
    # x-update instead of iterated on with ρ_eq: the ADMM then runs on the other m − eq_rows rows
    # only (the x-update of OSQP's splitting with Ēx = b̄ as a hard constraint, which is the ADMM
    # of the QP reduced to Ēx = b̄'s null space). 0: off (every row is iterated on, OSQP's way).
    # How (admm._eliminate): K = P̄ + σI + Ā_inᵀdiag(ρ)Ā_in is factored as before (ρ = 0 on the
    # equality rows), and with Q_e an orthonormal basis of L⁻¹Ēᵀ (from the Cholesky of its Gram
    # block of S), the inequality rows' L⁻¹Āᵀ and L⁻¹ are projected off span(Q_e); the loop then
    # runs unchanged on m − eq_rows rows (the loop kernel's tile: 32 rows instead of 64 for the
    # controller's 42 with 14 equalities; fused._loop_kernel_eq makes the elimination in registers).
    # The equality rows' y is the x-update's multiplier λ.
    # Why (sessions 38-39, CPU): on 128 closed-chain single-stance controller QPs with bench.qp's
    # warm protocol (experiments/eq_elim.py --prescale 10), the median error against OSQP at 50
    # iterations fell from 6.7e-3 to 2.2e-4 (p99 6.2e-2 to 4.2e-2).
    # Costs: in float32 the elimination's rounding is ε·cond(S_ee)·‖x‖ (cond(S_ee) ~1e4 there). One
    # step of iterative refinement on Ēx = b̄ at the end meets the equality rows to ~1e-5 (median
    # 3e-6 / 6e-6 on 48 such QPs, XLA / loop kernel; ~2e-3 without it), but the x it moves is off
    # the inequality rows' z by as much: in closed loop (CPU, 8 envs × 20 policy steps,
    # docs/bench/cpu-s39/bench_env_8x20_*.txt) the per-step mean primal residual had a median of
    # 1.6e-3 against the full solve's 2.9e-6, and 0.188 of the steps kept it ≤ 1e-3 against 0.881.
    # So it fails the controller's closed-loop residual target and nothing sets it. Needs the warm
    # setting (no ρ update within the iterations, no polishing); rows dependent at float32's
    # precision (pivot of S_ee < fused.EQ_PIVOT_MIN·ε·max diag) give a finite solve flagged
    # FLAG_FACTOR_FAILED.
    eq_rows: int = 0
    # "xla": the solver below, as XLA ops. "pallas": the whole solve as one fused kernel per QP
    # (qp/fused.py; warm setting and float32 only; interpreted off the GPU). "auto": pallas on a
    # GPU when the settings allow it, else xla. Same algorithm, same results up to rounding.
    # The default is "xla" (the controller's too). On an H100 in session 6 the kernel ran the
    # open-chain env 13 % faster than XLA with the same residuals; on an H200 in session 7, without
    # the normal rows, it tied on the open chain and ran the closed chain (the env default, m = 58)
    # 7 % faster, with twice XLA's median closed-loop residual (BENCHMARKS.md). On an H100 in
    # session 8 it walked the 1024 flat envs as well as XLA, but ran the env 2 % slower than XLA
    # with 10 Ruiz steps, and it cannot take the warm-started scaling the controller now uses.
    backend: str = "xla"
    # How the XLA backend runs its ADMM iterations: "xla" (a fori_loop of batched ops, which
    # streams S from HBM every iteration) or "pallas" (one kernel per QP that keeps S, L⁻¹Aᵀ and
    # L⁻¹ on chip for all iterations: qp/fused.py loop_call; float32, and no ρ update inside the
    # iteration budget, i.e. the warm setting; interpreted off the GPU). "auto": pallas on a GPU
    # when allowed, else xla. The setup (scaling, factorisation) stays XLA's either way, so it
    # works with warm_scaling. On an H100 (session 9, experiments/setup_breakdown.py, 16384 QPs of
    # n 50 / m 58) the 50 iterations took 174.7 ns per QP against 340 for XLA's loop; the
    # controller uses "auto" (control.tsid.controller_qp_settings). The solver's default stays
    # "xla" (the cold default's ρ updates need it). (A "lanes" loop, one QP per GPU thread, was
    # removed in session 21 with triangular="lanes": see there.)
    loop: str = "xla"
    # Triton warps per program of the fused kernels (speed only). 16: on an H100, 16384 random
    # n 42 / m 58 QPs at 50 iterations, the whole-solve kernel (backend="pallas") ran at 0.31M,
    # 0.86M, 1.08M, 0.78M QPs/s with 4, 8, 16, 32 (experiments/fused_quick.py, docs/bench/h100-s6/).
    # The loop kernel (loop="pallas") holds only S through its iterations and runs best with 2:
    # the controller's setting sets 2 (control.tsid.controller_qp_settings; session 10, bench.qp
    # loopk-* rows, 2.68M-3.36M QPs/s at 2 warps against 2.31M-2.57M at 16, H100). Since session 35
    # it sets 1: the loop kernel took 561 against 687 µs per 16384 QPs (BENCHMARKS.md, session 35).
    pallas_warps: int = 16
    # Triton warps per program of the two top-level kernels (factor_top; speed only). 4 as the scale
    # and residual kernels. ptxas (sm_90a, n 38) gives kernel A 39 / 71 / 255 registers at 4 / 2 / 1
    # warps (24 B spilled at 1) and kernel B 72 / 110 / 224. On an H100 (session 35, 16384 controller
    # QPs, alternated in one process) the warm solve streamed in 2.205 ms at 4 and at 2 warps, and in
    # 2.219 at 1 (BENCHMARKS.md), so 4 stays.
    top_warps: int = 4
    # Triton warps per program of the Gram kernel (factor_gemms' L⁻¹Āᵀ and S; speed only). None: the
    # kernel's own, 4 for 3xTF32 dots and 8 for IEEE ones (qp/fused.py _GRAM_WARPS, from session 34's
    # ptxas screen). ptxas (sm_90a, the controller's 3xTF32 kernel, session 36): 126 registers at 4
    # and at 8 warps, no spills, 48 wgmma against 88. Timed on an H100 in session 37 (alternated in
    # one process): 8 warps streamed the warm solve in 2.562 against 2.120 ms, so None (4) stays.
    gram_warps: Optional[int] = None
    # True: P is used as given, not replaced by (P + Pᵀ)/2 (XLA backend). For callers whose P is
    # symmetric by construction (up to rounding), as the controller's is: forming Pᵀ took two
    # transposing passes over P, 158 of the warm solve's 3,895 µs of kernels at 16384 QPs on an
    # H100 (session 28, experiments/warm_gap.py trace; the saving shows only since _ruiz reads P's
    # norms along rows, BENCHMARKS.md). A non-symmetric P is then not an error but another QP
    # (K's lower triangle is what the factorisation reads).
    p_symmetric: bool = False
    # How the XLA backend sanitises and equilibrates P, q, A: "xla" (_ruiz's batched reductions) or
    # "pallas" (one kernel per QP that loads P and A once and runs every Ruiz step in registers:
    # qp/fused.py scale_call; float32; interpreted off the GPU). "auto": pallas on a GPU in float32,
    # else xla. Same algebra as _ruiz, up to the order of rounding (tests/test_qp_fused.py). Why:
    # XLA's one warm-started step read P and A four times in ~8 kernels, ~0.5 ms of the
    # controller's 3.56 ms warm solve at 16384 QPs on an H100 (session 28's trace); the kernel takes
    # 234 µs of it (session 29). The default stays "xla" (one program everywhere); the controller
    # uses "auto" (control.tsid.controller_qp_settings).
    scale: str = "xla"
    # The same for the residuals after the iterations: "xla" (A x, P x, Aᵀ y and the primal-
    # infeasibility test's Āᵀ Δy as four batched reductions over A and P) or "pallas" (one kernel
    # per QP, one pass over P and A: qp/fused.py residual_call; float32). "auto": pallas on a GPU
    # in float32. Polishing's residuals (the cold default) stay XLA's. The controller uses "auto".
    # With both kernels the controller's warm solve took 3.28 against 3.70-3.75 ms per 16384 QPs
    # streamed on an H100, alternated in one process (session 29, BENCHMARKS.md).
    residuals: str = "xla"

    @staticmethod
    def warm(iters: int = 25, **kw) -> "QPSettings":
        """The controller's warm-start setting: few iterations, no ρ update, no polishing.

        Pass the previous QPSolution as `warm=`: its (z, y) and its adapted ρ are
        reused, so no ρ re-estimation is needed.
        """
        kw.setdefault("rho_updates", ())
        kw.setdefault("polish_rounds", 0)
        return QPSettings(iters=iters, **kw)

    def with_backend(self, backend: str) -> "QPSettings":
        """A copy on `backend`. The fused kernel takes no start scaling, so moving a
        warm_scaling setting to "pallas"/"auto" restores OSQP's equilibration (10 steps from the
        identity), which the kernel does in registers: 13 % of its operation count
        (bench.qp.fused_floor) and no extra memory traffic. It iterates on every row, so moving an
        eq_rows setting to "pallas" sets eq_rows = 0 ("auto" keeps it and runs on XLA)."""
        kw = {"backend": backend}
        if backend != "xla" and self.warm_scaling:
            kw.update(warm_scaling=False, scaling=10)
        if backend == "pallas" and self.eq_rows:
            kw.update(eq_rows=0)
        return dataclasses.replace(self, **kw).validate()

    def validate(self) -> "QPSettings":
        def bad(msg):
            raise UsageError(msg)
        if not (isinstance(self.iters, int) and self.iters >= 0):
            bad(f"QPSettings.iters={self.iters!r}; must be an int >= 0")
        if not self.rho > 0:
            bad(f"QPSettings.rho={self.rho!r}; must be > 0")
        if not self.sigma > 0:
            bad(f"QPSettings.sigma={self.sigma!r}; must be > 0")
        if self.max_cond is not None and not self.max_cond > 1:
            bad(f"QPSettings.max_cond={self.max_cond!r}; must be > 1 or None")
        if not 0 < self.alpha < 2:
            bad(f"QPSettings.alpha={self.alpha!r}; must be in (0, 2)")
        if not (isinstance(self.scaling, int) and self.scaling >= 0):
            bad(f"QPSettings.scaling={self.scaling!r}; must be an int >= 0")
        if any((not isinstance(k, int)) or k <= 0 for k in self.rho_updates) or \
                list(self.rho_updates) != sorted(set(self.rho_updates)):
            bad(f"QPSettings.rho_updates={self.rho_updates!r}; must be increasing positive ints")
        if not (isinstance(self.polish_rounds, int) and self.polish_rounds >= 0):
            bad(f"QPSettings.polish_rounds={self.polish_rounds!r}; must be an int >= 0")
        if not (isinstance(self.polish_refine, int) and self.polish_refine >= 0):
            bad(f"QPSettings.polish_refine={self.polish_refine!r}; must be an int >= 0")
        if self.matvec not in MATVECS:
            bad(f"QPSettings.matvec={self.matvec!r}; allowed: {', '.join(MATVECS)}")
        if not (isinstance(self.prox_every, int) and self.prox_every >= 0):
            bad(f"QPSettings.prox_every={self.prox_every!r}; must be an int >= 0")
        if not (isinstance(self.unroll, int) and self.unroll >= 1):
            bad(f"QPSettings.unroll={self.unroll!r}; must be an int >= 1")
        if self.triangular not in TRIANGULAR:
            bad(f"QPSettings.triangular={self.triangular!r}; allowed: {', '.join(TRIANGULAR)}")
        if self.factor_products not in FACTOR_PRODUCTS:
            bad(f"QPSettings.factor_products={self.factor_products!r}; allowed: {', '.join(FACTOR_PRODUCTS)}")
        if self.factor_top not in FACTOR_TOPS:
            bad(f"QPSettings.factor_top={self.factor_top!r}; allowed: {', '.join(FACTOR_TOPS)}")
        if self.factor_gemms not in FACTOR_GEMMS:
            bad(f"QPSettings.factor_gemms={self.factor_gemms!r}; allowed: {', '.join(FACTOR_GEMMS)}")
        if self.factor_k_in_scale and self.factor_gemms not in ("pallas", "pallas_x3"):
            bad(f"QPSettings.factor_k_in_scale=True makes K0 with factor_gemms' kernel dots; got factor_gemms="
                f"{self.factor_gemms!r} (use 'pallas' or 'pallas_x3')")
        if self.factor_top == "pallas" and self.triangular != "blocked_chol":
            bad(f"QPSettings.factor_top='pallas' is the top level of triangular='blocked_chol'; got "
                f"triangular={self.triangular!r} (use factor_top='auto', which follows triangular='auto')")
        if self.backend not in BACKENDS:
            bad(f"QPSettings.backend={self.backend!r}; allowed: {', '.join(BACKENDS)}")
        if self.loop not in LOOPS:
            bad(f"QPSettings.loop={self.loop!r}; allowed: {', '.join(LOOPS)}")
        if self.loop == "pallas" and any(k < self.iters for k in self.rho_updates):
            bad(f"QPSettings.loop='{self.loop}' runs no ρ update; got rho_updates={self.rho_updates!r} within "
                f"iters={self.iters} (use rho_updates=(), as QPSettings.warm does, or loop='auto')")
        if self.scale not in SCALES:
            bad(f"QPSettings.scale={self.scale!r}; allowed: {', '.join(SCALES)}")
        if self.residuals not in SCALES:
            bad(f"QPSettings.residuals={self.residuals!r}; allowed: {', '.join(SCALES)}")
        if not isinstance(self.pad_a_rows, bool):
            bad(f"QPSettings.pad_a_rows={self.pad_a_rows!r}; must be True or False")
        if not isinstance(self.narrow_cols, bool):
            bad(f"QPSettings.narrow_cols={self.narrow_cols!r}; must be True or False")
        if self.factor_halves not in HALVES:
            bad(f"QPSettings.factor_halves={self.factor_halves!r}; allowed: {', '.join(HALVES)}")
        if not (isinstance(self.eq_rows, int) and self.eq_rows >= 0):
            bad(f"QPSettings.eq_rows={self.eq_rows!r}; must be an int >= 0")
        if self.eq_rows and (any(k < self.iters for k in self.rho_updates) or self.polish_rounds):
            bad(f"QPSettings.eq_rows={self.eq_rows} needs the warm setting (no ρ update within the iterations, "
                f"no polishing); got rho_updates={self.rho_updates!r} with iters={self.iters}, polish_rounds="
                f"{self.polish_rounds} (use QPSettings.warm(k, eq_rows=...))")
        if self.eq_rows and self.backend == "pallas":
            bad(f"QPSettings.eq_rows={self.eq_rows} runs on the XLA backend (with its loop kernel); got "
                f"backend='pallas' (use backend='xla')")
        if not (isinstance(self.factor_leaf, int) and 2 <= self.factor_leaf <= 64):
            bad(f"QPSettings.factor_leaf={self.factor_leaf!r}; must be an int in [2, 64]")
        if not isinstance(self.p_symmetric, bool):
            bad(f"QPSettings.p_symmetric={self.p_symmetric!r}; must be True or False")
        if self.pallas_warps not in (1, 2, 4, 8, 16, 32):
            bad(f"QPSettings.pallas_warps={self.pallas_warps!r}; allowed: 1, 2, 4, 8, 16, 32")
        if self.top_warps not in (1, 2, 4, 8, 16, 32):
            bad(f"QPSettings.top_warps={self.top_warps!r}; allowed: 1, 2, 4, 8, 16, 32")
        if self.gram_warps not in (None, 1, 2, 4, 8, 16, 32):
            bad(f"QPSettings.gram_warps={self.gram_warps!r}; allowed: None, 1, 2, 4, 8, 16, 32")
        if self.backend == "pallas":
            from mjx_loco.qp.fused import unsupported_reason
            why = unsupported_reason(self, jnp.float32)
            if why is not None:
                bad(f"QPSettings.backend='pallas' cannot run {why}; use backend='xla' or 'auto'")
        return self


@struct.dataclass
class QPWarmStart:
    """Warm start: primal x (..., n), slack z (..., m), dual y (..., m), optional ρ (...,).

    (z, y) start the condensed iteration, x (optional) is the initial proximal centre of
    OSQP's σ-term, ρ (optional) replaces settings.rho. A QPSolution works as a warm start
    too (it has the same fields). scale_d (..., n), scale_e (..., m), scale_c (...): an
    equilibration to start from (used only with QPSettings.warm_scaling)."""
    x: Any = None
    z: Any = None
    y: Any = None
    rho: Any = None
    scale_d: Any = None
    scale_e: Any = None
    scale_c: Any = None


@struct.dataclass
class QPSolution:
    """Result of `solve`; every field is finite.

    x (..., n)       primal solution: the x-update at the final (z, y)
    z (..., m)       slack, z in [l, u]
    y (..., m)       dual (OSQP sign: P x + q + A^T y = 0; y > 0 on active upper bounds)
    prim_res (...)   ||A x - z||_inf (unscaled, as OSQP)
    dual_res (...)   ||P x + q + A^T y||_inf (unscaled, as OSQP)
    rho (...)        the inequality-row ρ of the last phase (scaled problem); pass the
                     solution as `warm=` to reuse it
    flags (...)      int32 bitmask of FLAG_* (0 = clean and converged)
    ok (...)         bool: no FLAGS_FAILED bit set (x is a finite answer to the QP asked;
                     it may still be inaccurate: see `converged`)
    converged (...)  bool: ok and OSQP's termination test at eps_abs / eps_rel passes
    iters (...)      int32: ADMM iterations run (== settings.iters)
    scale_d (..., n), scale_e (..., m), scale_c (...)
                     the equilibration used (P̄ = c·D P D, Ā = E A D); the next solve of a similar
                     QP can start from it (QPSettings.warm_scaling). Ones on the fused kernel,
                     which does not report it.
    """
    x: jax.Array
    z: jax.Array
    y: jax.Array
    prim_res: jax.Array
    dual_res: jax.Array
    rho: jax.Array
    flags: jax.Array
    ok: jax.Array
    converged: jax.Array
    iters: jax.Array
    scale_d: jax.Array
    scale_e: jax.Array
    scale_c: jax.Array


def _mv(M, v):
    """Batched matvec M (B, r, c) @ v (B, c) -> (B, r) at full float32 precision."""
    return jnp.einsum("bij,bj->bi", M, v, precision=HIGHEST)


def _mtv(M, v):
    """Batched M^T v: M (B, r, c), v (B, r) -> (B, c)."""
    return jnp.einsum("bij,bi->bj", M, v, precision=HIGHEST)


def _amax(x, axis=-1):
    return jnp.max(jnp.abs(x), axis=axis)


def _limit(v):
    # OSQP limit_scaling: tiny norms -> 1 (leave the row/column alone), huge ones capped.
    return jnp.where(v < MIN_SCALING, 1.0, jnp.minimum(v, MAX_SCALING))


def _ruiz(P, q, A, iters, start=None):
    """Modified Ruiz equilibration of KKT = [[P, A^T], [A, 0]] plus cost scaling (OSQP scale_data).

    P must be symmetric (its row norms stand in for its column norms). Returns scaled (P, q, A)
    and D (B, n), E (B, m), c (B,) with
    P̄ = c·D P D, q̄ = c·D q, Ā = E A D. `start` = (D0, E0, c0): begin from that scaling
    (applied first; non-finite or non-positive entries count as 1) instead of the identity.

    The loop carries only the scaling vectors and the norms, not scaled copies of P and A:
    every norm it needs is one of the original matrices' with the current D, E folded in
    (colmax|c D P D| = c·D·colmax(D|P|), and the norms that end one step's cost scaling are the
    next step's column and row norms). So each step is one read of P and A and no write, and
    the scaling is applied once at the end, where OSQP's loop (as this one did until session 7)
    rewrites both every step: a step was ~3 passes over P and A, now 1 (same scaling, up to
    rounding: tests/test_qp.py compares the two).
    """
    B, n = q.shape
    m = A.shape[1]
    D = jnp.ones((B, n), q.dtype)
    E = jnp.ones((B, m), q.dtype)
    c = jnp.ones((B,), q.dtype)
    if start is not None:
        def pos(v, like):
            v = jnp.broadcast_to(jnp.asarray(v, q.dtype), like.shape)
            return jnp.where(jnp.isfinite(v) & (v > 0), v, 1.0)
        D, E, c = pos(start[0], D), pos(start[1], E), pos(start[2], c)

    def apply(D, E, c):
        return (P * (c[:, None, None] * D[:, :, None] * D[:, None, :]), q * (c[:, None] * D),
                A * (E[:, :, None] * D[:, None, :]), D, E, c)

    if iters == 0:
        return apply(D, E, c) if start is not None else (P, q, A, D, E, c)
    absP, absA = jnp.abs(P), jnp.abs(A)

    def norms(D, E):
        # ∞-norms of the columns of D|P|D (c left out) and E|A|D, and of the rows of E|A|D.
        # P is symmetric here (_solve_flat symmetrises it, or QPSettings.p_symmetric says it is),
        # so its column norms are its row norms: a reduction over the minor axis, which XLA runs
        # ~2x faster on the GPU than one over columns (H100, session 28: 147 against ~75 µs per
        # pass over 16384 38 × 38 matrices, experiments/warm_gap.py).
        pc = D * jnp.max(absP * D[:, None, :], axis=-1)
        ac = D * jnp.max(absA * E[:, :, None], axis=-2)
        ar = E * jnp.max(absA * D[:, None, :], axis=-1)
        return pc, ac, ar

    def step(_, carry):
        D, E, c, pc, ac, ar = carry
        # KKT column norms: the first n are the [P̄; Ā] columns, the last m the Ā rows
        Dt = 1.0 / jnp.sqrt(_limit(jnp.maximum(c[:, None] * pc, ac)))
        Et = 1.0 / jnp.sqrt(_limit(ar))
        D, E = D * Dt, E * Et
        pc, ac, ar = norms(D, E)
        # cost scaling: 1 / max(mean col-norm of P̄, ||q̄||_inf), on the newly scaled data
        ct = jnp.maximum(_limit(c * jnp.mean(pc, axis=-1)), _limit(c * _amax(q * D)))
        return D, E, c / _limit(ct), pc, ac, ar

    # a loop, not unrolled: keeps the compiled program (and compile time) small
    D, E, c, *_ = jax.lax.fori_loop(0, iters, step, (D, E, c) + norms(D, E))
    return apply(D, E, c)


class _Factor(struct.PyTreeNode):
    S: jax.Array      # (B, m, m)  A K^-1 A^T
    cvec: jax.Array   # (B, m)     -A K^-1 q_eff
    Linv: jax.Array   # (B, n, n)  chol(K)^-1 (lower triangular)
    Bt: jax.Array     # (B, n, m)  L^-1 A^T
    b: jax.Array      # (B, n)     L^-1 q_eff
    sig: jax.Array    # (B,)       the σ in K (settings.sigma, raised by the conditioning guard)
    bad: jax.Array    # (B,)       factorisation failed
    Lp: Any = None    # (B, n, N)  L⁻¹ with zero columns to the loop kernel's tile N (factor_top), or None


def _abt(a, b, products):
    """a bᵀ over the last axis (batched): QPSettings.factor_products' "einsum" or "reduce"."""
    if products == "reduce":
        return jnp.sum(a[..., :, None, :] * b[..., None, :, :], axis=-1)
    return jnp.einsum("...ij,...kj->...ik", a, b, precision=HIGHEST)


def _abc(a, b, c, products):
    """a b c (batched), as _abt."""
    if products == "reduce":
        t = jnp.sum(a[..., :, :, None] * b[..., None, :, :], axis=-2)
        return jnp.sum(t[..., :, :, None] * c[..., None, :, :], axis=-2)
    return jnp.einsum("...ij,...jk,...kl->...il", a, b, c, precision=HIGHEST)


def tri_inv_blocked(L, leaf: int = 8, products: str = "einsum"):
    """Inverse of a batch of lower-triangular matrices L (B, k, k), any k, by recursive 2×2
    blocking: [[L11, 0], [L21, L22]]⁻¹ = [[X11, 0], [-X22 L21 X11, X22]] with Xii = Lii⁻¹, down
    to leaves of at most `leaf` rows solved by unrolled forward substitution. Everything above
    the leaves is batched matmuls (HIGHEST precision: TF32 would wreck it), which a GPU runs
    better than a batched triangular solve of tiny systems (2x on an H100: QPSettings.triangular).
    Blocked triangular inversion has the forward-substitution error bound up to a constant
    (Du Croz & Higham 1992). products: QPSettings.factor_products."""
    k = L.shape[-1]
    if k <= leaf:
        eye = jnp.eye(k, dtype=L.dtype)
        rows = []
        for i in range(k):
            acc = jnp.broadcast_to(eye[i], L.shape[:-2] + (k,))
            for j in range(i):
                acc = acc - L[..., i, j, None] * rows[j]
            rows.append(acc / L[..., i, i, None])
        return jnp.stack(rows, axis=-2)
    h = k // 2
    X11 = tri_inv_blocked(L[..., :h, :h], leaf, products)
    X22 = tri_inv_blocked(L[..., h:, h:], leaf, products)
    X21 = -_abc(X22, L[..., h:, :h], X11, products)
    top = jnp.concatenate([X11, jnp.zeros(L.shape[:-2] + (h, k - h), L.dtype)], axis=-1)
    return jnp.concatenate([top, jnp.concatenate([X21, X22], axis=-1)], axis=-2)


def _leaf_chol(K):
    """Cholesky factor of a batch of small SPD matrices K (B, k, k), unrolled column by column
    (k <= a few: the leaves of chol_inv_blocked). A non-positive pivot gives NaN, as
    jnp.linalg.cholesky does on the GPU, so the caller's finiteness check flags it."""
    k = K.shape[-1]
    cols = [[None] * k for _ in range(k)]          # cols[i][j] = L[..., i, j], j <= i
    for j in range(k):
        d = K[..., j, j]
        for p in range(j):
            d = d - cols[j][p] * cols[j][p]
        ljj = jnp.sqrt(d)
        cols[j][j] = ljj
        for i in range(j + 1, k):
            a = K[..., i, j]
            for p in range(j):
                a = a - cols[i][p] * cols[j][p]
            cols[i][j] = a / ljj
    zero = jnp.zeros_like(K[..., 0, 0])
    return jnp.stack([jnp.stack([cols[i][j] if j <= i else zero for j in range(k)], axis=-1)
                      for i in range(k)], axis=-2)


def chol_inv_blocked(K, leaf: int = 8, shift=None, products: str = "einsum"):
    """L⁻¹ for L = chol(K), K (B, k, k) SPD, without forming L by a library Cholesky: the
    right-looking blocked Cholesky of LAPACK's potrf, [[K11, ·], [K21, K22]] →
    L11 = chol(K11), L21 = K21 L11⁻ᵀ, L22 = chol(K22 − L21 L21ᵀ), run together with
    tri_inv_blocked's recursion X21 = −X22 L21 X11, so each level needs only X11 = L11⁻¹ (never
    L11): L21 = K21 X11ᵀ. Leaves of at most `leaf` rows: unrolled Cholesky, then unrolled forward
    substitution. Everything above the leaves is batched matmuls at HIGHEST precision. Same
    algebra as jnp.linalg.cholesky + tri_inv_blocked (QPSettings.triangular="blocked_chol"); a
    non-SPD K gives non-finite entries (the caller's check).

    leaf: 8 splits the controller's n = 38 into leaves of 4-5 rows. 10 (leaves of 9-10, one level
    of batched gemms fewer) ran the warm solve 1-3 % slower on an H200 (session 28,
    docs/bench/h200-s28/call8_*).

    shift (B,): factor K + diag(shift) instead. It is added where the recursion reaches the
    diagonal, in the leaves, so K + σI is never written out as a whole matrix (one pass over K
    of the warm solve saved; _factor's conditioning guard).

    products: QPSettings.factor_products ("einsum" or "reduce": how the products above are formed)."""
    k = K.shape[-1]
    if k <= leaf:
        if shift is not None:
            K = K + shift[..., None, None] * jnp.eye(k, dtype=K.dtype)
        return tri_inv_blocked(_leaf_chol(K), leaf)
    h = k // 2
    X11 = chol_inv_blocked(K[..., :h, :h], leaf, shift, products)
    L21 = _abt(K[..., h:, :h], X11, products)
    # (K22 + σI) - L21 L21ᵀ = Sch + σI: the shift goes down with the Schur complement
    Sch = K[..., h:, h:] - _abt(L21, L21, products)
    X22 = chol_inv_blocked(Sch, leaf, shift, products)
    X21 = -_abc(X22, L21, X11, products)
    top = jnp.concatenate([X11, jnp.zeros(K.shape[:-2] + (h, k - h), K.dtype)], axis=-1)
    return jnp.concatenate([top, jnp.concatenate([X21, X22], axis=-1)], axis=-2)


def _k_matrix(P, A, rho_vec, sigma, max_cond, rhoA=None, gemms="xla"):
    """K0 = P + Aᵀdiag(ρ)A and σ (B,), raised per QP to cap cond(K0 + σI) (see _factor), and
    dK (B,n): √diag(K) (regularised), whose diagonal stands in for L where the factor fails.
    K = K0 + σI is left to the caller (chol_inv_blocked adds σ in its leaves).
    rhoA: diag(ρ)A if the scale kernel made it (fused.scale_call's rho_rows), else None. Why
    (session 33): XLA wrote ρ∘A out as its own pass before K's gemm (106 µs per 16384 controller
    QPs on an H100); the scale kernel has A in registers and writes it for +47 µs.
    gemms: "xla", or "ieee" / "x3" for all of it as qp/fused.py's k_call (QPSettings.factor_gemms)."""
    if gemms != "xla":
        from mjx_loco.qp import fused
        return fused.k_call(P, A, rho_vec, sigma, max_cond, precision=gemms)
    if rhoA is None:
        K0 = P + jnp.einsum("bki,bk,bkj->bij", A, rho_vec, A, precision=HIGHEST)
    else:
        K0 = P + jnp.einsum("bki,bkj->bij", A, rhoA, precision=HIGHEST)
    kmax = jnp.max(jnp.sum(jnp.abs(K0), axis=-1), axis=-1)
    sig = jnp.maximum(sigma, kmax / max_cond)
    sig = jnp.where(jnp.isfinite(sig), sig, sigma)
    # Replace a failed factor by the Cholesky factor of diag(K) (regularised): keeps the
    # iteration finite; the QP is flagged.
    dK = jnp.sqrt(jnp.maximum(jnp.abs(jnp.diagonal(K0, axis1=-2, axis2=-1) + sig[:, None]), sig[:, None]))
    dK = jnp.where(jnp.isfinite(dK), dK, 1.0)
    return K0, sig, dK


def _factor(P, q, xc, A, rho_vec, sigma, max_cond, triangular="trsm", products="einsum", top="xla",
            linv_cols=None, rhoA=None, gemms=("xla", "xla"), kpre=None, top_warps=4, gram_cols=None, leaf=8,
            gram_warps=None, halves="off"):
    """K = P + σI + A^T diag(ρ) A, L = chol(K), S = (L^-1 A^T)^T (L^-1 A^T), c = -A K^-1 q_eff,
    with q_eff = q - σ x_c (OSQP's proximal term, centre x_c).

    Conditioning guard: ADMM is non-expansive only if every eigenvalue μ of ρ^½ S ρ^½ lies in
    [0, 1] (exactly, S ≤ ρ^-1), and the equality-row iteration y ← (I - αρS) y + ... diverges
    once αμ > 2. In float32, S carries an error of about ε·cond(K): on a TSID QP of a robot
    falling on hills, cond(K) was 8.5e7 with σ = 1e-6 and ρ_eq = 10, the computed S had μ = 2.22,
    and 25 iterations grew x to 1e10 (float64 gives μ ≤ 1 - 3e-8). So σ is raised per QP to
    ‖K‖_∞ / max_cond (a Gershgorin bound on λ_max), which caps cond(K) at max_cond. With the
    proximal term the fixed point is still the QP's solution; only the convergence of flat
    directions slows, and only on QPs that need it.

    top: QPSettings.factor_top, resolved ("xla" or "pallas"; used with triangular "blocked_chol").
    linv_cols: with top "pallas", also L⁻¹ with zero columns up to this width (_Factor.Lp, the loop
    kernel's tile). rhoA: diag(ρ)A, from the scale kernel (_k_matrix). gemms: QPSettings.factor_gemms
    resolved (_gemms_mode) to a pair, K0's and the Gram products', each "xla", "ieee" or "x3"
    (qp/fused.py k_call and, with a blocked triangular, gram_call).
    kpre: (K0, σ, dK) already made (the scale kernel's k_out), or None; P is then not read.
    top_warps: QPSettings.top_warps (the top-level kernels' Triton warps).
    gram_cols: with the Gram kernel and linv_cols, Bt (n, gram_cols) and S (m, gram_cols) with zero
    columns past m, and only the padded L⁻¹ made (QPSettings.pad_a_rows=False); Linv is then a view
    of Lp that only dead code reads (the loop kernel takes Lp).
    leaf: QPSettings.factor_leaf (chol_inv_blocked's). gram_warps: QPSettings.gram_warps.
    halves: QPSettings.factor_halves, "off", "ieee" or "x3" (with top "pallas" and 32 < n ≤ 64;
    elsewhere ignored).
    """
    n = q.shape[-1]
    Lp = None
    eye = jnp.eye(n, dtype=q.dtype)
    if A.shape[-2] > rho_vec.shape[-1]:
        # Ā's zero rows past m (fused.scale_call's pad_rows): L⁻¹Āᵀ and S come out padded; any ρ
        rho_vec = jnp.pad(rho_vec, ((0, 0), (0, A.shape[-2] - rho_vec.shape[-1])), constant_values=1.0)
    kg, gg = gemms
    if triangular == "auto":
        from mjx_loco._compat import on_gpu
        triangular = "blocked_chol" if on_gpu() else "trsm"
    K0, sig, dK = _k_matrix(P, A, rho_vec, sigma, max_cond, rhoA, kg) if kpre is None else kpre
    m = A.shape[-2]
    # Later solves with L become matvecs with L^-1 (cheaper on the GPU than batched trsm of
    # vectors, and each trsm costs ~1 s of CPU compile time).
    if triangular == "blocked_chol" and top == "pallas" and n > 8:
        # the top level as qp/fused.py's two kernels (QPSettings.factor_top), the rest as chol_inv_blocked
        from mjx_loco.qp import fused
        h = n // 2
        only_padded = gram_cols is not None and linv_cols is not None and linv_cols > n   # the Gram kernel reads Lp
        if halves != "off" and fused._halves_ok(n):
            # QPSettings.factor_halves: X11 and X22 made inside the two kernels
            L21, Sch, X11 = fused.chol_top_schur(K0, None, warps=top_warps, sig=sig, precision=halves)
            Ls, bad = fused.chol_top_assemble(X11, L21, Sch, dK, cols=linv_cols, warps=top_warps,
                                              padded_only=only_padded, sig=sig, precision=halves)
        else:
            X11 = chol_inv_blocked(K0[..., :h, :h], leaf, shift=sig, products=products)
            L21, Sch = fused.chol_top_schur(K0, X11, warps=top_warps)
            X22 = chol_inv_blocked(Sch, leaf, shift=sig, products=products)
            Ls, bad = fused.chol_top_assemble(X11, L21, X22, dK, cols=linv_cols, warps=top_warps,
                                              padded_only=only_padded)
        if only_padded:
            Lp = Ls[0]
            Linv = Lp[..., :n]
        else:
            Linv, Lp = Ls[0], (Ls[1] if len(Ls) > 1 else None)
    elif triangular == "blocked_chol":
        # L⁻¹ straight from K by XLA's blocked recursion (chol_inv_blocked): no library Cholesky, no L
        Linv = chol_inv_blocked(K0, leaf, shift=sig, products=products)
        bad = ~jnp.all(jnp.isfinite(Linv), axis=(-2, -1))
        Linv = jnp.where(bad[:, None, None], eye / dK[:, None, :], Linv)
    else:
        L = jnp.linalg.cholesky(K0 + sig[:, None, None] * eye)
        bad = ~jnp.all(jnp.isfinite(L), axis=(-2, -1))
        L = jnp.where(bad[:, None, None], eye * dK[:, None, :], L)
    if triangular in ("blocked", "blocked_chol"):
        if triangular == "blocked":
            Linv = tri_inv_blocked(L, products=products)
        if gg != "xla":
            from mjx_loco.qp import fused
            # from the padded copy when there is one: its rows are 16-byte aligned (see chol_top_assemble)
            Bt, S = fused.gram_call(Linv if Lp is None else Lp, A, precision=gg, cols=gram_cols, warps=gram_warps)
        else:
            Bt = jnp.einsum("bij,bkj->bik", Linv, A, precision=HIGHEST)
    else:   # one triangular solve for [A^T, I]
        rhs = jnp.concatenate([jnp.swapaxes(A, -1, -2), jnp.broadcast_to(eye, L.shape)], axis=-1)  # (B, n, m+n)
        W = jax.scipy.linalg.solve_triangular(L, rhs, lower=True)
        Bt, Linv = W[..., :m], W[..., m:]
    b = _mv(Linv, q - sig[:, None] * xc)
    if gg == "xla" or triangular not in ("blocked", "blocked_chol"):
        S = jnp.einsum("bki,bkj->bij", Bt, Bt, precision=HIGHEST)
    cvec = -_mtv(Bt, b)
    return _Factor(S=S, cvec=cvec, Linv=Linv, Bt=Bt, b=b, sig=sig, bad=bad, Lp=Lp)


def _eq_pivot_bad(Xe, dmax):
    """(B,) S_ee = LLᵀ has a pivot L_jj² < EQ_PIVOT_MIN·ε·dmax; Xe = L⁻¹, so L_jj² = 1/Xe_jj²."""
    from mjx_loco.qp.fused import EQ_PIVOT_MIN
    d2 = jnp.max(jnp.square(jnp.diagonal(Xe, axis1=-2, axis2=-1)), axis=-1)
    return d2 * dmax * (EQ_PIVOT_MIN * jnp.finfo(Xe.dtype).eps) > 1.0


class _Elim(struct.PyTreeNode):
    """What admm._eliminate keeps to map the reduced iteration back (QPSettings.eq_rows)."""
    xp: jax.Array     # (B, n)    x_p = K⁻¹Ēᵀ(ĒK⁻¹Ēᵀ)⁻¹b̄, a point on Ēx = b̄
    s: jax.Array      # (B, mi)   Ā_in x_p: the inequality rows' shift
    T1: jax.Array     # (B, k, mi) Q_eᵀ L⁻¹Ā_inᵀ
    T2: jax.Array     # (B, k, n)  Q_eᵀ L⁻¹
    Xe: jax.Array     # (B, k, k)  chol(Ē K⁻¹ Ēᵀ)⁻¹
    c0: jax.Array     # (B, k)     X_e b̄
    L0: jax.Array     # (B, n, n)  L⁻¹ of K (not projected): the refinement's K⁻¹Ēᵀ
    Bte: jax.Array    # (B, n, k)  L⁻¹Ēᵀ


def _eliminate(F: _Factor, k, m, beq, products="einsum"):
    """QPSettings.eq_rows: the factor of the rows past the first k, with the first k (equalities
    Ēx = b̄) kept exactly in every x-update. F was made with ρ = 0 on the first k rows, so
    K = P̄ + σI + Ā_inᵀdiag(ρ)Ā_in, and F.Bt = L⁻¹Āᵀ, F.S = (L⁻¹Āᵀ)ᵀ(L⁻¹Āᵀ) hold every row.

    The x-update with the hard constraint is x̃ = K⁻¹(r − Ēᵀλ) with Ēx̃ = b̄. In L⁻¹'s coordinates
    that is the projection off span(L⁻¹Ēᵀ) = span(Q_e), Q_e = (L⁻¹Ēᵀ)X_eᵀ orthonormal for
    X_e = chol(S_ee)⁻¹ (S_ee = ĒK⁻¹Ēᵀ, the equality block of S). With Π = I − Q_eQ_eᵀ the condensed
    iteration on the inequality rows keeps its form with L⁻¹ → ΠL⁻¹, L⁻¹Ā_inᵀ → ΠL⁻¹Ā_inᵀ, S → their
    Gram, in the coordinates d = x − x_p, where x_p = K⁻¹ĒᵀS_ee⁻¹b̄ solves Ēx = b̄; the inequality
    rows shift by s = Ā_in x_p. Since KX = ĒᵀS_ee⁻¹b̄ for X = x_p, the shifted linear cost's ΠL⁻¹
    image is ΠL⁻¹(q̄ − σx_p − Ā_inᵀ(ρ∘s)), which _solve_flat hands the loop as its q.

    Returns (F', _Elim, bad): F' on the m − k inequality rows (S', Bt', Linv' = ΠL⁻¹, dense; b and
    cvec left for the caller's _set_q), and bad (B,) where S_ee was not numerically positive
    definite (dependent equality rows): there Q_e = 0, the rows are not enforced, the QP is flagged."""
    Linv = F.Linv
    n = Linv.shape[-1]
    Bt = F.Bt[..., :m]
    S = F.S[..., :m, :m]
    Bte, Bti = Bt[..., :k], Bt[..., k:]
    See, Sei = S[..., :k, :k], S[..., :k, k:]
    # a relative shift keeps the Cholesky finite on exactly dependent rows (then caught below)
    dmax = jnp.max(jnp.abs(jnp.diagonal(See, axis1=-2, axis2=-1)), axis=-1)
    shift = jnp.finfo(See.dtype).eps * dmax
    Xe = chol_inv_blocked(See, 8, shift=shift, products=products)
    bad = ~jnp.all(jnp.isfinite(Xe), axis=(-2, -1)) | _eq_pivot_bad(Xe, dmax)
    Xe = jnp.where(bad[:, None, None], 0.0, Xe)
    tr = lambda a: jnp.swapaxes(a, -1, -2)                                          # noqa: E731
    mm = lambda a, b: _abt(a, tr(b), products)                                      # noqa: E731
    T1 = mm(Xe, Sei)                                     # Q_eᵀ Bt_in (k, mi)
    Qe = _abt(Bte, Xe, products)                         # (n, k)
    Bt2 = Bti - mm(Qe, T1)
    T2 = mm(tr(Qe), Linv)                                # Q_eᵀ L⁻¹ (k, n)
    L2 = Linv - mm(Qe, T2)
    # S' as Bt'ᵀBt' (not S_ii − T1ᵀT1): PSD, and consistent with the Bt' that x̃ is recovered from
    S2 = _abt(tr(Bt2), tr(Bt2), products)
    c0 = _mv(Xe, beq)
    xp = _mtv(Linv, _mv(Qe, c0))
    s = _mtv(T1, c0)
    return (F.replace(S=S2, Bt=Bt2, Linv=L2, Lp=None, bad=F.bad | bad),
            _Elim(xp=xp, s=s, T1=T1, T2=T2, Xe=Xe, c0=c0, L0=Linv, Bte=Bte), bad)


def _set_q(F: _Factor, q, xc):
    """Same K, new proximal centre: b = L^-1 (q - σ x_c), c = -A K^-1 (q - σ x_c)."""
    b = _mv(F.Linv, q - F.sig[:, None] * xc)
    return F.replace(b=b, cvec=-_mtv(F.Bt, b))


def _x_from_w(F: _Factor, w):
    """x̃ = K^-1 (A^T w - q) = L^-T (Bt w - b)."""
    return _mtv(F.Linv, _mv(F.Bt, w) - F.b)


def _max_cond(settings, dtype) -> float:
    if settings.max_cond is not None:
        return float(settings.max_cond)
    return 1e12 if jnp.dtype(dtype) == jnp.float64 else 1e6


def _rho_vector(rho, is_eq, is_free, settings):
    """Per-row ρ (B, m) from the per-QP scalar ρ (B,), as OSQP's set_rho_vec."""
    r = jnp.broadcast_to(rho[:, None], is_eq.shape)
    r = jnp.where(is_eq, settings.rho_eq_scale * r, r)
    return jnp.where(is_free, jnp.asarray(settings.rho_min, r.dtype), r)


def _admm_loop(F: _Factor, z, y, rho_vec, l, u, iters, settings, y_prev):
    """`iters` condensed ADMM iterations on (z, y). Returns (z, y, y_prev)."""
    alpha = settings.alpha
    inv_rho = 1.0 / rho_vec
    S, cvec = F.S, F.cvec

    if settings.matvec == "reduce":
        def matvec(w):
            return jnp.sum(S * w[:, None, :], axis=-1)
    else:
        def matvec(w):
            return _mv(S, w)

    def body(_, carry):
        z, y, _yp = carry
        zt = matvec(rho_vec * z - y) + cvec
        v = alpha * zt + (1.0 - alpha) * z
        zn = jnp.clip(v + inv_rho * y, l, u)
        yn = y + rho_vec * (v - zn)
        return zn, yn, y

    if iters == 0:
        return z, y, y_prev
    return jax.lax.fori_loop(0, iters, body, (z, y, y_prev), unroll=min(settings.unroll, iters))


def _factor_and_iterate(Ps, qs, As, ls, us, xc, z, y, y_prev, rho, rho_vec, is_eq, is_free, segs, bounds,
                        settings, rhoA=None, kpre=None):
    """_solve_flat's factorisation and ADMM segments (XLA ops, or the loop kernel) on the scaled
    QP. Returns (x̃, z, y, y_prev, ρ after its updates, factor failed). rhoA: diag(ρ)Ā from the
    scale kernel for the first factorisation, or None; kpre: (K0, σ, dK) from it, or None (_factor)."""
    dtype = qs.dtype
    kernel = bool(segs) and _use_loop_kernel(settings, dtype, bounds)
    top = "pallas" if _use_top_kernel(settings, dtype) else "xla"
    gemms = _gemms_mode(settings, dtype)
    # with the loop kernel, the top-level kernel also writes L⁻¹ padded to the loop kernel's tile
    linv_cols = gram_cols = None
    n, m = qs.shape[-1], ls.shape[-1]
    in_cols = kernel and _products_in_cols(settings, dtype)
    # QPSettings.narrow_cols: widths to a multiple of 4, not to the loop kernel's power-of-2 tiles
    narrow = in_cols and top == "pallas" and settings.narrow_cols
    if kernel:
        from mjx_loco.qp import fused
        N, M = fused.padded_sizes(n, m)
        if top == "pallas":
            linv_cols = -(-n // 4) * 4 if narrow else N
        if in_cols:
            gram_cols = -(-m // 4) * 4 if narrow else M
    ke = settings.eq_rows
    if ke:
        # the equality rows stay out of K (_eliminate); the scale kernel's diag(ρ)Ā has them at 0 too
        rho_vec = rho_vec.at[:, :ke].set(0.0)
    F = _factor(Ps, qs, xc, As, rho_vec, settings.sigma, _max_cond(settings, dtype), settings.triangular,
                settings.factor_products, top, linv_cols, rhoA, gemms, kpre, settings.top_warps, gram_cols,
                settings.factor_leaf, settings.gram_warps, settings.factor_halves)
    fbad = F.bad
    cat = lambda a, b: jnp.concatenate([a, b], axis=-1)     # noqa: E731
    if ke and kernel:
        # QPSettings.eq_rows on the loop kernel: it makes the elimination from the full S, L⁻¹Āᵀ
        # and L⁻¹ in registers (fused._loop_kernel_eq), and returns the equality rows' y (λ)
        beq = ls[:, :ke]
        zi, yi, ypi, xs, lam, ebad = fused.loop_call(
            F.S, F.Bt, F.Linv if F.Lp is None else F.Lp, qs, xc, z[:, ke:], y[:, ke:], rho_vec[:, ke:], ls[:, ke:],
            us[:, ke:], F.sig, settings, narrow=narrow, eq=(ke, beq, As))
        return xs, cat(beq, zi), cat(lam, yi), cat(lam, ypi), rho, fbad | ebad
    if ke:
        # QPSettings.eq_rows on XLA's loop: iterate on the inequality rows only, in the coordinates
        # d = x − x_p (_eliminate); everything below runs unchanged on them, and the end maps back
        big = jnp.asarray(settings.inf_bound, dtype)
        q_bar, beq = qs, ls[:, :ke]
        rho_vec, is_eq, is_free = rho_vec[:, ke:], is_eq[:, ke:], is_free[:, ke:]
        F, ex, _ = _eliminate(F, ke, m, beq, settings.factor_products)
        fbad = F.bad
        qs = q_bar - F.sig[:, None] * ex.xp - _mtv(As[:, ke:m], rho_vec * ex.s)
        ls = jnp.where(ls[:, ke:] <= -big, -big, ls[:, ke:] - ex.s)
        us = jnp.where(us[:, ke:] >= big, big, us[:, ke:] - ex.s)
        z, y, y_prev = z[:, ke:] - ex.s, y[:, ke:], y_prev[:, ke:]
        xc = xc - ex.xp
        m = m - ke
        F = _set_q(F, qs, xc)

    def restore(xs, z, y, y_prev):
        """QPSettings.eq_rows: back to x and all m rows; the equality rows' y is the x-update's
        multiplier λ = S_ee⁻¹(ĒK⁻¹(σx̃ − q̄ + Ā_inᵀw) − b̄), with x̃ as the proximal centre."""
        if not ke:
            return xs, z, y, y_prev
        xs, z = xs + ex.xp, z + ex.s
        w = rho_vec * z - y
        lam = _mtv(ex.Xe, _mv(ex.T1, w) - _mv(ex.T2, q_bar - F.sig[:, None] * xs) - ex.c0)
        # one step of iterative refinement on Ēx = b̄: the elimination's float32 rounding
        # (ε·cond(S_ee)·‖x‖) leaves |Ēx − b̄| ~1e-3; x += K⁻¹ĒᵀS_ee⁻¹r, λ −= S_ee⁻¹r, r = b̄ − Ēx
        r = beq - _mv(As[:, :ke], xs)
        t = _mtv(ex.Xe, _mv(ex.Xe, r))
        xs = xs + _mtv(ex.L0, _mv(ex.Bte, t))
        lam = lam - t
        return xs, cat(beq, z), cat(lam, y), cat(lam, y_prev)

    def refresh(is_rho, F, z, y, rho, rho_vec, fbad):
        """Segment start: a ρ update (re-estimate, refactor) or a proximal-centre refresh."""
        def rho_update(F, rho, rho_vec, fbad):
            rho = _rho_estimate(F, Ps, qs, As, z, y, rho_vec, rho)
            xc = _x_from_w(F, rho_vec * z - y)
            rho_vec = _rho_vector(rho, is_eq, is_free, settings)
            F = _factor(Ps, qs, xc, As, rho_vec, settings.sigma, _max_cond(settings, dtype), settings.triangular,
                        settings.factor_products, top, gemms=gemms, top_warps=settings.top_warps,
                        leaf=settings.factor_leaf, gram_warps=settings.gram_warps)
            return F, rho, rho_vec, fbad | F.bad

        def prox(F, rho, rho_vec, fbad):
            xc = _x_from_w(F, rho_vec * z - y)
            return _set_q(F, qs, xc), rho, rho_vec, fbad

        if ke:      # eq_rows runs no ρ update (validate); the traced branch would not fit its rows
            return prox(F, rho, rho_vec, fbad)
        if isinstance(is_rho, bool):
            return (rho_update if is_rho else prox)(F, rho, rho_vec, fbad)
        return jax.lax.cond(is_rho, rho_update, prox, F, rho, rho_vec, fbad)

    rest = segs[1:]
    if kernel:
        # The kernel also makes b = L⁻¹(q - σ x_c) at its start and x̃ at its end (session 28), so
        # F.b, F.cvec and _x_from_w are not computed here: in the warm solve's optimised HLO on an
        # H100 that removed the matvec fusions of b (fused with the factor's fallback select) and
        # of x̃'s two products, 7 matvec fusions down to 4 (BENCHMARKS.md, session 28).
        from mjx_loco.qp import fused
        z, y, y_prev, xs = fused.loop_call(F.S, F.Bt, F.Linv if F.Lp is None else F.Lp, qs, xc, z, y, rho_vec, ls,
                                           us, F.sig, settings, narrow=narrow)
        return (*restore(xs, z, y, y_prev), rho, fbad)
    elif segs:
        z, y, y_prev = _admm_loop(F, z, y, rho_vec, ls, us, segs[0][1], settings, y_prev)
    if len(rest) > 1 and len({k for _, k in rest}) == 1:
        # Equal segments (the default schedule): one compiled segment in a loop, the ρ updates
        # chosen by lax.cond. Unrolling all of them costs ~1 s of CPU compile per factorisation.
        seg_len = rest[0][1]
        is_rho_arr = jnp.asarray([r for r, _ in rest])

        def seg_body(j, carry):
            F, z, y, y_prev, rho, rho_vec, fbad = carry
            F, rho, rho_vec, fbad = refresh(is_rho_arr[j], F, z, y, rho, rho_vec, fbad)
            z, y, y_prev = _admm_loop(F, z, y, rho_vec, ls, us, seg_len, settings, y_prev)
            return F, z, y, y_prev, rho, rho_vec, fbad

        F, z, y, y_prev, rho, rho_vec, fbad = jax.lax.fori_loop(
            0, len(rest), seg_body, (F, z, y, y_prev, rho, rho_vec, fbad))
    else:
        for is_rho, k in rest:
            F, rho, rho_vec, fbad = refresh(is_rho, F, z, y, rho, rho_vec, fbad)
            z, y, y_prev = _admm_loop(F, z, y, rho_vec, ls, us, k, settings, y_prev)
    xs = _x_from_w(F, rho_vec * z - y)
    return (*restore(xs, z, y, y_prev), rho, fbad)


def _solve_flat(P, q, A, l, u, wx, wz, wy, wrho, settings: QPSettings, wscale=None):
    """The solver on flat batches: P (B,n,n), q (B,n), A (B,m,n), l/u (B,m)."""
    dtype = q.dtype
    big = jnp.asarray(settings.inf_bound, dtype)
    flags = jnp.zeros(q.shape[:1], jnp.int32)
    P_in, q_in, A_in = P, q, A

    # --- sanitise inputs -------------------------------------------------------------
    fin_lu = ~jnp.any(jnp.isnan(l), -1) & ~jnp.any(jnp.isnan(u), -1)
    P = jnp.where(jnp.isfinite(P), P, 0.0)
    if not settings.p_symmetric:
        P = 0.5 * (P + jnp.swapaxes(P, -1, -2))
    q = jnp.where(jnp.isfinite(q), q, 0.0)
    A = jnp.where(jnp.isfinite(A), A, 0.0)
    l = jnp.where(jnp.isnan(l), -big, l)
    u = jnp.where(jnp.isnan(u), big, u)
    flags = flags | jnp.where(jnp.any(l > u, -1), FLAG_BOUNDS_INVERTED, 0)
    lo_inf = l <= -big
    hi_inf = u >= big
    l = jnp.clip(l, -big, big)
    u = jnp.clip(u, -big, big)
    P0, q0, A0 = P, q, A   # unscaled (sanitised) data for the residuals
    bounds = [k for k in settings.rho_updates if k < settings.iters]

    # the per-QP ρ (the warm start's, if valid; the scale kernel may need it, for diag(ρ)Ā)
    rho = jnp.full(q.shape[:1], settings.rho, dtype)
    if wrho is not None:
        rho = jnp.where(jnp.isfinite(wrho) & (wrho > 0), wrho, rho)
        rho = jnp.clip(rho, RHO_MIN, RHO_MAX)
    rhoA = kpre = None

    # --- scaling ---------------------------------------------------------------------
    if _use_pass_kernel(settings, "scale", dtype):
        # the sanitising and _ruiz as one kernel per QP, on the raw inputs (qp/fused.py scale_call);
        # P, q, A above remain for the residuals, where XLA fuses them into the finish's products
        from mjx_loco.qp import fused
        # Ā with zero rows up to the loop kernel's tile height M when the loop kernel alone reads
        # the factor's products (no polishing, the residual kernel): then L⁻¹Āᵀ (n, M) and S (M, M)
        # come out of their gemms in the loop kernel's layout, and loop_call has no pad pass for them.
        # Not at iters = 0: then no loop runs and _factor_and_iterate's x̃ takes the unpadded products.
        loop_only = (settings.iters > 0 and _use_loop_kernel(settings, dtype, bounds)
                     and _use_pass_kernel(settings, "residuals", dtype) and not settings.polish_rounds)
        # QPSettings.pad_a_rows=False: with the Gram kernel, Ā keeps its m rows; the kernel pads columns
        pad_rows = loop_only and not _products_in_cols(settings, dtype)
        # With the loop kernel (loop_only) the kernel also writes diag(ρ)Ā for K's gemm, with the
        # per-row ρ made as below (_rho_vector on the scaled bounds): one XLA pass fewer (_k_matrix)
        # (not with QPSettings.factor_gemms' K kernel, which scales Ā's rows by ρ itself). With
        # QPSettings.factor_k_in_scale the kernel makes K0, σ and dK from them instead (k_out).
        k_gemms = _gemms_mode(settings, dtype)[0]
        k_out = ((k_gemms, settings.sigma, _max_cond(settings, dtype))
                 if loop_only and settings.factor_k_in_scale else None)
        rho_rows = ((l, u, rho, settings.rho_eq_scale, settings.rho_min, settings.inf_bound, RHO_TOL)
                    + ((settings.eq_rows,) if settings.eq_rows else ())
                    if loop_only and (k_gemms == "xla" or k_out) else None)
        Ps, qs, As, D, E, cs, fin_pqa, *rA = fused.scale_call(P_in, q_in, A_in, wscale, settings.scaling,
                                                              settings.p_symmetric, pad_rows=pad_rows,
                                                              rho_rows=rho_rows, k_out=k_out)
        if k_out:
            # the kernel wrote K0 in P̄'s place; P̄ itself exists nowhere (the loop kernel needs no
            # refactorisation, so _factor_and_iterate reads Ps only for K0)
            kpre, Ps = (Ps, rA[0], rA[1]), None
        else:
            rhoA = rA[0] if rA else None
    else:
        fin_pqa = (jnp.all(jnp.isfinite(P_in), axis=(-2, -1)) & jnp.all(jnp.isfinite(q_in), -1)
                   & jnp.all(jnp.isfinite(A_in), axis=(-2, -1)))
        Ps, qs, As, D, E, cs = _ruiz(P, q, A, settings.scaling, start=wscale)
    flags = flags | jnp.where(fin_pqa & fin_lu, 0, FLAG_NONFINITE_INPUT)
    ls = jnp.where(lo_inf, -big, jnp.clip(E * l, -big, big))
    us = jnp.where(hi_inf, big, jnp.clip(E * u, -big, big))
    is_free = lo_inf & hi_inf
    is_eq = (us - ls < RHO_TOL) & ~is_free

    # --- initial iterate (scaled) ----------------------------------------------------
    B, m = ls.shape
    if wz is None:
        z = jnp.zeros((B, m), dtype)
        y = jnp.zeros((B, m), dtype)
    else:
        z = jnp.where(jnp.isfinite(wz), wz, 0.0) * E
        y = jnp.where(jnp.isfinite(wy), wy, 0.0) * cs[:, None] / E
    z = jnp.clip(z, ls, us)

    # --- ADMM phases separated by ρ updates, segments separated by proximal updates ---
    # OSQP's x-update has σ·x^k on its right-hand side; the condensed loop carries no x, so
    # it uses a lagged proximal centre x_c instead (q_eff = q - σ x_c), refreshed every
    # `prox_every` iterations and at every ρ update. Its fixed point is then the solution of
    # the QP itself (not of P + σI, whose bias is large when the scaled P has eigenvalues
    # near σ, as the TSID force block has).
    xc = jnp.zeros((B, qs.shape[-1]), dtype) if wx is None else \
        jnp.where(jnp.isfinite(wx), wx, 0.0) / D
    phases = [b - a for a, b in zip([0] + bounds, bounds + [settings.iters])]
    segs = []   # (starts with a ρ update?, length); the first segment starts from the initial factor
    for n_it in phases:
        seg = settings.prox_every if settings.prox_every > 0 else max(n_it, 1)
        for start in range(0, n_it, seg):
            segs.append((start == 0 and bool(segs), min(seg, n_it - start)))
    y_prev = y
    rho_vec = _rho_vector(rho, is_eq, is_free, settings)
    xs, z, y, y_prev, rho, fbad = _factor_and_iterate(Ps, qs, As, ls, us, xc, z, y, y_prev, rho, rho_vec,
                                                      is_eq, is_free, segs, bounds, settings, rhoA=rhoA,
                                                      kpre=kpre)
    flags = flags | jnp.where(fbad, FLAG_FACTOR_FAILED, 0)

    # --- primal infeasibility certificate (OSQP is_primal_infeasible, scaled data) ---
    dy = y - y_prev
    ndy = _amax(dy)
    dyn = dy / jnp.maximum(ndy, DIVISION_TOL)[:, None]
    sup = jnp.sum(jnp.where(hi_inf, jnp.where(dyn > 0, jnp.inf, 0.0), us * jnp.maximum(dyn, 0.0))
                  + jnp.where(lo_inf, jnp.where(dyn < 0, jnp.inf, 0.0), ls * jnp.minimum(dyn, 0.0)), -1)

    # --- unscale, make finite, residuals ---------------------------------------------
    def unscale(xs, zs, ys):
        x = D * xs
        z = zs / E
        y = E * ys / cs[:, None]
        fin = (jnp.all(jnp.isfinite(x), -1) & jnp.all(jnp.isfinite(z), -1) & jnp.all(jnp.isfinite(y), -1))
        x = jnp.clip(jnp.where(jnp.isfinite(x), x, 0.0), -big, big)
        z = jnp.clip(jnp.where(jnp.isfinite(z), z, 0.0), l, u)
        y = jnp.clip(jnp.where(jnp.isfinite(y), y, 0.0), -big, big)
        return x, z, y, fin

    def finish(xs, zs, ys, norms=None):
        """Unscaled (x, z, y), OSQP's residuals and tolerances, finiteness. `norms`: the residual
        norms (prim, dual, |Ax|, |Px|, |Aᵀy|, |q|) of (x, z, y) if already made (the kernel)."""
        x, z, y, fin = unscale(xs, zs, ys)
        if norms is None:
            Ax = _mv(A0, x)
            Px = _mv(P0, x)
            Aty = _mtv(A0, y)
            norms = (_amax(Ax - z), _amax(Px + q0 + Aty), _amax(Ax), _amax(Px), _amax(Aty), _amax(q0))
        prim, dual, nAx, nPx, nAty, nq = norms
        # residuals can overflow for garbage input; keep them finite
        prim = jnp.where(jnp.isfinite(prim), prim, big)
        dual = jnp.where(jnp.isfinite(dual), dual, big)
        eps_p = settings.eps_abs + settings.eps_rel * jnp.maximum(nAx, _amax(z))
        eps_d = settings.eps_abs + settings.eps_rel * jnp.maximum(jnp.maximum(nPx, nAty), nq)
        return x, z, y, prim, dual, eps_p, eps_d, fin

    # jaxlib's CPU LAPACK kernels (getrf, trsm, potrf) each wait on the shared intra-op pool;
    # two running concurrently on a 2-core host deadlock (seen with jaxlib 0.10.2). Make the
    # polishing LU depend on the triangular solve above so that they never run side by side.
    # Without polishing there is no LU, and the barrier would only force the scaled P to be
    # written out for nothing.
    if settings.polish_rounds:
        xs, Ps, qs, As = jax.lax.optimization_barrier((xs, Ps, qs, As))
    zs_admm, ys_admm = z, y
    if _use_pass_kernel(settings, "residuals", dtype):
        # the residuals and the certificate's product in one pass over P and A (qp/fused.py
        # residual_call): ‖Āᵀ Δy / D‖∞ = ‖Aᵀ (E∘Δy)‖∞ on the unscaled A
        from mjx_loco.qp import fused
        xu, zu, yu, _ = unscale(xs, z, y)
        st = fused.residual_call(P_in, q_in, A_in, xu, zu, yu, E * dyn, settings.p_symmetric)
        norms = tuple(st[:, k] for k in (fused.RS_PRIM, fused.RS_DUAL, fused.RS_AX, fused.RS_PX, fused.RS_ATY,
                                         fused.RS_Q))
        Atdy = st[:, fused.RS_ATV]
    else:
        norms = None
        Atdy = _amax(jnp.einsum("bij,bi->bj", As, dyn, precision=HIGHEST) / D)  # unscale columns
    pinf = (ndy > 1e-6) & (Atdy < settings.eps_prim_inf) & (sup < -settings.eps_prim_inf)
    flags = flags | jnp.where(pinf, FLAG_PRIMAL_INFEASIBLE, 0)
    x, z, y, prim, dual, eps_p, eps_d, fin_out = finish(xs, z, y, norms)
    ok_dummy = jnp.zeros(q.shape[:1], bool)
    if settings.polish_rounds:
        # Polishing rounds: the first guesses the active set from ADMM's (z, y) as OSQP does;
        # each further round updates it from the last polished point by the primal-dual
        # active-set rule (add violated rows, drop rows whose multiplier has the wrong sign).
        # A round's point is kept if its signs are consistent and its residuals (relative to
        # OSQP's tolerances) beat the best so far -- OSQP keeps a polished point only if better.
        lower = ((zs_admm - ls) < -ys_admm) & ~is_free
        upper = ((us - zs_admm) < ys_admm) & ~lower & ~is_free
        xc, yc = xs, ys_admm
        score = jnp.maximum(prim / eps_p, dual / eps_d)
        polished = jnp.zeros_like(ok_dummy)

        def polish_round(_, carry):
            best, polished, lower, upper, xc, yc = carry
            xp, yp, sign_ok = _polish(Ps, qs, As, ls, us, is_eq, lower, upper, xc, yc, settings.polish_delta,
                                      settings.polish_refine)
            Axp = _mv(As, xp)
            zp = jnp.clip(Axp, ls, us)
            px, pz, py, pprim, pdual, peps_p, peps_d, pfin = finish(xp, zp, yp)
            pscore = jnp.maximum(pprim / peps_p, pdual / peps_d)
            take = sign_ok & pfin & (pscore <= best[-1])
            sel = lambda a, b: jnp.where(take.reshape(take.shape + (1,) * (a.ndim - 1)), a, b)  # noqa: E731
            best = tuple(sel(a, b) for a, b in zip((px, pz, py, pprim, pdual, peps_p, peps_d, pscore), best))
            # primal-dual active-set update (Hintermüller, Ito & Kunisch 2002), scaled data
            upper = (yp + (Axp - us) > 0) & ~is_free & ~is_eq
            lower = (yp + (Axp - ls) < 0) & ~is_free & ~is_eq & ~upper
            return best, polished | take, lower, upper, xp, yp

        # a loop, not unrolled: one compiled round (compile time grows with unrolled LUs)
        best, polished, *_ = jax.lax.fori_loop(
            0, settings.polish_rounds, polish_round,
            ((x, z, y, prim, dual, eps_p, eps_d, score), polished, lower, upper, xc, yc))
        x, z, y, prim, dual, eps_p, eps_d, score = best
        flags = flags | jnp.where(polished, FLAG_POLISHED, 0)
    flags = flags | jnp.where(fin_out, 0, FLAG_NONFINITE_OUTPUT)
    conv = (prim <= eps_p) & (dual <= eps_d)
    flags = flags | jnp.where(conv, 0, FLAG_NOT_CONVERGED)
    ok = (flags & FLAGS_FAILED) == 0
    return QPSolution(x=x, z=z, y=y, prim_res=prim, dual_res=dual, rho=rho, flags=flags, ok=ok,
                      converged=ok & conv, iters=jnp.full(q.shape[:1], settings.iters, jnp.int32),
                      scale_d=D, scale_e=E, scale_c=cs)


def _polish(P, q, A, l, u, is_eq, lower, upper, x, y, delta, refine):
    """One polishing solve (OSQP, Stellato et al. 2020, section 4.2), batched and static-shaped.

    Solves the equality-constrained QP on the active set (lower | upper | is_eq) through the
    regularised KKT system [[P + δI, A_aᵀ], [A_a, -δI]], with `refine` steps of iterative
    refinement against the unregularised one. Inactive rows keep their place as trivial rows
    (y_i = 0), so every QP of the batch has the same (n+m)-square system. The first solve is
    proximal around (x, y): refinement never moves the part of y in the null space of A_aᵀ
    (degenerate active sets: rank-deficient contact rows, both pyramid faces at f = 0), so
    that part keeps the signs of the multipliers it started from.
    Returns x, y (scaled) and `sign_ok`: the multipliers have the signs the active set implies.
    """
    B, n = q.shape
    m = l.shape[-1]
    act = lower | upper | is_eq
    b = jnp.where(act, jnp.where(upper, u, l), 0.0)
    af = act.astype(q.dtype)
    Aa = A * af[:, :, None]
    top = jnp.concatenate([P, jnp.swapaxes(Aa, -1, -2)], axis=-1)
    bot = jnp.concatenate([Aa, -jnp.eye(m, dtype=q.dtype) * (1.0 - af)[:, None, :]], axis=-1)
    K0 = jnp.concatenate([top, bot], axis=-2)
    reg = jnp.concatenate([jnp.full((B, n), delta, q.dtype), -delta * af], axis=-1)
    Kd = K0 + reg[:, :, None] * jnp.eye(n + m, dtype=q.dtype)
    lu, piv, _ = jax.lax.linalg.lu(Kd)
    rhs = jnp.concatenate([-q, b], axis=-1)

    def lu_solve(r):
        # Flush subnormals first: LAPACK runs outside XLA's flush-to-zero mode on the CPU, and
        # converged ADMM duals decay into the subnormal range (a 10-40x slowdown, seen on jaxlib 0.10.2).
        r = jnp.where(jnp.abs(r) < _TINY, 0.0, r)
        return jax.scipy.linalg.lu_solve((lu, piv), r[..., None])[..., 0]

    sol = lu_solve(rhs + delta * jnp.concatenate([x, -y * af], axis=-1))
    if refine:
        sol = jax.lax.fori_loop(0, refine, lambda _, s: s + lu_solve(rhs - _mv(K0, s)), sol)
    sol = jnp.where(jnp.isfinite(sol), sol, 0.0)
    xp, yp = sol[:, :n], sol[:, n:] * af
    tol = 1e-5 * jnp.maximum(_amax(yp), 1.0)[:, None]
    sign_ok = jnp.all(jnp.where(lower & ~is_eq, yp <= tol, True) & jnp.where(upper & ~is_eq, yp >= -tol, True),
                      axis=-1)
    return xp, yp, sign_ok


def _rho_estimate(F, P, q, A, z, y, rho_vec, rho):
    """OSQP compute_rho_estimate on the scaled problem, at the current (z, y)."""
    x = _x_from_w(F, rho_vec * z - y)
    Ax = _mv(A, x)
    Px = _mv(P, x)
    Aty = _mtv(A, y)
    rp = _amax(Ax - z) / (jnp.maximum(_amax(z), _amax(Ax)) + DIVISION_TOL)
    rd = _amax(Px + q + Aty) / (jnp.maximum(jnp.maximum(_amax(q), _amax(Aty)), _amax(Px)) + DIVISION_TOL)
    new = rho * jnp.sqrt(rp / (rd + DIVISION_TOL))
    new = jnp.clip(new, RHO_MIN, RHO_MAX)
    return jnp.where(jnp.isfinite(new), new, rho)


def _use_fused(settings, dtype) -> bool:
    from mjx_loco.qp.fused import unsupported_reason
    if settings.backend == "xla":
        return False
    why = unsupported_reason(settings, dtype)
    if settings.backend == "pallas":
        if why is not None:
            raise UsageError(f"QPSettings.backend='pallas' cannot run {why}; use backend='xla' or 'auto'")
        return True
    return why is None and jax.default_backend() == "gpu"     # auto


def _use_pass_kernel(settings, field, dtype) -> bool:
    """QPSettings.scale / .residuals (`field`): run that pass over P and A as qp/fused.py's kernel?"""
    mode = getattr(settings, field)
    if mode == "xla":
        return False
    ok = jnp.dtype(dtype) == jnp.float32
    if mode == "pallas":
        if not ok:
            raise UsageError(f"QPSettings.{field}='pallas' needs float32; got dtype {jnp.dtype(dtype).name}; "
                             f"use {field}='auto' or 'xla'")
        return True
    return ok and jax.default_backend() == "gpu"     # auto


def _use_top_kernel(settings, dtype) -> bool:
    """QPSettings.factor_top: run blocked_chol's top level as qp/fused.py's kernels?"""
    if settings.factor_top == "xla":
        return False
    ok = jnp.dtype(dtype) == jnp.float32
    if settings.factor_top == "pallas":
        if not ok:
            raise UsageError(f"QPSettings.factor_top='pallas' needs float32; got dtype {jnp.dtype(dtype).name}; "
                             f"use factor_top='auto' or 'xla'")
        return True
    from mjx_loco._compat import on_gpu
    return ok and on_gpu() and settings.triangular in ("auto", "blocked_chol")     # auto


def _gemms_mode(settings, dtype) -> tuple[str, str]:
    """QPSettings.factor_gemms resolved for admm._factor: (K0's, the Gram products') each "xla", or
    the kernels' dots "ieee" / "x3"."""
    g = settings.factor_gemms
    if g == "auto":
        from mjx_loco._compat import on_gpu
        g = "pallas_x3_gram" if on_gpu() and jnp.dtype(dtype) == jnp.float32 else "xla"
    if g == "xla":
        return "xla", "xla"
    if jnp.dtype(dtype) != jnp.float32:
        raise UsageError(f"QPSettings.factor_gemms={settings.factor_gemms!r} needs float32; got dtype "
                         f"{jnp.dtype(dtype).name}; use factor_gemms='xla' or 'auto'")
    if g == "pallas_x3_gram":
        return "xla", "x3"
    return ("ieee", "ieee") if g == "pallas" else ("x3", "x3")


def _products_in_cols(settings, dtype) -> bool:
    """QPSettings.pad_a_rows=False in effect: the Gram kernel makes L⁻¹Āᵀ and S (a blocked
    triangular on the GPU path), so Ā keeps its true rows and the kernel pads their columns."""
    if settings.pad_a_rows:
        return False
    tri = settings.triangular
    if tri == "auto":
        from mjx_loco._compat import on_gpu
        tri = "blocked_chol" if on_gpu() else "trsm"
    return tri in ("blocked", "blocked_chol") and _gemms_mode(settings, dtype)[1] != "xla"


def _use_loop_kernel(settings, dtype, rho_bounds) -> bool:
    """QPSettings.loop: run the iterations as qp/fused.py's loop kernel?"""
    if settings.loop == "xla":
        return False
    ok = not rho_bounds and jnp.dtype(dtype) == jnp.float32
    if settings.loop == "pallas":
        if not ok:
            raise UsageError(f"QPSettings.loop='{settings.loop}' needs float32 and no ρ update within the iterations; "
                             f"got dtype {jnp.dtype(dtype).name}, ρ updates at {list(rho_bounds)}; use loop='auto'")
        return True
    return ok and jax.default_backend() == "gpu"     # auto


def _solve_fused_flat(P, q, A, l, u, wx, wz, wy, wrho, settings: QPSettings, wscale=None):
    """The fused-kernel path (qp/fused.py) on flat batches; same inputs and outputs as _solve_flat."""
    from mjx_loco.qp import fused
    B, n = q.shape
    m = l.shape[-1]
    dtype = q.dtype
    zeros = lambda k: jnp.zeros((B, k), dtype)   # noqa: E731
    wx = zeros(n) if wx is None else wx
    if wz is None:
        wz, wy = zeros(m), zeros(m)
    rho = jnp.full((B,), settings.rho, dtype)
    if wrho is not None:
        rho = jnp.where(jnp.isfinite(wrho) & (wrho > 0), wrho, rho)
        rho = jnp.clip(rho, RHO_MIN, RHO_MAX)
    x, z, y, st = fused.fused_call(P, q, A, l, u, wx, wz, wy, rho, settings, _max_cond(settings, dtype))
    col = lambda k: st[:, k]                     # noqa: E731
    on = lambda k: col(k) > 0.5                  # noqa: E731
    prim, dual = col(fused.ST_PRIM), col(fused.ST_DUAL)
    flags = (jnp.where(on(fused.ST_FIN_IN), 0, FLAG_NONFINITE_INPUT)
             | jnp.where(on(fused.ST_INVERTED), FLAG_BOUNDS_INVERTED, 0)
             | jnp.where(on(fused.ST_FBAD), FLAG_FACTOR_FAILED, 0)
             | jnp.where(on(fused.ST_PINF), FLAG_PRIMAL_INFEASIBLE, 0)
             | jnp.where(on(fused.ST_FIN_OUT), 0, FLAG_NONFINITE_OUTPUT))
    conv = (prim <= col(fused.ST_EPS_P)) & (dual <= col(fused.ST_EPS_D))
    flags = (flags | jnp.where(conv, 0, FLAG_NOT_CONVERGED)).astype(jnp.int32)
    ok = (flags & FLAGS_FAILED) == 0
    return QPSolution(x=x, z=z, y=y, prim_res=prim, dual_res=dual, rho=col(fused.ST_RHO), flags=flags, ok=ok,
                      converged=ok & conv, iters=jnp.full((B,), settings.iters, jnp.int32),
                      scale_d=jnp.ones((B, n), dtype), scale_e=jnp.ones((B, m), dtype),
                      scale_c=jnp.ones((B,), dtype))


@functools.partial(jax.jit, static_argnames=("settings",))
def _solve_jit(P, q, A, l, u, wx, wz, wy, wrho, wscale, settings):
    batch = jnp.broadcast_shapes(P.shape[:-2], q.shape[:-1], A.shape[:-2], l.shape[:-1], u.shape[:-1])
    n, m = q.shape[-1], l.shape[-1]
    nb = 1
    for s in batch:
        nb *= s

    def flat(a, tail):
        return jnp.broadcast_to(a, batch + tail).reshape((nb,) + tail)

    args = [flat(P, (n, n)), flat(q, (n,)), flat(A, (m, n)), flat(l, (m,)), flat(u, (m,))]
    if wx is not None:
        wx = flat(wx, (n,))
    if wz is not None:
        wz, wy = flat(wz, (m,)), flat(wy, (m,))
    if wrho is not None:
        wrho = flat(wrho, ())
    if wscale is not None:
        wscale = (flat(wscale[0], (n,)), flat(wscale[1], (m,)), flat(wscale[2], ()))
    impl = _solve_fused_flat if _use_fused(settings, args[1].dtype) else _solve_flat
    sol = impl(*args, wx, wz, wy, wrho, settings, wscale)
    return jax.tree.map(lambda a: a.reshape(batch + a.shape[1:]), sol)


def solve(P, q, A, l, u, settings: QPSettings = QPSettings(), warm: Optional[Any] = None) -> QPSolution:
    """Solve a batch of dense QPs  min 1/2 x'Px + q'x  s.t.  l <= Ax <= u  with a fixed ADMM budget.

    OSQP's ADMM (Stellato et al. 2020) in condensed form, unrolled to exactly `settings.iters`
    iterations (no early exit, so the cost is data-independent), then optional polishing.
    One jit-compiled program per (shapes, dtype, settings, which warm fields are given).

    Args:
      P: (..., n, n) PSD cost; only its symmetric part (P + P^T)/2 is used.
      q: (..., n) linear cost.
      A: (..., m, n) constraint matrix.
      l, u: (..., m) bounds. ±inf (or |bound| >= settings.inf_bound) is infinite; a row with
        both bounds infinite is free; l == u makes an equality row (ρ_eq = rho_eq_scale·ρ).
        The leading (batch) axes of all five broadcast against each other.
      settings: QPSettings (hashable, static). `QPSettings()` is the cold-start default: 1200
        iterations, 9 ρ re-estimations, 6 polishing rounds; it meets the issue's float32
        target (median ||x - x_osqp||_inf / max(1, ||x_osqp||_inf) <= 1e-3, p99 <= 1e-2) on the
        TSID-shaped QPs of tsid_like (tests/test_qp.py::test_tsid_cold_default_accuracy).
        `QPSettings.warm(k)` (the controller's setting: k iterations, no ρ update) is meant
        for warm starts. Settings are checked: a bad value raises UsageError.
      warm: optional warm start, a QPWarmStart(x, z, y[, rho]) or the previous QPSolution
        (x (..., n), z and y (..., m), rho (...,)). z, y start the iteration, x is the
        proximal centre of OSQP's σ-term (so the exact previous solution is a fixed point),
        rho (if given and > 0) replaces settings.rho. Non-finite entries are treated as 0.

    Returns:
      QPSolution, batch shape = the broadcast batch shape, dtype of the inputs (float32
      unless x64 is on and float64 is passed). Every field is finite, whatever the input:
        x (..., n), z (..., m) with l <= z <= u, y (..., m) (OSQP's sign: y > 0 on active
          upper bounds, y < 0 on active lower bounds; P x + q + A^T y = 0 at a solution).
        prim_res (...) = ||A x - z||_inf and dual_res (...) = ||P x + q + A^T y||_inf, OSQP's
          residuals, on the unscaled (sanitised) data; after polishing, z = Π_[l,u](A x).
        rho (...): the inequality-row ρ in use at the end (scaled problem), for warm starts.
        flags (...) int32 bitmask:
          FLAG_NONFINITE_INPUT (1)   NaN/inf in P, q, A (set to 0) or NaN in l, u (made free)
          FLAG_BOUNDS_INVERTED (2)   some l > u
          FLAG_FACTOR_FAILED (4)     K = P + σI + A^T diag(ρ) A not positive definite (e.g. P not
                                     PSD): replaced by its diagonal
          FLAG_NONFINITE_OUTPUT (8)  an iterate overflowed; x, y zeroed / clipped
          FLAG_NOT_CONVERGED (16)    OSQP's termination test fails: prim_res > eps_abs +
                                     eps_rel·max(|Ax|, |z|) or dual_res > eps_abs +
                                     eps_rel·max(|Px|, |A^T y|, |q|) (∞-norms)
          FLAG_PRIMAL_INFEASIBLE (32) the last y step certifies infeasibility (OSQP's test)
          FLAG_POLISHED (64)         informational: a polished point was accepted
        ok (...) = no bit of FLAGS_FAILED (1|2|4|8|32) set; converged (...) = ok and not 16.
        iters (...) = settings.iters.

    Raises UsageError for inconsistent shapes or bad settings. jit- and vmap-able; not
    differentiable in any useful sense (no custom VJP).
    """
    settings = settings.validate()
    P, q, A, l, u = (jnp.asarray(a) for a in (P, q, A, l, u))
    dtype = jnp.result_type(P, q, A, l, u)
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.float32
    P, q, A, l, u = (a.astype(dtype) for a in (P, q, A, l, u))
    if P.ndim < 2 or q.ndim < 1 or A.ndim < 2 or l.ndim < 1 or u.ndim < 1:
        raise UsageError(f"solve: need P (...,n,n), q (...,n), A (...,m,n), l/u (...,m); got shapes "
                         f"{P.shape}, {q.shape}, {A.shape}, {l.shape}, {u.shape}")
    n, m = q.shape[-1], l.shape[-1]
    if P.shape[-2:] != (n, n) or A.shape[-2:] != (m, n) or u.shape[-1] != m:
        raise UsageError(f"solve: inconsistent shapes P {P.shape}, q {q.shape}, A {A.shape}, l {l.shape}, "
                         f"u {u.shape}; need P (...,n,n), q (...,n), A (...,m,n), l/u (...,m)")
    try:
        jnp.broadcast_shapes(P.shape[:-2], q.shape[:-1], A.shape[:-2], l.shape[:-1], u.shape[:-1])
    except ValueError:
        raise UsageError(f"solve: batch axes do not broadcast: P {P.shape}, q {q.shape}, A {A.shape}, "
                         f"l {l.shape}, u {u.shape}") from None
    if settings.eq_rows > min(m, n):
        raise UsageError(f"QPSettings.eq_rows={settings.eq_rows}: more equality rows than this QP's "
                         f"m={m} rows or n={n} variables; need eq_rows <= min(m, n)")
    wx = wz = wy = wrho = wscale = None
    if warm is not None:
        if getattr(warm, "z", None) is None or getattr(warm, "y", None) is None:
            raise UsageError("solve: warm start needs z and y (a QPWarmStart(x, z, y) or a QPSolution)")
        wz = jnp.asarray(warm.z, dtype)
        wy = jnp.asarray(warm.y, dtype)
        if wz.shape[-1] != m or wy.shape[-1] != m:
            raise UsageError(f"solve: warm z {wz.shape} / y {wy.shape} must end in m={m}")
        if getattr(warm, "x", None) is not None:
            wx = jnp.asarray(warm.x, dtype)
            if wx.shape[-1] != n:
                raise UsageError(f"solve: warm x {wx.shape} must end in n={n}")
        if getattr(warm, "rho", None) is not None:
            wrho = jnp.asarray(warm.rho, dtype)
        sc = tuple(getattr(warm, k, None) for k in ("scale_d", "scale_e", "scale_c"))
        if settings.warm_scaling and all(v is not None for v in sc):
            wscale = tuple(jnp.asarray(v, dtype) for v in sc)
            if wscale[0].shape[-1] != n or wscale[1].shape[-1] != m:
                raise UsageError(f"solve: warm scale_d {wscale[0].shape} / scale_e {wscale[1].shape} "
                                 f"must end in n={n} / m={m}")
    return _solve_jit(P, q, A, l, u, wx, wz, wy, wrho, wscale, settings)
