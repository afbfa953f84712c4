"""Why bench.qp's warm rows run slower than setup_breakdown's stage sums (a GPU probe).

    python experiments/warm_gap.py [--batch 16384] [--n 38] [--m 42] [--reps 5] [--out FILE]

Session 27 (H100) timed the controller's warm solve in bench.qp at 6.25 ms per 16384 QPs with
session 10's loop kernel, where session 10 had timed the same program at 4.88 ms; the stages
alone (the setup at 1 iteration, the loop kernel) matched session 10. The guess written then was
host-side cost per call. This probe times the same warm solve, on setup_breakdown's random QPs
of the controller's size, four ways:

- `bench`: `qp.solve(...)` called as bench.qp calls it (no outer jit, the whole QPSolution back),
  one call at a time with block_until_ready;
- `jit_full`: the same inside one jax.jit;
- `jit_x`: a jax.jit that returns only x, as setup_breakdown times its rows (XLA then drops the
  residuals and flags);
- `bench_pipelined`: `bench` called `--reps` times back to back and blocked once at the end, so
  host time per call hides behind the device's if the device is the slower.

each with the loop kernel (the controller's GPU setting) and with XLA's loop. Then it traces
three `jit_full` calls and three `jit_x` calls with jax.profiler and reads the trace back
(jax.profiler.ProfileData; the `jit_full` program, whose optimised HLO `--hlo` writes, so the
kernel names can be looked up): device kernel time per call, kernels per call, and the 25 kernels
that take the most time, so the setup's hot kernels are named too.
"""
from __future__ import annotations

import argparse
import dataclasses
import glob
import json
import os
import re
import sys
import tempfile
import time
from collections import defaultdict

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from experiments.setup_breakdown import random_qps  # noqa: E402
from mjx_loco.bench.qp import _time_solve, _time_stream  # noqa: E402
from mjx_loco.qp import QPWarmStart, admm, solve  # noqa: E402


def controller_settings(loop: str, passes: str | None = None, variant: str | None = None):
    """The controller's per-ms settings (control.tsid.controller_qp_settings) with `loop` and, if
    given, `passes` = "S:R" (QPSettings.scale S, QPSettings.residuals R) or "S" (both S), and
    `variant` = "field=value+field=value" (QPSettings string fields, e.g. factor_gemms=pallas)."""
    from mjx_loco.control.tsid import controller_qp_settings
    s = controller_qp_settings()
    kw = {}
    if passes is not None:
        sc, _, rs = passes.partition(":")
        kw = dict(scale=sc, residuals=rs or sc)
    kw.update(parse_variant(variant))
    return dataclasses.replace(s, loop=loop, **kw).validate()


def parse_variant(variant: str | None) -> dict:
    """--variants' "field=value+field=value" as QPSettings keywords (string fields, bool ones as
    true / false, int ones as integers, optional ones whose default is None as an integer or none)."""
    if not variant:
        return {}
    default = admm.QPSettings()
    kw = {}
    for item in variant.split("+"):
        k, eq, v = item.partition("=")
        cur = getattr(default, k, None) if eq else None
        if isinstance(cur, bool) and v in ("true", "false"):
            kw[k] = v == "true"
        elif isinstance(cur, str):
            kw[k] = v
        elif isinstance(cur, int) and not isinstance(cur, bool) and v.lstrip("-").isdigit():
            kw[k] = int(v)
        elif cur is None and eq and hasattr(default, k) and (v.isdigit() or v == "none"):
            kw[k] = None if v == "none" else int(v)          # an Optional[int] field (gram_warps)
        else:
            raise SystemExit(f"--variants: {item!r} is not field=value with a string field of QPSettings, a "
                             f"bool one = true|false or an int one = an integer (e.g. factor_gemms=pallas, "
                             f"factor_k_in_scale=true, pallas_warps=4)")
    return kw


