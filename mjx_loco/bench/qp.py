"""Benchmark of the batched ADMM QP solver (issue 3). Not a test: it times, it does not assert.

    python -m mjx_loco.bench.qp [--quick] [--batches 4096,8192,16384] [--out DIR]
                                [--source controller|tsid_like] [--closed-chain]
                                [--pool 1024] [--osqp-n 500] [--reps 5] [--warm-iters 50]
                                [--accel-box] [--bandwidth GBPS]

QPs: `--pool` unique QPs, tiled to each batch size (the GPU work does not depend on whether QPs
repeat; accuracy is measured on the unique pool). `--source`:
  controller  the TSID controller's own QPs, mjx_loco.qp.controller_qps.controller_batch
              (mjx_loco.control.tsid.build_qp at random states near the crouch, double / left /
              right single support; open chain, TSIDConfig() defaults: n = 42 and m = 50 with
              the soft stance rows and no normal-force rows, +8 with --normal-rows, +12 with
              contact_mode 'hard'; --closed-chain for the closed-chain robot: n = 50, m = 58).
              The default when mujoco-mjx imports.
  tsid_like   the stand-in of mjx_loco.qp.tsid_like.generate (MuJoCo C quantities of a 12-joint
              biped; n = 30, m = 50, or m = 68 with --accel-box). The default without mujoco-mjx.
The OSQP baseline, the OSQP reference and the accuracy columns use the same pool.

For each batch size it reports, for
  (a) cold: the solver's DEFAULT settings from a cold start, and
  (b) warm: the controller's setting (mjx_loco.control.tsid.controller_qp_settings(iters)),
      warm-started from the cold solution of a perturbed copy of each QP (q, l, u moved by
      about 1 %: one millisecond of closed loop), with rho = TSIDConfig().qp_rho on the
      controller's QPs (as tsid_step does; --warm-rho overrides),
QPs/s two ways: per call (median of `--reps` timed calls, each blocked with
block_until_ready; the first call, which compiles, is reported apart) and streamed (`--reps`
calls back to back, blocked once: the device's throughput when the host queues ahead, as in a
jitted training step), median / p99 of ||x - x_osqp||_inf / max(1, ||x_osqp||_inf)
against OSQP at eps 1e-9, the number of non-finite entries and the flag counts.
OSQP (C, one CPU core, default eps 1e-3, cold) is timed on `--osqp-n` QPs of the same pool.
The "warm" rows run the XLA program (QPSettings.backend='xla'); with --warm-backends
xla,pallas (the default on a GPU) "fused-wK" rows run the same settings as one fused Pallas
kernel per QP (mjx_loco.qp.fused, K Triton warps per program, --pallas-warps), and a "loopk" row
the warm settings with only the ADMM iterations as one Pallas kernel per QP (QPSettings.loop=
"pallas"). The controller runs XLA's setup with the loop kernel on a GPU (its loop="auto",
since session 9), i.e. the "loopk" row, and XLA's loop elsewhere ("warm"); EnvConfig.with_qp(
backend=..., loop=...) changes it.

The floor: one condensed ADMM iteration reads the m x m matrix S of each QP (float32) plus a
few m-vectors and does one m x m matvec. bytes/iter/QP x iters x QPs/s, compared with the
card's HBM bandwidth (small table by device name, or --bandwidth), says how close the
iteration loop runs to the memory bound (the once-per-solve setup, Ruiz scaling, Cholesky,
forming S and, cold, polishing, is not in that count).

--quick: tiny pool and batches, 2 reps: a CPU smoke test (< 60 s).
Writes DIR/qp_bench.json (default runs/bench-qp) after every batch size and prints a table last.
"""
from __future__ import annotations

import argparse
import dataclasses
import datetime
import platform
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from mjx_loco.common import UsageError, check, cli_main, write_json

# HBM bandwidth in bytes/s by device-name substring (vendor figures), most specific first.
BANDWIDTH = (("H200", 4.8e12), ("H100 PCIe", 2.0e12), ("H100 NVL", 3.9e12), ("H100", 3.35e12),
             ("A100-SXM4-80GB", 2.04e12), ("A100", 1.56e12), ("L40S", 0.864e12), ("RTX 4090", 1.008e12))


class _ArgParser(argparse.ArgumentParser):
    def error(self, message):
        raise UsageError(message)


