"""Compile the QP's Pallas-Triton kernels for an H100 on this host, with no GPU: Triton's compile
time (and its slowest pass), then ptxas's registers and spills. A CPU check to run before
spending device time on a kernel.

    pip install -e .[kernel-check]         # or `pip install triton` into any env: the wheel
                                           # bundles LLVM and ptxas
    python experiments/triton_offline.py [--kernels fused_loop,scale,chain] [--n 38] [--m 42]
        [--loads 100,200,400] [--timeout 600] [--triton-python PATH] [--out DIR] [--force]
        [--warps 1,2,4] [--matvec symmetric|einsum] [--fused-from OLD_FUSED_PY]
    python experiments/triton_offline.py --first-call ...    # on a GPU host: jax's own compile

Why (session 21): the lanes kernels (qp/lanes.py, sessions 15-20: one QP per GPU thread in
unrolled scalar code) had never run on a GPU; their Triton modules only passed MLIR's verifier
on the CPU. Compiled here, they did not finish in practical time at the controller's size, and
they were removed (BENCHMARKS.md, "The lanes kernels do not compile"; this tool's `lanes` kernels
are at commit 31ea918). The cause is Triton's Coalesce pass: for every load and store it builds
the whole slice of operations connected to it (mlir::getSlice, every member's forward and
backward slices), so its cost grows as (memory ops) × (connected ops)², about the cube of a
straight-line kernel's size (the `chain` kernels show it). XLA's Triton pipeline runs the same
pass. This tool times a kernel's compile before a device call does.

Steps: the kernels are lowered for CUDA in this process (jax's Pallas lowering, as the test
`lower_triton` fixture does); each Triton module is written to DIR/<name>.ttir and compiled by
`--triton-python` (default: this interpreter) in a subprocess with a time limit, for sm_90 with
the kernel's warps (or each of --warps); ptxas -v (Triton's bundled one, sm_90a) then reports
registers and spills, and cuobjdump's SASS gives each loop's instructions, shuffles, barriers and
FMNMX (8 per iteration of the loop kernel). Session 22 found these static counts rank the loop
kernel's measured warp sweep (BENCHMARKS.md): a screen before device time, not a timing.
The jax on the device bundles its own Triton build, so its times can differ; the growth is the
pass's algorithm, not this build's. Results: DIR/triton_offline.json.

Kernels (`--kernels`): `fused_loop` (qp/fused.py's loop kernel at the controller's setting,
n × m from --n, --m: it compiles on the GPU in seconds, so it calibrates this host's times),
`chain` (a straight chain of `--loads` row loads, one QP per thread: the growth alone) and
`matvec` / `rowloop` (a k × k matvec, k² = `--loads`, with the vector in registers: unrolled, or
with the row index dynamic in a loop, so that one row's k loads are emitted once). `factor` and
`factor_loop` are session 13's factor kernel and one-kernel solve (timed slower than XLA's setup,
then removed): only with --fused-from a copy that has them, `git show cf4c826:mjx_loco/qp/fused.py`.
`factor_gemms`: QPSettings.factor_gemms' K0 and Gram kernels (k_call, gram_call) and the scale kernel
with K0 in it (`scalek`, QPSettings.factor_k_in_scale), IEEE and 3xTF32.
`scale` is the scale kernel as the controller runs it; `scale_k` is session 30's K mode of it (the
factor's K0 by an in-kernel dot: it spilled ~10 kB a thread and ran the solve 3.6x slower), only
with --fused-from a copy that has it (docs/bench/h200-s30/K_scale_kernel_K0.patch applied).
`scale_rho` is the scale kernel writing diag(ρ)Ā (scale_call's rho_rows), as the controller's GPU
program runs it, and with QPSettings.eq_rows=14's zero rows (`scale_rho_eq14`); `loop_eq` is the loop
kernel with eq_rows=14 (fused._loop_kernel_eq) at the narrow widths.
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import re
import subprocess
import sys
import time

KERNELS = ("fused_loop", "fused_loop_narrow", "scale", "scale_k", "scale_rho", "chol_top", "chol_top_halves", "factor_gemms",
           "loop_eq", "chain", "matvec", "rowloop", "factor", "factor_loop")
# session 13's factor kernel and one-kernel solve, removed in session 14: only from a copy of
# qp/fused.py that has them (`git show cf4c826:mjx_loco/qp/fused.py`, passed as --fused-from)
_OLD_KERNELS = {"factor": "factor_call", "factor_loop": "factor_loop_call"}

# runs under --triton-python: compile one .ttir and report
_COMPILE = r"""
import json, os, re, subprocess, sys, time
os.environ.setdefault("TRITON_DEFAULT_FP_FUSION", "1")
os.environ["TRITON_ALWAYS_COMPILE"] = "1"
os.environ["MLIR_ENABLE_TIMING"] = "1"
import triton
from triton.backends.compiler import GPUTarget
path, warps = sys.argv[1], int(sys.argv[2])
t = time.time()
k = triton.compile(path, target=GPUTarget("cuda", 90, 32), options=dict(num_warps=warps, num_stages=1))
res = {"triton_s": round(time.time() - t, 2)}
ptx = k.asm["ptx"]
res.update(ptx_lines=ptx.count("\n"), ld_global=ptx.count("ld.global"), fma=ptx.count("fma.rn"),
           wgmma=ptx.count("wgmma.mma_async"))
