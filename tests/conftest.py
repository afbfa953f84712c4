"""Test-session setup shared by every test module.

Why a compilation cache: most of the suite's time on a 2-core machine is XLA compiling. JAX's
persistent cache is keyed on the lowered program, the jax/jaxlib version and the compile
options, so a hit is the same executable. It is set through environment variables, before jax
is imported, so that the subprocesses the CLI tests start use it too.

What it buys (README "Tests"): a rerun finds the programs compiled (the CLI tests ran 3x faster
with a warm cache).
A clean clone (CI) gains nothing measurable: one program lowered twice in one process gets
different private function names (seen on the env step: `clip_501` against `clip_530`), so
the second lowering misses.

Opt-in: set MJX_LOCO_TEST_JAX_CACHE=1 for .pytest_cache/jax-compile (removed by `make clean`),
or to a folder. Off by default, because full runs from an empty cache were not shown to be faster: about
27 min without it, 24 min 58 s with it plus LLVM opt level 0, 35 min 20 s with it alone, on
one 2-core machine whose speed varied.
"""
from __future__ import annotations

import os
import pathlib

_default = pathlib.Path(__file__).resolve().parent.parent / ".pytest_cache" / "jax-compile"
_cache = os.environ.get("MJX_LOCO_TEST_JAX_CACHE", "")
if _cache == "1":
    _cache = str(_default)
if _cache:
    os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", _cache)
    # cache every program: the default 1 s floor would skip the many small ones that add up
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "-1")


import pytest  # noqa: E402  (after the cache variables: jax must not be imported before them)

# The env shared by tests/test_env.py and tests/test_walk.py: the raw height map observed (what
# test_env checks), the command fixed at the walk test's 0.5 m/s. Both run 8 envs through its
# batched reset and step (LocoEnv.batched_*), so the two programs compile once per session: each
# is about 50 s of a 2-core CPU, the largest single cost of the suite.
SHARED_SPEED = 0.5


@pytest.fixture(scope="session")
def shared_env():
    from mjx_loco.env import EnvConfig, LocoEnv
    return LocoEnv(EnvConfig(terrain_obs="map", vx_range=(SHARED_SPEED, SHARED_SPEED), vy_range=(0.0, 0.0)))


@pytest.fixture(scope="module", autouse=True)
def _free_solver_programs():
    """After each test module, drop the QP solver's compiled programs (admm._solve_jit's cache).
    Why (session 36): each compiled XLA CPU executable keeps its own memory mappings, and the
    solver's programs with Pallas kernels interpreted are large. After tests/test_qp*.py one process
    held 51,836 mappings (1,262 once the caches were cleared), and the kernel's limit here is
    vm.max_map_count = 65,530: two full runs then crashed with a segfault inside XLA's compiler,
    in tests/test_tsid.py. Only the solver's cache is dropped, so the env programs that
    tests/test_env.py and tests/test_walk.py share stay compiled."""
    yield
    import sys
    admm = sys.modules.get("mjx_loco.qp.admm")
    if admm is not None:
        admm._solve_jit.clear_cache()


# Most memory ops (loads and stores) a lowered Triton module may have. Why: Triton's Coalesce pass
# costs about (memory ops) x (connected ops)^2, so straight-line kernels compile in a time that grows
# as the cube of their size (BENCHMARKS.md, "The lanes kernels do not compile": a chain of 100 / 200
# / 400 loads spent 3.2 / 19 / 166 s there; the removed lanes kernels had thousands and did not
# finish in 900 s). The fused kernels have ~20 at the controller's sizes.
TRITON_MEMORY_OPS_MAX = 100


@pytest.fixture
def lower_triton(monkeypatch):
    """`lower_triton(one, shapes)`: lower jax.jit(jax.vmap(one)) for CUDA on this host (no GPU
    needed) and return MLIR's verifier result for each Triton module it makes. This runs Pallas'
    Triton lowering rules, which the interpreter used on the CPU does not. Each module must also
    stay within TRITON_MEMORY_OPS_MAX loads and stores, so that it compiles in seconds."""
    import jax
    import jax.numpy as jnp
    from jax._src.pallas.triton import lowering as triton_lowering

    orig = triton_lowering.lower_jaxpr_to_triton_module
    verified = []

    def lower_and_verify(*a, **k):
        res = orig(*a, **k)
        verified.append(res.module.operation.verify())   # raises MLIRError on an invalid module
        text = str(res.module)
        mem = text.count("tt.load") + text.count("tt.store")
        assert mem <= TRITON_MEMORY_OPS_MAX, (
            f"Triton module has {mem} loads and stores (most allowed: {TRITON_MEMORY_OPS_MAX}); "
            "its compile would take minutes to hours: roll the code into loops (BENCHMARKS.md)")
        return res

    monkeypatch.setattr(triton_lowering, "lower_jaxpr_to_triton_module", lower_and_verify)

    def run(one, shapes):
        args = [jax.ShapeDtypeStruct(s, jnp.float32) for s in shapes]
        text = jax.jit(jax.vmap(one)).trace(*args).lower(lowering_platforms=("cuda",)).as_text()
        assert "triton" in text
        return list(verified)

    return run