def _parse(argv):
    from mjx_loco.qp.admm import FACTOR_GEMMS, FACTOR_PRODUCTS, FACTOR_TOPS, MATVECS, TRIANGULAR
    p = _ArgParser(prog="python -m mjx_loco.bench.qp", description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="tiny CPU smoke test")
    p.add_argument("--batches", default=None, help="comma-separated batch sizes (default 4096,8192,16384)")
    p.add_argument("--out", default="runs/bench-qp", help="directory for qp_bench.json")
    p.add_argument("--source", default=None, choices=("controller", "tsid_like"),
                   help="QPs: the controller's own (tsid.build_qp) or tsid_like's stand-in "
                        "(default: controller when mujoco-mjx imports, else tsid_like)")
    p.add_argument("--closed-chain", action="store_true", help="--source controller: the closed-chain robot")
    p.add_argument("--normal-rows", action=argparse.BooleanOptionalAction, default=None,
                   help="--source controller: TSIDConfig.normal_rows, the 8 normal-force rows (default off)")
    p.add_argument("--single-stance", action="store_true",
                   help="--source controller: TSIDConfig.single_stance, only the stance foot's forces "
                        "(left and right single support; n 42 -> 30, m 50 -> 34 open chain)")
    p.add_argument("--pool", type=int, default=None, help="unique QPs generated (default 1024)")
    p.add_argument("--osqp-n", type=int, default=None, help="QPs timed with OSQP (default 500)")
    p.add_argument("--reps", type=int, default=None, help="timed calls per setting (default 5)")
    p.add_argument("--warm-iters", type=int, default=None,
                   help="controller ADMM iterations (default: the controller's, tsid.controller_qp_settings)")
    p.add_argument("--warm-rho", type=float, default=None,
                   help="override the warm start's rho; default: --source controller uses TSIDConfig().qp_rho"
                        " as tsid_step does, tsid_like keeps the rho of the previous solution")
    p.add_argument("--perturb", type=float, default=0.01, help="relative size of the q/l/u perturbation")
    p.add_argument("--accel-box", action="store_true", help="add |qdd| <= 500 rows (m = 68)")
    p.add_argument("--bandwidth", type=float, default=None, help="memory bandwidth in GB/s (default: table)")
    p.add_argument("--matvec", default=None, choices=MATVECS,
                   help="QPSettings.matvec for both settings (speed only; default: the settings' own)")
    p.add_argument("--unroll", type=int, default=None, help="QPSettings.unroll for both settings (speed only)")
    p.add_argument("--triangular", default=None, choices=TRIANGULAR,
                   help="QPSettings.triangular for the XLA rows (speed only; default: the settings' own: "
                        "trsm cold, auto = blocked_chol on a GPU warm)")
    p.add_argument("--factor-products", default=None, choices=FACTOR_PRODUCTS,
                   help="QPSettings.factor_products for both settings (speed only; default: the settings' own: "
                        "einsum cold, reduce warm; used by the blocked triangular modes)")
    p.add_argument("--factor-top", default=None, choices=FACTOR_TOPS,
                   help="QPSettings.factor_top for the warm settings (speed only; default: the settings' own: "
                        "auto = the top level of blocked_chol as two Pallas kernels on a GPU)")
    p.add_argument("--factor-gemms", default=None, choices=FACTOR_GEMMS,
                   help="QPSettings.factor_gemms for the warm settings (default: the settings' own, auto = "
                        "pallas_x3_gram on a GPU): K0, L⁻¹Āᵀ and S as per-QP kernels, IEEE float32 (pallas) or "
                        "3xTF32 (pallas_x3) dots, or L⁻¹Āᵀ and S alone (pallas_x3_gram)")
    p.add_argument("--factor-k-in-scale", action="store_true",
                   help="QPSettings.factor_k_in_scale for the warm settings (with --factor-gemms pallas or "
                        "pallas_x3): K0 made in the scale kernel where it runs for the loop kernel")
    p.add_argument("--pad-a-rows", action=argparse.BooleanOptionalAction, default=None,
                   help="QPSettings.pad_a_rows for the warm settings (default: the settings' own): with "
                        "--no-pad-a-rows and the Gram kernel, Ā keeps its m rows and the Gram kernel pads "
                        "L⁻¹Āᵀ and S in columns for the loop kernel")
    p.add_argument("--warm-backends", default=None,
                   help="comma-separated QPSettings.backend values timed at the warm setting: xla, pallas "
                        "(default: xla,pallas on a GPU, xla elsewhere, where pallas is only interpreted)")
    p.add_argument("--pallas-warps", default="16",
                   help="comma-separated Triton warps per program for the fused-kernel rows (default 16, "
                        "QPSettings' default; 'none': no fused rows)")
    p.add_argument("--loop-warps", default="",
                   help="comma-separated Triton warps per program for extra loop-kernel rows loopk-wK "
                        "(the 'loopk' row keeps the controller's own; default: none)")
    p.add_argument("--loop-sym", action="store_true",
                   help="also time the loop kernel with the other QPSettings.matvec: rows loopk-sym* "
                        "('symmetric') when the settings' own is not symmetric, else loopk-einsum*")
    p.add_argument("--warm-scaling", action=argparse.BooleanOptionalAction, default=None,
                   help="warm XLA rows: one Ruiz step from the previous solution's equilibration (QPSettings "
                        "scaling=1, warm_scaling=True), or with --no-warm-scaling OSQP's 10 from the identity "
                        "(default: the controller's setting, which is the former)")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    if a.warm_backends is not None:
        a.warm_backends = [s.strip() for s in a.warm_backends.split(",") if s.strip()]
        check(a.warm_backends and all(b in ("xla", "pallas") for b in a.warm_backends),
              f"--warm-backends {a.warm_backends}: allowed: comma-separated xla, pallas")
    def warps(flag, text, empty_ok):
        if text.strip().lower() == "none" or (empty_ok and not text.strip()):
            return []
        try:
            w = [int(s) for s in text.split(",") if s.strip()]
        except ValueError:
            raise UsageError(f"{flag} {text!r}: need comma-separated integers (1, 2, 4, 8, 16)") from None
        check(w and all(k in (1, 2, 4, 8, 16) for k in w), f"{flag} {text!r}: allowed: 1, 2, 4, 8, 16")
        return w

    a.pallas_warps = warps("--pallas-warps", a.pallas_warps, False)
    a.loop_warps = warps("--loop-warps", a.loop_warps, True)
    if a.batches is None:
        a.batches = "8" if a.quick else "4096,8192,16384"
    try:
        a.batches = [int(s) for s in a.batches.split(",") if s.strip()]
    except ValueError:
        raise UsageError(f"--batches {a.batches!r}: need comma-separated positive integers") from None
    check(len(a.batches) > 0 and all(b > 0 for b in a.batches), f"--batches {a.batches}: need positive integers")
    a.pool = a.pool if a.pool is not None else (16 if a.quick else 1024)
    a.osqp_n = a.osqp_n if a.osqp_n is not None else (16 if a.quick else 500)
    a.reps = a.reps if a.reps is not None else (2 if a.quick else 5)
    check(a.pool > 0, f"--pool {a.pool}: must be > 0")
    check(a.osqp_n > 0, f"--osqp-n {a.osqp_n}: must be > 0")
    check(a.reps > 0, f"--reps {a.reps}: must be > 0")
    check(a.warm_iters is None or a.warm_iters >= 0, f"--warm-iters {a.warm_iters}: must be >= 0")
    check(a.perturb >= 0, f"--perturb {a.perturb}: must be >= 0")
    check(a.bandwidth is None or a.bandwidth > 0, f"--bandwidth {a.bandwidth}: must be > 0 (GB/s)")
    if a.source is None:
        a.source = "controller" if _have_mjx() else "tsid_like"
    check(not (a.accel_box and a.source == "controller"),
          "--accel-box: only with --source tsid_like (the controller's QP has no such rows)")
    check(not (a.closed_chain and a.source == "tsid_like"), "--closed-chain: only with --source controller")
    check(not (a.normal_rows is not None and a.source == "tsid_like"),
          "--normal-rows/--no-normal-rows: only with --source controller")
    check(not (a.single_stance and a.source == "tsid_like"), "--single-stance: only with --source controller")
    return a