bindir = os.path.join(os.path.dirname(triton.__file__), "backends", "nvidia", "bin")
ptxas = next((os.path.join(bindir, b) for b in ("ptxas-blackwell", "ptxas") if os.path.exists(os.path.join(bindir, b))), None)
if ptxas:
    open(path + ".ptx", "w").write(ptx)
    t = time.time()
    r = subprocess.run([ptxas, "-v", "--gpu-name", "sm_90a", path + ".ptx", "-o", path + ".cubin"],
                       capture_output=True, text=True)
    res["ptxas_s"] = round(time.time() - t, 2)
    for key, pat in (("registers", r"Used (\d+) registers"), ("spill_stores_B", r"(\d+) bytes spill stores"),
                     ("spill_loads_B", r"(\d+) bytes spill loads"), ("stack_B", r"(\d+) bytes stack frame")):
        m = re.search(pat, r.stderr)
        res[key] = int(m.group(1)) if m else None
    if r.returncode:
        res["ptxas_error"] = r.stderr.strip().splitlines()[-1:]
    cuobjdump = os.path.join(bindir, "cuobjdump")
    if not r.returncode and os.path.exists(cuobjdump):
        # each loop of the SASS (a backward branch): its instructions, shuffles, barriers and
        # FMNMX (8 per ADMM iteration of the loop kernel: the box projection's min and max)
        sass = subprocess.run([cuobjdump, "-sass", path + ".cubin"], capture_output=True, text=True).stdout
        ins = [(int(a, 16), t) for a, t in re.findall(r"/\*([0-9a-f]{4,})\*/\s+(.*?);", sass)]
        op = lambda t: re.split(r"[\s.]", t.split(None, 1)[1] if t.startswith("@") else t)[0]
        loops = []
        for a, t in ins:
            b = re.search(r"BRA.*?0x([0-9a-f]+)", t)
            if b and int(b.group(1), 16) < a:
                body = [op(u) for x, u in ins if int(b.group(1), 16) <= x <= a]
                loops.append({"instructions": len(body), **{k: body.count(k) for k in ("SHFL", "BAR", "FMNMX")}})
        res.update(sass_instructions=len(ins), sass_loops=loops)