def trace_summary(fn, args, calls, top=80):
    """Device kernels of `calls` calls of fn, read back from a jax.profiler trace."""
    jax.block_until_ready(fn(*args))
    d = tempfile.mkdtemp(prefix="warm_gap_trace_")
    t0 = time.perf_counter()
    with jax.profiler.trace(d):
        for _ in range(calls):
            jax.block_until_ready(fn(*args))
    wall = (time.perf_counter() - t0) / calls
    files = glob.glob(os.path.join(d, "**", "*.xplane.pb"), recursive=True)
    if not files:
        return {"error": f"no .xplane.pb under {d}", "wall_s_per_call": wall}
    from jax.profiler import ProfileData
    pd = ProfileData.from_file(sorted(files)[-1])
    by_name = defaultdict(lambda: [0, 0])
    lines = {}
    n_kern, t_kern, first, last = 0, 0, None, None
    gpu = [pl for pl in pd.planes if pl.name.startswith("/device:GPU")]
    streams = [ln for pl in gpu for ln in pl.lines if ln.name.startswith("Stream")]
    for pl in gpu:
        for ln in pl.lines:
            evs = list(ln.events)
            per = defaultdict(lambda: [0, 0])
            for ev in evs:
                per[ev.name][0] += 1
                per[ev.name][1] += ev.duration_ns
            lines[f"{pl.name} | {ln.name}"] = {
                "events_per_call": len(evs) / calls, "s_per_call": sum(t for _, t in per.values()) * 1e-9 / calls,
                "top": [{"name": k[:120], "count_per_call": c / calls, "s_per_call": t * 1e-9 / calls}
                        for k, (c, t) in sorted(per.items(), key=lambda kv: -kv[1][1])[:15]]}
            if streams and not ln.name.startswith("Stream"):
                continue      # kernels are on the stream lines; "XLA Ops" etc. overlap them
            for ev in evs:
                by_name[ev.name][0] += 1
                by_name[ev.name][1] += ev.duration_ns
                n_kern += 1
                t_kern += ev.duration_ns
                first = ev.start_ns if first is None else min(first, ev.start_ns)
                last = ev.end_ns if last is None else max(last, ev.end_ns)
    hot = sorted(by_name.items(), key=lambda kv: -kv[1][1])[:top]
    return {
        "calls": calls, "wall_s_per_call": wall,
        "kernels_per_call": n_kern / calls, "kernel_s_per_call": t_kern * 1e-9 / calls,
        "device_span_s_per_call": None if first is None else (last - first) * 1e-9 / calls,
        "kernel_lines": "Stream*" if streams else "all", "device_lines": lines,
        "top_kernels": [{"name": k[:160], "count_per_call": c / calls, "s_per_call": t * 1e-9 / calls}
                        for k, (c, t) in hot],
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--batch", type=int, default=16384)
    ap.add_argument("--n", type=int, default=38)
    ap.add_argument("--m", type=int, default=42)
    ap.add_argument("--eq", type=int, default=None,
                    help="leading equality rows of the random QPs (default m // 6; the controller's "
                         "closed-chain single-stance QPs have 14 of 42, for QPSettings.eq_rows)")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--loops", default="pallas,xla", help="comma-separated QPSettings.loop values")
    ap.add_argument("--ways", default="bench,jit_full,jit_x,stream",
                    help="comma-separated: which timings (stream is bench's calls back to back); fewer ways, "
                         "fewer compiles, for A/B calls")
    ap.add_argument("--passes", default=None,
                    help="comma-separated S:R pairs, QPSettings.scale S and .residuals R (or S alone for both; "
                         "default: the controller's); rows are then named loop/S:R")
    ap.add_argument("--variants", default=None,
                    help="comma-separated variants of the controller's settings, each field=value[+field=value] "
                         "(e.g. factor_gemms=xla,factor_gemms=pallas_x3); rows are then named loop/variant")
    ap.add_argument("--alternate", type=int, default=0,
                    help="then K rounds of streamed timings that take the rows in turn (one compile per "
                         "row: an A/B inside one process)")
    ap.add_argument("--no-trace", action="store_true")
    ap.add_argument("--hlo", default=None, help="folder: write the optimised HLO of each loop's jit_full "
                                                "program there (its fusion names are the trace's kernel names)")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    for k in ("batch", "n", "m", "reps"):
        if getattr(a, k) < 1:
            raise SystemExit(f"--{k} {getattr(a, k)} must be >= 1")
    ways = [w.strip() for w in a.ways.split(",") if w.strip()]
    for w in ways:
        if w not in ("bench", "jit_full", "jit_x", "stream"):
            raise SystemExit(f"--ways: {w!r} is not one of bench, jit_full, jit_x, stream")
    if not a.no_trace and not {"jit_full", "jit_x"} <= set(ways):
        raise SystemExit("--ways: the trace needs jit_full and jit_x (or pass --no-trace)")
    loops = [s.strip() for s in a.loops.split(",") if s.strip()]
    for lp in loops:
        if lp not in admm.LOOPS:
            raise SystemExit(f"--loops: {lp!r} is not one of {', '.join(admm.LOOPS)}")
    passes = None if a.passes is None else [s.strip() for s in a.passes.split(",") if s.strip()]
    for ps in passes or []:
        for v in ps.split(":"):
            if v not in admm.SCALES or ps.count(":") > 1:
                raise SystemExit(f"--passes: {ps!r} is not S or S:R with S, R in {', '.join(admm.SCALES)}")
    variants = None if a.variants is None else [v.strip() for v in a.variants.split(",") if v.strip()]
    for v in variants or []:
        try:
            controller_settings("xla", None, v)
        except admm.UsageError as e:
            raise SystemExit(f"--variants: {v!r}: {e}") from None
    if a.alternate < 0:
        raise SystemExit(f"--alternate {a.alternate} must be >= 0")
    configs = [(lp, ps, v) for lp in loops for ps in (passes or [None]) for v in (variants or [None])]
    B = a.batch
    if a.eq is not None and not 0 <= a.eq <= min(a.n, a.m):
        raise SystemExit(f"--eq {a.eq} must be in [0, min(n, m)] = [0, {min(a.n, a.m)}]")
    P, q, A, lo, hi = random_qps(B, a.n, a.m, n_eq=a.eq)
    prev = jax.block_until_ready(solve(P, q, A, lo, hi, admm.QPSettings.warm(50)))
    wargs = (P, q, A, lo, hi, prev.x, prev.z, prev.y, jnp.full_like(prev.rho, 0.01), prev.scale_d,
             prev.scale_e, prev.scale_c)
    out = {"device": jax.devices()[0].device_kind, "jax": jax.__version__, "batch": B, "n": a.n, "m": a.m, "eq": a.eq,
           "reps": a.reps, "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "rows": {}}

    def save():
        if a.out:
            with open(a.out, "w") as f:
                json.dump(out, f, indent=1)

    streams = {}
    for lp, ps, v in configs:
        s = controller_settings(lp, ps, v)
        key = lp if ps is None else f"{lp}/{s.scale}:{s.residuals}"
        key = key if v is None else f"{key}/{v}"

        def bench_fn(P, q, A, l, u, wx, wz, wy, wrho, wd, we, wc, s=s):   # bench.qp's warm_with
            return solve(P, q, A, l, u, s, warm=QPWarmStart(x=wx, z=wz, y=wy, rho=wrho, scale_d=wd,
                                                              scale_e=we, scale_c=wc))
        fns = {"bench": bench_fn, "jit_full": jax.jit(bench_fn), "jit_x": jax.jit(lambda *w: bench_fn(*w).x)}
        row = {}
        for name, fn in fns.items():
            if name not in ways:
                continue
            _, first, med, ts = _time_solve(fn, wargs, a.reps)
            row[name] = {"median_s": med, "times_s": ts, "ns_per_qp": med / B * 1e9, "first_call_s": first}
            print(f"{key:12s} {name:16s} {med * 1e3:8.3f} ms  {med / B * 1e9:7.1f} ns/QP", flush=True)
        if "stream" in ways:
            t = _time_stream(bench_fn, wargs, a.reps)
            row["bench_pipelined"] = {"s_per_call": t, "ns_per_qp": t / B * 1e9}
            print(f"{key:12s} {'bench_pipelined':16s} {t * 1e3:8.3f} ms  {t / B * 1e9:7.1f} ns/QP", flush=True)
        streams[key] = bench_fn
        out["rows"][key] = row
        save()
        if a.hlo and "jit_full" in ways:
            os.makedirs(a.hlo, exist_ok=True)
            with open(os.path.join(a.hlo, f"jit_full_{re.sub(r'[^A-Za-z0-9._-]', '_', key)}.hlo.txt"), "w") as f:
                f.write(fns["jit_full"].lower(*wargs).compile().as_text())
        if not a.no_trace:
            for name in ("jit_full", "jit_x"):
                tr = trace_summary(fns[name], wargs, 3)
                row[f"trace_{name}"] = tr
                if "error" in tr:
                    print(f"{key} trace {name}: {tr['error']}", flush=True)
                else:
                    print(f"{key:12s} trace {name:10s} wall {tr['wall_s_per_call'] * 1e3:.3f} ms, kernels "
                          f"{tr['kernel_s_per_call'] * 1e3:.3f} ms in {tr['kernels_per_call']:.0f} launches, span "
                          f"{(tr['device_span_s_per_call'] or 0) * 1e3:.3f} ms", flush=True)
                    for k in tr["top_kernels"][:40]:
                        print(f"    {k['s_per_call'] * 1e6:8.1f} us  x{k['count_per_call']:.0f}  {k['name'][:90]}",
                              flush=True)
                save()
    if a.alternate:
        # A/B: the rows' streamed timings in turn, so a drift of the card's clock or of the host
        # lands on every row alike (the compiled programs are cached from the timings above)
        alt = out["alternate"] = {k: [] for k in streams}
        for r in range(a.alternate):
            for k, fn in streams.items():
                t = _time_stream(fn, wargs, a.reps)
                alt[k].append(t)
                print(f"alternate {r}: {k:12s} {t * 1e3:8.3f} ms", flush=True)
            save()
    save()
    if a.out:
        print("wrote", a.out)


if __name__ == "__main__":
    main()