def _have_mjx() -> bool:
    try:
        from mujoco import mjx  # noqa: F401
    except ImportError:
        return False
    return True


def make_pool(source: str, n: int, seed: int, accel_box: bool = False, closed_chain: bool = False,
              normal_rows: bool | None = None, single_stance: bool = False):
    """`n` QPs (tsid_like.QPBatch, float64) from `source`, and a one-line description of them."""
    if source == "controller":
        if not _have_mjx():
            raise UsageError("--source controller needs mujoco-mjx (pip install mujoco-mjx), or pass --source tsid_like")
        from mjx_loco.control.tsid import TSIDConfig
        from mjx_loco.qp import controller_qps

        chain = "closed" if closed_chain else "open"
        kw = {} if normal_rows is None else {"normal_rows": normal_rows}
        cfg = TSIDConfig(single_stance=single_stance, **kw)
        mix = ("single_left", "single_right") if single_stance else True
        return (controller_qps.controller_batch(n, seed=seed, closed_chain=closed_chain, cfg=cfg, stance_mix=mix),
                f"mjx_loco.qp.controller_qps.controller_batch ({chain} chain, TSIDConfig() defaults"
                + ("" if normal_rows is None else f" but normal_rows={normal_rows}")
                + (", single_stance=True: left / right single support" if single_stance else "") + ")")
    from mjx_loco.qp import tsid_like

    return (tsid_like.generate(n, seed=seed, accel_box=accel_box),
            f"mjx_loco.qp.tsid_like.generate (accel_box={accel_box})")