print("RESULT " + json.dumps(res))
"""


def _last_error(stderr):
    """The exception line of a child's traceback (not jax's note about filtered frames)."""
    lines = [ln.strip() for ln in stderr.strip().splitlines() if ln.strip()]
    errs = [ln for ln in lines if re.match(r"^[\w.]*(Error|Exception)\b", ln)]
    return (errs or lines or ["no output"])[-1][:300]


def _bad(msg):
    print(f"triton_offline: {msg}", file=sys.stderr)
    sys.exit(2)


def _fused_settings(matvec="symmetric"):
    """The loop kernel as control.tsid.controller_qp_settings runs it on a GPU (2 warps, paired
    matvec; built here without importing mujoco, so that the device check needs jax only)."""
    from mjx_loco.qp import QPSettings
    return QPSettings.warm(50, loop="pallas", pallas_warps=2, matvec=matvec)


def _fused_module(path=None):
    """qp/fused.py, or another version of it from a file (`git show REV:mjx_loco/qp/fused.py`),
    to compare a kernel before and after a change."""
    if path is None:
        from mjx_loco.qp import fused
        return fused
    import importlib.util
    spec = importlib.util.spec_from_file_location("fused_from_file", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _per_thread_call(kernel, rows_in, rows_out):
    """x (rows_in, B) -> (rows_out, B) by `kernel`, 32 lanes (one warp, one QP per thread) per program."""
    import jax
    import jax.numpy as jnp
    from jax.experimental import pallas as pl
    from jax.experimental.pallas import triton as plt

    def call(x):
        return pl.pallas_call(kernel, out_shape=jax.ShapeDtypeStruct((rows_out, x.shape[1]), jnp.float32),
                              grid=(x.shape[1] // 32,), in_specs=[pl.BlockSpec((rows_in, 32), lambda i: (0, i))],
                              out_specs=pl.BlockSpec((rows_out, 32), lambda i: (0, i)),
                              compiler_params=plt.CompilerParams(num_warps=1, num_stages=1))(x)
    return call


def _chain_call(N):
    """A straight chain of N row loads, t = 0.5 t + x[k] (one QP per thread, as the lanes kernels
    load): the smallest kernel whose Triton compile shows the Coalesce pass's growth."""
    def kernel(x_ref, o_ref):
        t = x_ref[0, :]
        for k in range(1, N):
            t = t * 0.5 + x_ref[k, :]
        o_ref[0, :] = t

    return _per_thread_call(kernel, N, 1)


def _matvec_call(N, rolled):
    """t = S w for a k × k S (k = √N), one QP per thread, w loaded once into registers: every row
    unrolled (`rolled` False), or a fori_loop over the rows with a dynamic row index."""
    import jax
    from jax.experimental import pallas as pl

    k = int(round(N ** 0.5))

    def row(x_ref, w, i):
        t = w[0] * x_ref[pl.ds(k + i * k, 1), :][0]
        for j in range(1, k):
            t = t + x_ref[pl.ds(k + i * k + j, 1), :][0] * w[j]
        return t

    def kernel(x_ref, o_ref):
        w = [x_ref[j, :] for j in range(k)]
        if rolled:
            def body(i, c):
                o_ref[pl.ds(i, 1), :] = row(x_ref, w, i)[None]
                return c
            jax.lax.fori_loop(0, k, body, 0)
        else:
            for i in range(k):
                o_ref[i, :] = row(x_ref, w, i)

    return _per_thread_call(kernel, k + k * k, k), k + k * k