def controller_settings(iters=None):
    """The controller's warm-start QPSettings (mjx_loco.control.tsid; its iteration count unless
    `iters` is given), or the same thing built here when the controller cannot be imported (it
    needs mujoco-mjx)."""
    kw = {} if iters is None else {"iters": iters}
    try:
        from mjx_loco.control.tsid import controller_qp_settings

        return controller_qp_settings(**kw), "mjx_loco.control.tsid.controller_qp_settings"
    except ImportError:
        from mjx_loco.qp import QPSettings

        return (QPSettings.warm(iters if iters is not None else 50, polish_rounds=0),
                "QPSettings.warm(iters, polish_rounds=0) (tsid import failed)")


def perturb(batch, rel: float, seed: int):
    """q, l, u moved by about `rel` (relative, per entry); equality rows stay equalities, l <= u kept."""
    rng = np.random.default_rng(seed)
    P, q, A, l, u = batch.arrays
    q2 = q * (1.0 + rel * rng.standard_normal(q.shape))
    shift = rel * rng.standard_normal(l.shape)
    fin_l, fin_u = np.isfinite(l), np.isfinite(u)
    mag = np.maximum(np.where(fin_l, np.abs(l), 0.0), np.where(fin_u, np.abs(u), 0.0))
    l2 = np.where(fin_l, l + shift * mag, l)
    u2 = np.where(fin_u, u + shift * mag, u)
    return type(batch)(P, q2, A, l2, u2, batch.variant)


def floor_model(n: int, m: int, iters: int, prox_every: int) -> dict:
    """Bytes and FLOPs of the condensed iteration loop per QP (float32)."""
    # read S (m*m) + c, rho, l, u, z, y (6 m-vectors); write z, y (2 m-vectors)
    bytes_iter = 4 * (m * m + 8 * m)
    flops_iter = 2 * m * m + 12 * m
    # a proximal refresh: x (two triangular solves n^2 each + B^T w n*m), c = -B^T b (n*m)
    n_prox = (iters - 1) // prox_every if prox_every > 0 and iters > 0 else 0
    return dict(bytes_per_iter=bytes_iter, flops_per_iter=flops_iter, iters=iters,
                loop_bytes=bytes_iter * iters, loop_flops=flops_iter * iters + n_prox * (4 * n * n + 4 * n * m),
                note="per QP, iteration loop only (S read once per iteration); setup not counted")


def fused_floor(n: int, m: int, iters: int, scaling: int, prox_every: int) -> dict:
    """Operations and bytes per QP of the fused kernel (mjx_loco.qp.fused), on its padded tiles.

    A count of the kernel as written, not of the minimum: every tile operation touches the whole
    N x N / M x N / M x M tile (masks, not slices). 'ops' counts one per element per elementwise
    op, two per multiply-add; bytes are the QP read once and the solution written once."""
    from mjx_loco.qp.fused import padded_sizes

    N, M = padded_sizes(n, m)
    pm = N * N + M * N                        # elements of P and A
    ops = (8 * pm                             # sanitise, symmetrise (twice: start and residuals)
           + scaling * (2 * N * N + 4 * M * N) + 3 * pm   # Ruiz: per step three weighted maxes over |P|,
                                              # |A| (multiply + max); |.| and the scaling once
           + 2 * N * M * N + 2 * pm           # K0 = P + A^T diag(rho) A, Gershgorin bound
           + n * 6 * N * N                    # Cholesky: column extract (2), outer update (2), L update (2)
           + n * (6 * N * N + 8 * N * M)      # L^-1 and L^-1 A^T row by row: A column extract (2),
                                              # row extract (2), matvecs (2 each), row writes (2 each)
           + 2 * M * N * M                    # S = Bt^T Bt
           + iters * (2 * M * M + 10 * M)     # ADMM iterations
           + ((iters - 1) // prox_every if prox_every > 0 and iters > 0 else 0) * (4 * N * M + 4 * N * N)
           + 6 * N * M + 2 * N * N)           # x, residuals, certificate
    nbytes = 4 * (n * n + m * n + n + 2 * m + n + 2 * m + 1) + 4 * (n + 2 * m + 16)
    return dict(N=N, M=M, ops=ops, bytes=nbytes,
                note="per QP, whole warm solve in one kernel (padded tiles; see bench.qp.fused_floor)")


def _bandwidth(device_name: str, override_gbps):
    if override_gbps is not None:
        return override_gbps * 1e9, "--bandwidth"
    for key, bw in BANDWIDTH:
        if key.lower() in device_name.lower():
            return bw, f"table ({key})"
    return None, "unknown device: pass --bandwidth GB/s"


def _stats(x, x_ref, flags):
    from mjx_loco.qp import reference as ref

    x = np.asarray(x, np.float64)
    err = ref.rel_err(x, x_ref)
    err = np.where(np.isfinite(err), err, np.inf)
    fl = np.asarray(flags)
    names = {"nonfinite_input": 1, "bounds_inverted": 2, "factor_failed": 4, "nonfinite_output": 8,
             "not_converged": 16, "primal_infeasible": 32, "polished": 64}
    return dict(err_median=float(np.median(err)), err_p99=float(np.percentile(err, 99)),
                err_max=float(np.max(err)), n_err=int(err.size),
                nonfinite=int((~np.isfinite(x)).sum()),
                flag_counts={k: int(((fl & v) != 0).sum()) for k, v in names.items()},
                n_clean=int((fl == 0).sum()))


def _time_solve(fn, args, reps):
    import jax

    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t0)
    return out, first, float(np.median(ts)), ts


def _time_stream(fn, args, reps):
    """Seconds per call of `reps` calls issued back to back and blocked once at the end (after one
    blocked warm-up call). The host then queues the next batch while the device runs the last,
    as a jitted training step that calls the solver does; the per-call timing of _time_solve adds
    the host's dispatch of every call (on an H100 in session 28, 1.6 ms per call of the
    controller's warm solve at 16384 QPs, ~100 kernels: experiments/warm_gap.py)."""
    import jax

    jax.block_until_ready(fn(*args))
    t0 = time.perf_counter()
    outs = [fn(*args) for _ in range(reps)]
    jax.block_until_ready(outs)
    return (time.perf_counter() - t0) / reps


def _loop_settings(warm_s, loop_warps=(), other_form=False, passes=None):
    """The loop-kernel rows: "loopk" is the warm XLA row's settings with the iterations as one
    Pallas kernel per QP (QPSettings.loop="pallas"; XLA's setup, so it keeps the warm-started
    scaling); "loopk-wK" the same at K Triton warps per program; with other_form (--loop-sym) the
    same rows in the other matvec form. The controller's own form is "symmetric" since session 10,
    so comparing against it needs "einsum" (rows loopk-einsum*): a "-sym" row would time the same
    program twice, as session 27's H100 run did under two names. `passes`: the loop rows'
    QPSettings.scale and .residuals (the controller's, a dict); when either is not "xla", a
    "loopk-xlapasses" row has XLA's for both, so one run times the scale and residual kernels
    against them."""
    passes = passes or {}
    base = dataclasses.replace(warm_s, loop="pallas", **passes).validate()
    other = ("-einsum", "einsum") if base.matvec == "symmetric" else ("-sym", "symmetric")
    forms = [("", base.matvec)] + ([other] if other_form else [])
    rows = {f"loopk{tag}{'' if w is None else f'-w{w}'}": dataclasses.replace(
                base, matvec=mv, pallas_warps=base.pallas_warps if w is None else w).validate()
            for tag, mv in forms for w in [None] + list(loop_warps)}
    if any(v != "xla" for v in passes.values()):
        rows["loopk-xlapasses"] = dataclasses.replace(base, scale="xla", residuals="xla").validate()
    return rows