def _specs(kernels, n, m, B=256, loads=(), matvec="symmetric", fused_from=None):
    """{name: (fn, argument shapes, num_warps, module names)}: what each kernel choice compiles.
    `module names`: the Triton modules its lowering makes, in order."""
    fused = (_fused_module(fused_from) if {"fused_loop", "fused_loop_narrow", "scale", "scale_k", "scale_rho", "chol_top",
                                           "chol_top_halves", "factor_gemms", "loop_eq", *_OLD_KERNELS} & set(kernels)
             else None)

    vec_n, vec_m = (B, n), (B, m)
    out = {}
    st = _fused_settings(matvec)
    if "fused_loop" in kernels:
        fn = lambda S, Bt, L, q, xc, z, y, rv, lo, hi, sig: fused.loop_call(  # noqa: E731
            S, Bt, L, q, xc, z, y, rv, lo, hi, sig[:, 0], st, interpret=False)
        out["fused_loop"] = (fn, [(B, m, m), (B, n, m), (B, n, n), vec_n, vec_n, vec_m, vec_m, vec_m, vec_m, vec_m,
                                  (B, 1)], st.pallas_warps, ("fused_loop",))
    if "fused_loop_narrow" in kernels:
        # QPSettings.narrow_cols: S, L⁻¹Aᵀ and L⁻¹ only as wide as the next multiple of 4, columns masked
        w4 = lambda k: -(-k // 4) * 4                                                       # noqa: E731
        fn = lambda S, Bt, L, q, xc, z, y, rv, lo, hi, sig: fused.loop_call(  # noqa: E731
            S, Bt, L, q, xc, z, y, rv, lo, hi, sig[:, 0], st, interpret=False, narrow=True)
        out["fused_loop_narrow"] = (fn, [(B, m, w4(m)), (B, n, w4(m)), (B, n, w4(n)), vec_n, vec_n, vec_m, vec_m,
                                         vec_m, vec_m, vec_m, (B, 1)], st.pallas_warps, ("fused_loop_narrow",))
    # the scale kernel as the controller's 1 kHz solve runs it (one Ruiz step from the warm start's
    # scaling, 4 warps); scale_k: session 30's K mode (the factor's K0 made in the kernel), only with
    # --fused-from a copy that has it (docs/bench/h200-s30/K_scale_kernel_K0.patch applied)
    if {"scale", "scale_k"} & set(kernels):
        scale_shapes = [(B, n, n), vec_n, (B, m, n), vec_n, vec_m, (B,)]
        if "scale" in kernels:
            fn = lambda P, q, A, d, e, c: fused.scale_call(P, q, A, (d, e, c), 1, True, interpret=False)[:7]  # noqa: E731
            out["scale"] = (fn, scale_shapes, fused._SCALE_WARPS, ("scale",))
        if "scale_k" in kernels:
            fn = lambda P, q, A, d, e, c, lo, hi, r: fused.scale_call(  # noqa: E731
                P, q, A, (d, e, c), 1, True, interpret=False, k_rows=(lo, hi, r, st))
            out["scale_k"] = (fn, scale_shapes + [vec_m, vec_m, (B,)], fused._SCALE_WARPS, ("scale_k",))
    # the scale kernel as the controller's GPU program runs it since session 33 (it also writes diag(ρ)Ā,
    # scale_call's rho_rows), and with QPSettings.eq_rows=14's ρ = 0 on the first 14 rows (session 38)
    if "scale_rho" in kernels:
        for k_eq, sfx in ((0, ""), (14, "_eq14")):
            fn = lambda P, q, A, d, e, c, lo, hi, r, k_eq=k_eq: fused.scale_call(  # noqa: E731
                P, q, A, (d, e, c), 1, True, interpret=False,
                rho_rows=(lo, hi, r, 1e3, 1e-6, 1e20, 1e-4) + ((k_eq,) if k_eq else ()))
            out["scale_rho" + sfx] = (fn, [(B, n, n), vec_n, (B, m, n), vec_n, vec_m, (B,), vec_m, vec_m, (B,)],
                                      fused._SCALE_WARPS, ("scale_rho" + sfx,))
    # QPSettings.eq_rows (session 38): the loop kernel with the first 14 rows kept exactly
    # (fused._loop_kernel_eq), at the controller's narrow widths
    if "loop_eq" in kernels:
        k_eq, w4 = 14, (lambda k: -(-k // 4) * 4)
        fn = lambda S, Bt, L, q, xc, z, y, rv, lo, hi, sig, b, A: fused.loop_call(  # noqa: E731
            S, Bt, L, q, xc, z, y, rv, lo, hi, sig[:, 0], st, interpret=False, narrow=True, eq=(k_eq, b, A))
        vec_i = (B, m - k_eq)
        out["loop_eq"] = (fn, [(B, m, w4(m)), (B, n, w4(m)), (B, n, w4(n)), vec_n, vec_n, vec_i, vec_i, vec_i, vec_i,
                               vec_i, (B, 1), (B, k_eq), (B, m, n)], st.pallas_warps, ("loop_eq",))
    # the top level of the blocked Cholesky-inverse (admm._factor with QPSettings.factor_top="pallas"):
    # kernel A (L21 and the Schur complement), kernel B (X21, the check, the fallback, L⁻¹ and its
    # copy padded to the loop kernel's tile)
    if "chol_top" in kernels:
        h, N = n // 2, fused.padded_sizes(n, m)[0]
        out["chol_top_a"] = (lambda K, X: fused.chol_top_schur(K, X, interpret=False),  # noqa: E731
                             [(B, n, n), (B, h, h)], fused._SCALE_WARPS, ("chol_top_a",))
        out["chol_top_b"] = (lambda X11, L21, X22, d: fused.chol_top_assemble(X11, L21, X22, d, cols=N,  # noqa: E731
                                                                                interpret=False),
                             [(B, h, h), (B, n - h, h), (B, n - h, n - h), vec_n], fused._SCALE_WARPS, ("chol_top_b",))
    # QPSettings.factor_halves: kernel A making X11 itself, kernel B making X22 from the Schur complement
    if "chol_top_halves" in kernels:
        h, N = n // 2, fused.padded_sizes(n, m)[0]
        for p, sfx in (("ieee", ""), ("x3", "_x3")):
            out["chol_top_a_halves" + sfx] = (
                lambda K, s, p=p: fused.chol_top_schur(K, None, interpret=False, sig=s, precision=p),
                [(B, n, n), (B,)], fused._SCALE_WARPS, ("chol_top_a_halves" + sfx,))
            out["chol_top_b_halves" + sfx] = (
                lambda X11, L21, S, d, s, p=p: fused.chol_top_assemble(X11, L21, S, d, cols=N, interpret=False,
                                                                      sig=s, precision=p),
                [(B, h, h), (B, n - h, h), (B, n - h, n - h), vec_n, (B,)], fused._SCALE_WARPS,
                ("chol_top_b_halves" + sfx,))
    # QPSettings.factor_gemms' kernels (session 34): K0 with the guard (k_call) and L⁻¹Āᵀ with S
    # (gram_call), on Ā padded to the loop kernel's tile height and the padded L⁻¹, each precision
    if "factor_gemms" in kernels:
        N, M = fused.padded_sizes(n, m)
        for prec in fused.GEMM_PRECISIONS:
            out[f"k_{prec}"] = (lambda P, A, r, prec=prec: fused.k_call(P, A, r, 1e-6, 1e6, precision=prec,  # noqa: E731
                                                                         interpret=False),
                                [(B, n, n), (B, M, n), (B, M)], fused._K_WARPS[prec], (f"k_{prec}",))
            out[f"gram_{prec}"] = (lambda L, A, prec=prec: fused.gram_call(L, A, precision=prec,  # noqa: E731
                                                                            interpret=False),
                                   [(B, n, N), (B, M, n)], fused._GRAM_WARPS[prec], (f"gram_{prec}",))
            # the controller's Gram kernel since session 36: Ā at its m rows, narrow columns
            w4 = lambda k: -(-k // 4) * 4                                                   # noqa: E731
            out[f"gramc_{prec}"] = (lambda L, A, prec=prec: fused.gram_call(L, A, precision=prec,  # noqa: E731
                                                                             interpret=False, cols=w4(m)),
                                    [(B, n, w4(n)), (B, m, n)], fused._GRAM_WARPS[prec], (f"gramc_{prec}",))
            # the scale kernel with K0 made in it (QPSettings.factor_k_in_scale: scale_call's k_out)
            fn = lambda P, q, A, d, e, c, lo, hi, r, prec=prec: fused.scale_call(  # noqa: E731
                P, q, A, (d, e, c), 1, True, interpret=False, pad_rows=True,
                rho_rows=(lo, hi, r, 1e3, 1e-6, 1e20, 1e-4), k_out=(prec, 1e-6, 1e6))
            out[f"scalek_{prec}"] = (fn, [(B, n, n), vec_n, (B, m, n), vec_n, vec_m, (B,), vec_m, vec_m, (B,)],
                                     fused._SCALE_K_WARPS[prec], (f"scalek_{prec}",))
    # the controller's σ and max_cond, as admm passed them; the kernels' tiles are 16 wide, so
    # their own padding to 16⌈n/16⌉ × 16⌈m/16⌉ happens inside the call
    if _OLD_KERNELS.keys() & set(kernels):
        import jax.numpy as jnp
        from mjx_loco.qp import admm
        sig, mc = st.sigma, admm._max_cond(st, jnp.float32)
    if "factor" in kernels:
        fn = lambda P, q, xc, A, rv: fused.factor_call(P, q, xc, A, rv, sig, mc, st, interpret=False)  # noqa: E731
        out["factor"] = (fn, [(B, n, n), vec_n, vec_n, (B, m, n), vec_m], st.pallas_warps, ("factor",))
    if "factor_loop" in kernels:
        fn = lambda P, q, xc, A, rv, lo, hi, z, y: fused.factor_loop_call(  # noqa: E731
            P, q, xc, A, rv, lo, hi, z, y, sig, mc, st, interpret=False)
        out["factor_loop"] = (fn, [(B, n, n), vec_n, vec_n, (B, m, n)] + [vec_m] * 5, st.pallas_warps,
                              ("factor_loop",))
    if "chain" in kernels:
        for N in loads:
            out[f"chain_{N}"] = (_chain_call(N), [(N, B)], 1, (f"chain_{N}",))
    for name in ("matvec", "rowloop"):
        if name in kernels:
            for N in loads:
                fn, rows = _matvec_call(N, name == "rowloop")
                out[f"{name}_{N}"] = (fn, [(rows, B)], 1, (f"{name}_{N}",))
    return out


def _lower(specs):
    """{module name: (module text, num_warps)}, lowered for CUDA on this host (no GPU needed)."""
    import jax
    import jax.numpy as jnp
    from jax._src.pallas.triton import lowering as tl

    mods = []
    orig = tl.lower_jaxpr_to_triton_module

    def capture(*a, **k):
        res = orig(*a, **k)
        mods.append(str(res.module))
        return res

    tl.lower_jaxpr_to_triton_module = capture
    out = {}
    try:
        for fn, shapes, warps, names in specs.values():
            del mods[:]
            args = [jax.ShapeDtypeStruct(s, jnp.float32) for s in shapes]
            jax.jit(fn).trace(*args).lower(lowering_platforms=("cuda",))
            for name, text in zip(names, mods):
                out.setdefault(name, (text, warps))
    finally:
        tl.lower_jaxpr_to_triton_module = orig
    return out


def _first_call_one(spec_args):
    """--first-call's child: jax's own compile of one kernel choice on this host's GPU."""
    import jax
    import jax.numpy as jnp
    name, n, m = spec_args[0], int(spec_args[1]), int(spec_args[2])
    kernel = name.split("_")[0] if name.startswith(("chain_", "matvec_", "rowloop_")) else name
    loads = (int(name.split("_")[1]),) if kernel in ("chain", "matvec", "rowloop") else ()
    fn, shapes, _, _ = _specs([kernel], n, m, B=16384, loads=loads)[name]
    args = [jax.ShapeDtypeStruct(s, jnp.float32) for s in shapes]
    t = time.time()
    lowered = jax.jit(fn).lower(*args)
    t_lower = time.time() - t
    lowered.compile()
    print("RESULT " + json.dumps({"lower_s": round(t_lower, 2), "compile_s": round(time.time() - t - t_lower, 2),
                                  "device": str(jax.devices()[0].device_kind), "jax": jax.__version__}))


def _first_call(specs, n, m, timeout):
    """Each kernel choice compiled by jax on this host's GPU, in a child process with a limit."""
    rows = {}
    for name in specs:
        t = time.time()
        try:
            r = subprocess.run([sys.executable, __file__, "--_first-call-one", name, str(n), str(m)],
                               capture_output=True, text=True, timeout=timeout)
            found = [line for line in r.stdout.splitlines() if line.startswith("RESULT ")]
            row = json.loads(found[-1][7:]) if found else \
                {"error": _last_error(r.stderr)}
        except subprocess.TimeoutExpired:
            row = {"error": f"jax's compile did not finish in {timeout} s"}
        row["wall_s"] = round(time.time() - t, 1)
        rows[name] = row
        print(f"{name}: {json.dumps(row)}", flush=True)
    return rows


def _offline(specs, out, timeout, triton_python, warps_list=()):
    """Each module compiled at its own warps, or at each of `warps_list` (rows <name>_w<k>)."""
    t = time.time()
    mods = _lower(specs)
    print(f"lowered {len(mods)} module(s) in {time.time() - t:.1f} s", flush=True)
    rows = {}
    jobs = [(f"{name}_w{w}" if warps_list else name, text, w)
            for name, (text, warps) in mods.items() for w in (warps_list or (warps,))]
    for name, text, warps in jobs:
        path = out / f"{name}.ttir"
        path.write_text(text)
        row = {"mlir_lines": text.count("\n"), "scf_for": text.count("scf.for"), "num_warps": warps}
        t = time.time()
        try:
            r = subprocess.run([triton_python, "-c", _COMPILE, str(path), str(warps)], capture_output=True,
                               text=True, timeout=timeout)
            found = [line for line in r.stdout.splitlines() if line.startswith("RESULT ")]
            if found:
                row.update(json.loads(found[-1][7:]))
            else:
                row["error"] = _last_error(r.stderr)
            # MLIR_ENABLE_TIMING prints the pass table on stderr: keep the slowest pass
            passes = re.findall(r"^\s+([0-9.]+) \(\s*[0-9.]+%\)\s+(\w+)\s*$", r.stderr, re.M)
            if passes:
                s, p = max(((float(s), p) for s, p in passes if p not in ("Total", "Rest")), default=(0.0, ""))
                row["slowest_pass"], row["slowest_pass_s"] = p, round(s, 2)
        except subprocess.TimeoutExpired:
            row["error"] = f"Triton compile did not finish in {timeout} s"
        row["wall_s"] = round(time.time() - t, 1)
        rows[name] = row
        print(f"{name}: {json.dumps(row)}", flush=True)
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--kernels", default="fused_loop,chain", help=f"comma-separated, of {', '.join(KERNELS)}")
    ap.add_argument("--n", type=int, default=38, help="QP variables (the controller's closed chain: 38)")
    ap.add_argument("--m", type=int, default=42, help="QP rows (the controller's closed chain: 42)")
    ap.add_argument("--loads", default="100,200,400",
                    help="row loads of each chain kernel (matvec, rowloop: k² of a k × k matvec)")
    ap.add_argument("--timeout", type=int, default=600, help="seconds per kernel's Triton compile")
    ap.add_argument("--triton-python", default=sys.executable, help="a Python that can import triton")
    ap.add_argument("--warps", default="", help="comma-separated Triton warps to compile each module at "
                    "(default: the kernel's own; offline only)")
    ap.add_argument("--matvec", default="symmetric", choices=("symmetric", "einsum"),
                    help="fused_loop's QPSettings.matvec (default: the controller's, symmetric)")
    ap.add_argument("--fused-from", default=None,
                    help="fused_loop (and factor, factor_loop) from this copy of qp/fused.py, e.g. "
                         "`git show REV:mjx_loco/qp/fused.py`")
    ap.add_argument("--first-call", action="store_true",
                    help="on a GPU host: time jax's own compile of each kernel instead (no pip triton)")
    ap.add_argument("--out", default="runs/triton_offline", help="directory for the modules and the JSON")
    ap.add_argument("--force", action="store_true", help="overwrite the results already in --out")
    a = ap.parse_args(argv)
    kernels = [k for k in a.kernels.split(",") if k]
    for k in kernels:
        if k not in KERNELS:
            _bad(f"--kernels has '{k}'; allowed: {', '.join(KERNELS)}")
    try:
        loads = [int(k) for k in a.loads.split(",") if k]
    except ValueError:
        _bad(f"--loads={a.loads!r}; must be comma-separated ints >= 2")
    if {"chain", "matvec", "rowloop"} & set(kernels) and (not loads or min(loads) < 2):
        _bad(f"--loads={a.loads!r}; must be comma-separated ints >= 2")
    if a.n < 1 or a.m < 1:
        _bad(f"--n {a.n} --m {a.m}; both must be >= 1")
    if a.timeout < 1:
        _bad(f"--timeout {a.timeout}; must be >= 1")
    try:
        warps_list = tuple(int(w) for w in a.warps.split(",") if w)
    except ValueError:
        warps_list = (0,)
    if any(w < 1 or w & (w - 1) for w in warps_list):
        _bad(f"--warps={a.warps!r}; must be comma-separated powers of 2")
    if a.fused_from is not None and not pathlib.Path(a.fused_from).is_file():
        _bad(f"--fused-from {a.fused_from}: no such file")
    for k in _OLD_KERNELS.keys() & set(kernels):
        if a.fused_from is None or f"def {_OLD_KERNELS[k]}(" not in pathlib.Path(a.fused_from).read_text():
            _bad(f"--kernels {k} needs --fused-from a qp/fused.py with {_OLD_KERNELS[k]} "
                 "(`git show cf4c826:mjx_loco/qp/fused.py`)")
    if "scale_k" in kernels and (a.fused_from is None or "k_rows=None" not in pathlib.Path(a.fused_from).read_text()):
        _bad("--kernels scale_k needs --fused-from a qp/fused.py whose scale_call takes k_rows "
             "(docs/bench/h200-s30/K_scale_kernel_K0.patch applied)")
    # --first-call's child compiles the tree's kernel at its settings' warps and matvec, so these
    # options would be silently ignored there: refuse them rather than report the wrong kernel.
    offline_only = [f for f, on in (("--warps", bool(warps_list)), ("--matvec", a.matvec != "symmetric"),
                                    ("--fused-from", a.fused_from is not None)) if on]
    if a.first_call and offline_only:
        _bad(f"--first-call with {', '.join(offline_only)}; those are offline only (drop them or --first-call)")
    out = pathlib.Path(a.out)
    if (out / "triton_offline.json").exists() and not a.force:
        _bad(f"--out {out} already has triton_offline.json; pass --force to overwrite it, or another --out")
    specs = _specs(kernels, a.n, a.m, loads=loads, matvec=a.matvec, fused_from=a.fused_from)
    if a.first_call:
        rows = _first_call(specs, a.n, a.m, a.timeout)
        res = {"mode": "first-call (jax's compile on this host's GPU, 16384 QPs)"}
    else:
        r = subprocess.run([a.triton_python, "-c", "import triton; print(triton.__version__)"], capture_output=True,
                           text=True)
        if r.returncode:
            _bad(f"--triton-python {a.triton_python} cannot import triton; `pip install triton` into it")
        out.mkdir(parents=True, exist_ok=True)
        rows = _offline(specs, out, a.timeout, a.triton_python, warps_list)
        res = {"mode": "offline (pip triton, no GPU)", "triton": r.stdout.strip(), "target": "cuda sm_90 (ptxas sm_90a)"}
    res.update(n=a.n, m=a.m, date=time.strftime("%Y-%m-%d"), host_cpus=os.cpu_count(), rows=rows)
    out.mkdir(parents=True, exist_ok=True)
    (out / "triton_offline.json").write_text(json.dumps(res, indent=1))
    print(f"wrote {out / 'triton_offline.json'}")


if __name__ == "__main__":
    if sys.argv[1:2] == ["--_first-call-one"]:
        sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
        _first_call_one(sys.argv[2:])
    else:
        main()