def _main(argv: Sequence[str] | None = None) -> None:
    a = _parse(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)

    import jax
    import jax.numpy as jnp
    import jaxlib

    from mjx_loco.qp import QPSettings, solve
    from mjx_loco.qp import reference as ref

    dev = jax.devices()[0]
    dev_name = getattr(dev, "device_kind", str(dev))
    bw, bw_src = _bandwidth(dev_name, a.bandwidth)
    cold_s = QPSettings()
    warm_s, warm_src = controller_settings(a.warm_iters)
    # the "warm" rows: the XLA program, XLA's loop, scaling and residuals too. On a GPU the
    # controller's loop="auto" runs the loop kernel and its scale="auto", residuals="auto" the scale
    # and residual kernels: that is the "loopk" row; the "loopk-xlapasses" row has the loop kernel
    # with XLA's scaling and residuals
    ctrl_passes = dict(scale=warm_s.scale, residuals=warm_s.residuals)
    warm_s = dataclasses.replace(warm_s, backend="xla", loop="xla", scale="xla", residuals="xla")
    if a.warm_scaling is not None:
        warm_s = dataclasses.replace(warm_s, **(dict(scaling=1, warm_scaling=True) if a.warm_scaling
                                                 else dict(scaling=10, warm_scaling=False))).validate()
    if a.warm_backends is None:
        a.warm_backends = ["xla", "pallas"] if jax.default_backend() == "gpu" else ["xla"]
    # extra warm rows: the same settings as one fused kernel per QP (mjx_loco.qp.fused)
    # (with_backend: the kernel takes no start scaling, so it equilibrates from the identity)
    fused_s = {f"fused-w{w}": dataclasses.replace(warm_s.with_backend("pallas"), pallas_warps=w)
               for w in a.pallas_warps} if "pallas" in a.warm_backends else {}
    speed = {k: v for k, v in (("matvec", a.matvec), ("unroll", a.unroll), ("triangular", a.triangular),
                               ("factor_products", a.factor_products)) if v is not None}
    if speed:
        cold_s = dataclasses.replace(cold_s, **speed).validate()
        warm_s = dataclasses.replace(warm_s, **speed).validate()
    if a.factor_top is not None:
        warm_s = dataclasses.replace(warm_s, factor_top=a.factor_top).validate()
    if a.pad_a_rows is not None:
        warm_s = dataclasses.replace(warm_s, pad_a_rows=a.pad_a_rows).validate()
    if a.factor_gemms is not None or a.factor_k_in_scale:
        warm_s = dataclasses.replace(warm_s, factor_gemms=a.factor_gemms or warm_s.factor_gemms,
                                     factor_k_in_scale=a.factor_k_in_scale or warm_s.factor_k_in_scale).validate()
    loop_s = _loop_settings(warm_s, a.loop_warps, a.loop_sym, ctrl_passes) if "pallas" in a.warm_backends else {}
    result = dict(date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                  jax_version=jax.__version__, jaxlib_version=jaxlib.__version__, device=dev_name,
                  platform=dev.platform, host=platform.node(), python=platform.python_version(),
                  args=vars(a), bandwidth_bytes_per_s=bw, bandwidth_source=bw_src,
                  cold_settings=_settings_dict(cold_s), warm_settings=_settings_dict(warm_s),
                  warm_settings_source=warm_src, warm_backends=a.warm_backends,
                  fused_settings={k: _settings_dict(v) for k, v in fused_s.items()},
                  loop_settings={k: _settings_dict(v) for k, v in loop_s.items()}, results=[])
    print(f"device {dev_name} ({dev.platform}), jax {jax.__version__}, bandwidth "
          f"{'?' if bw is None else f'{bw / 1e12:.2f} TB/s'} [{bw_src}]", flush=True)

    # ---- QPs and the OSQP reference ----------------------------------------------------------------
    try:
        import mujoco  # noqa: F401  (both sources build the QPs from MuJoCo models)
        import osqp  # noqa: F401
    except ImportError as e:
        raise UsageError(f"the QP bench needs mujoco and osqp ({e}); install them (pip install mujoco osqp)") from None
    t0 = time.perf_counter()
    pool, pool_desc = make_pool(a.source, a.pool, a.seed, accel_box=a.accel_box, closed_chain=a.closed_chain,
                                normal_rows=a.normal_rows, single_stance=a.single_stance)
    prev = perturb(pool, a.perturb, a.seed + 1)
    t_gen = time.perf_counter() - t0
    n, m = pool.q.shape[1], pool.l.shape[1]
    result.update(source=a.source, source_detail=pool_desc, n=n, m=m, pool_s=t_gen)
    warm_rho, result["warm_rho_source"] = a.warm_rho, "--warm-rho"
    if warm_rho is None and a.source == "controller":
        from mjx_loco.control.tsid import TSIDConfig

        warm_rho, result["warm_rho_source"] = TSIDConfig().qp_rho, "TSIDConfig().qp_rho (as tsid_step)"
    if warm_rho is None:
        result["warm_rho_source"] = "the previous (cold) solution's rho"
    result["warm_rho"] = warm_rho
    print(f"generated {a.pool} QPs from {a.source} (n={n}, m={m}) in {t_gen:.1f} s", flush=True)
    t0 = time.perf_counter()
    r_ref = ref.osqp_solve(*pool.arrays, eps=1e-9)
    t_ref = time.perf_counter() - t0
    n_os = min(a.osqp_n, a.pool)
    r_os = ref.osqp_solve(*pool.take(np.arange(n_os)).arrays, eps=1e-3)
    os_solve = float(np.sum(r_os.solve_time))
    result["osqp"] = dict(n=n_os, eps=1e-3, qps_per_s_solve=n_os / os_solve, qps_per_s_wall=n_os / r_os.wall_time,
                          iters_median=float(np.median(r_os.iters)), solved=int(r_os.solved.sum()),
                          err_vs_1e9=_stats(r_os.x, r_ref.x[:n_os], np.zeros(n_os, np.int32)),
                          reference_eps=1e-9, reference_solved=int(r_ref.solved.sum()), reference_s=t_ref)
    print(f"OSQP (1 core, eps 1e-3): {result['osqp']['qps_per_s_solve']:.0f} QPs/s (solve time), "
          f"{result['osqp']['qps_per_s_wall']:.0f} QPs/s (with setup); reference at 1e-9 took {t_ref:.1f} s",
          flush=True)
    ok_ref = r_ref.solved
    result["floor_cold"] = floor_model(n, m, cold_s.iters, cold_s.prox_every)
    result["floor_warm"] = floor_model(n, m, warm_s.iters, warm_s.prox_every)
    fs = warm_s.with_backend("pallas")
    result["floor_fused"] = fused_floor(n, m, fs.iters, fs.scaling, fs.prox_every)

    def cold_fn(P, q, A, l, u):
        return solve(P, q, A, l, u, cold_s)

    def warm_with(settings):
        def fn(P, q, A, l, u, wx, wz, wy, wrho, wd, we, wc):
            from mjx_loco.qp import QPWarmStart

            return solve(P, q, A, l, u, settings, warm=QPWarmStart(x=wx, z=wz, y=wy, rho=wrho,
                                                                   scale_d=wd, scale_e=we, scale_c=wc))
        return fn

    warm_fn = warm_with(warm_s)

    # solve() is jitted inside (cached per shape and settings): no outer jit, so the tests' compiles are reused
    cold_j, warm_j = cold_fn, warm_fn
    f32 = lambda arrs: tuple(jnp.asarray(x, jnp.float32) for x in arrs)  # noqa: E731

    with jax.default_matmul_precision("highest"):
        for B in a.batches:
            idx = np.arange(B) % a.pool
            cur = f32(pool.take(idx).arrays)
            old = f32(prev.take(idx).arrays)
            row = dict(batch=B, n=n, m=m)
            # (a) cold default
            sol, first, med, ts = _time_solve(cold_j, cur, a.reps)
            u = np.arange(min(B, a.pool))
            keep = u[ok_ref[u]]
            row["cold"] = dict(first_call_s=first, median_s=med, times_s=ts, qps_per_s=B / med,
                               **_stats(np.asarray(sol.x)[keep], r_ref.x[keep], np.asarray(sol.flags)[keep]))
            row["cold"]["nonfinite"] = int((~np.isfinite(np.asarray(sol.x))).sum())
            row["cold"]["stream_s"] = _time_stream(cold_j, cur, a.reps)
            row["cold"]["qps_per_s_stream"] = B / row["cold"]["stream_s"]
            # (b) warm: previous millisecond = cold solution of the perturbed QP
            prev_sol = jax.block_until_ready(cold_j(*old))
            wrho = prev_sol.rho if warm_rho is None else jnp.full_like(prev_sol.rho, warm_rho)
            # the previous solve's equilibration too (used by settings with warm_scaling)
            wargs = cur + (prev_sol.x, prev_sol.z, prev_sol.y, wrho, prev_sol.scale_d, prev_sol.scale_e,
                           prev_sol.scale_c)
            variants = ([("warm", warm_j)] if "xla" in a.warm_backends else []) + \
                [(k, warm_with(v)) for k, v in fused_s.items() if k not in result.get("failed", {})] + \
                [(k, warm_with(v)) for k, v in loop_s.items() if k not in result.get("failed", {})]
            for key, fn in list(variants):
                try:
                    wsol, wfirst, wmed, wts = _time_solve(fn, wargs, a.reps)
                except Exception as e:   # a kernel that fails to compile must not cost the other rows
                    if not (key.startswith("fused") or key in loop_s):
                        raise
                    msg = f"{type(e).__name__}: {str(e)[:400]}"
                    print(f"batch {B}: {key} failed: {msg}", flush=True)
                    result.setdefault("failed", {})[key] = msg
                    variants.remove((key, fn))
                    continue
                row[key] = dict(first_call_s=wfirst, median_s=wmed, times_s=wts, qps_per_s=B / wmed,
                                **_stats(np.asarray(wsol.x)[keep], r_ref.x[keep], np.asarray(wsol.flags)[keep]))
                row[key]["nonfinite"] = int((~np.isfinite(np.asarray(wsol.x))).sum())
                row[key]["stream_s"] = _time_stream(fn, wargs, a.reps)
                row[key]["qps_per_s_stream"] = B / row[key]["stream_s"]
                # the warm start alone (no iterations would give this error): how much the iterations add
                row[key]["start_err_median"] = _stats(np.asarray(prev_sol.x)[keep], r_ref.x[keep],
                                                      np.zeros(len(keep), np.int32))["err_median"]
                # after each row, so a run cut short by a time limit keeps what it timed
                write_json(out / "qp_bench.partial.json", dict(result, partial_row=row))
                print(f"batch {B}: {key} {row[key]['qps_per_s']:.3g} QPs/s per call, "
                      f"{row[key]['qps_per_s_stream']:.3g} streamed, err median "
                      f"{row[key]['err_median']:.1e} (first call {wfirst:.1f} s)", flush=True)
            for key, _ in [("cold", None)] + variants:
                fl = result["floor_cold"] if key == "cold" else result["floor_warm"]
                r = row[key]
                r["loop_bytes_per_s"] = r["qps_per_s"] * fl["loop_bytes"]
                r["loop_flops_per_s"] = r["qps_per_s"] * fl["loop_flops"]
                r["frac_of_bandwidth"] = None if bw is None else r["loop_bytes_per_s"] / bw
                r["bound_qps_per_s"] = None if bw is None else bw / fl["loop_bytes"]
                if key.startswith("fused"):
                    ff = result["floor_fused"]
                    r["fused_ops_per_s"] = r["qps_per_s"] * ff["ops"]
                    r["fused_bytes_per_s"] = r["qps_per_s"] * ff["bytes"]
            result["results"].append(row)
            write_json(out / "qp_bench.json", result)
            print(f"batch {B}: cold {row['cold']['qps_per_s']:.3g} QPs/s (first call {first:.1f} s), "
                  + ", ".join(f"{k} {row[k]['qps_per_s']:.3g} QPs/s (first call {row[k]['first_call_s']:.1f} s)"
                              for k, _ in variants), flush=True)

    _table(result, out)


def _settings_dict(s) -> dict:
    import dataclasses

    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(s).items()}


def _table(result: dict, out: Path) -> None:
    o = result["osqp"]
    fc, fw = result["floor_cold"], result["floor_warm"]
    print()
    print(f"device {result['device']}, jax {result['jax_version']} / jaxlib {result['jaxlib_version']}, "
          f"{result['date']}")
    print(f"QPs: {result['source']} (n={result['n']}, m={result['m']}), {result['source_detail']}")
    print(f"floor: {fc['bytes_per_iter']} B and {fc['flops_per_iter']} FLOP per ADMM iteration per QP "
          f"(S is m x m float32); cold {fc['iters']} it, warm {fw['iters']} it")
    print(f"OSQP C, 1 core, eps 1e-3 cold: {o['qps_per_s_solve']:.0f} QPs/s, median {o['iters_median']:.0f} it, "
          f"err median {o['err_vs_1e9']['err_median']:.1e} p99 {o['err_vs_1e9']['err_p99']:.1e}")
    print()
    print("| batch | setting | QPs/s per call | QPs/s streamed | first call s | err median | err p99 | non-finite | "
          "not conv. | loop GB/s | of bandwidth |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    ff = result.get("floor_fused")
    if ff and result.get("fused_settings"):
        print(f"fused kernel floor: {ff['ops'] / 1e6:.2f} M ops and {ff['bytes'] / 1e3:.1f} kB per QP "
              f"(tiles {ff['N']}x{ff['M']})")
    for r in result["results"]:
        for key in [k for k in r if k in ("cold", "warm") or k.startswith(("fused", "loopk"))]:
            c = r[key]
            frac = "?" if c["frac_of_bandwidth"] is None else f"{100 * c['frac_of_bandwidth']:.0f}%"
            print(f"| {r['batch']} | {key} | {c['qps_per_s']:.3g} | {c.get('qps_per_s_stream', float('nan')):.3g} | "
                  f"{c['first_call_s']:.1f} | "
                  f"{c['err_median']:.1e} | {c['err_p99']:.1e} | {c['nonfinite']} | "
                  f"{c['flag_counts']['not_converged']} | {c['loop_bytes_per_s'] / 1e9:.0f} | {frac} |")
    for r in result["results"]:
        for key in [k for k in r if k.startswith("fused")]:
            c = r[key]
            print(f"{key} @ {r['batch']}: {c['fused_ops_per_s'] / 1e12:.2f} Tops/s and "
                  f"{c['fused_bytes_per_s'] / 1e9:.0f} GB/s by the fused kernel's count")
    print(f"\nwrote {out / 'qp_bench.json'}")


main = cli_main(_main)

if __name__ == "__main__":
    raise SystemExit(main())
