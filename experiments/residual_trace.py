"""Where the closed-loop QP residual comes from: per row group, and tick vs. other milliseconds.

    python -m experiments.residual_trace [--envs 8] [--steps 100] [--family flat] [--qp-iters 50]
                                         [--qp-tick-iters 150|0] [--open-chain] [--out trace.json]

The heuristic planner walks `--envs` envs (command 0.5 m/s) for `--steps` policy steps, as in the
walk demo. Every physics step's QP is traced: the solver's primal residual |Ax - z| (QP units, see
tsid.TSIDConfig.force_scale) split by the row groups of tsid.build_qp (floating-base dynamics,
hard contact rows if any, loop closure, friction pyramid, normal-force bounds, torque limits), and
split into the first millisecond after each policy tick (where the new action moves the swing and
velocity references), the first after a touchdown, and the others. Statistics are over the policy steps of envs still alive;
"mean" is a policy step's mean over its milliseconds (the env metric qp/prim_res), "max" its max.

The tick millisecond is recognised by the controller being called with the tick settings
(EnvConfig.qp_tick); with --qp-tick-iters 0 the tick solve is given the per-ms settings, so the
solves are those of an env without a separate tick setting. A touchdown millisecond is the first
after a stance switch (one that is not also a tick ms).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from mjx_loco import env as E
from mjx_loco import terrain as T
from mjx_loco.common import check
from mjx_loco.control import tsid as tsid_lib
from mjx_loco.planner import HeuristicPlanner, PlannerConfig


def row_groups(ctrl: E.TSIDController) -> list[tuple[str, int]]:
    """(name, rows) in tsid.build_qp's row order."""
    info, tm, cfg = ctrl.tm.info, ctrl.tm, ctrl.tcfg
    P = tm.force_points(cfg)
    groups = [("dynamics", len(info.unactuated_dofs))]
    if cfg.contact_mode == "hard":
        groups.append(("contact", 6 if cfg.single_stance else 12))
    groups += [("loop", tm.n_lambda), ("friction", 4 * P), ("normal", P if cfg.normal_rows else 0),
               ("torque", len(info.actuator_dofs))]
    assert sum(g[1] for g in groups) == tm.rows(cfg), (groups, tm.rows(cfg))
    return groups


PARTS = ("tick", "touchdown", "rest")


class TracingController(E.TSIDController):
    """TSIDController whose metrics also hold the per-group residuals of each millisecond, by
    part: "tick" (first ms after a policy tick), "touchdown" (first ms after a stance switch,
    unless it is a tick ms) and "rest". The controller state carries the stance of the last call
    to see the switch.

    The env averages metrics over a policy step's ms (names ending in _max: maxes them), so
    trace/<group>_<part> = (sum of that part's residuals) / n and trace/n_<part> = (its ms) / n;
    their ratio summed over policy steps is the part's per-ms mean."""

    def __init__(self, cfg: E.EnvConfig, m, info):
        super().__init__(cfg, m, info)
        self.groups = row_groups(self)

    def _names(self):
        return [name for name, rows in self.groups if rows] + ["all"]

    def metrics0(self) -> dict:
        z = jnp.zeros(())
        out = dict(super().metrics0())
        for part in PARTS:
            out[f"trace/n_{part}"] = z
            for g in self._names():
                out[f"trace/{g}_{part}"] = z
                out[f"trace/{g}_{part}_max"] = z
        return out

    def init(self, mx, d, refs=None):
        return super().init(mx, d, refs), jnp.asarray(refs.stance)

    def __call__(self, mx, d, refs, cstate, settings=None):
        warm, stance_prev = cstate
        tau, sol, m = super().__call__(mx, d, refs, warm, settings)
        m = dict(m)
        qp, _ = tsid_lib.build_qp(self.tm, self.tcfg, mx, d, self.refs(refs), jax.nn.one_hot(refs.stance, 2))
        r = jnp.abs(qp.A @ sol.x - sol.z)
        vals, o = {}, 0
        for name, rows in self.groups:
            if rows:
                vals[name] = jnp.max(r[o:o + rows])
            o += rows
        vals["all"] = m["qp/prim_res"]
        # the env passes its tick settings as E.TickSolve (first = the policy tick's ms)
        tick = settings.first if isinstance(settings, E.TickSolve) else jnp.asarray(settings is not None)
        td = (refs.stance != stance_prev) & ~tick
        part = {"tick": tick, "touchdown": td, "rest": ~tick & ~td}
        for p, sel in part.items():
            f = sel.astype(jnp.float32)
            m[f"trace/n_{p}"] = f
            for g, v in vals.items():
                m[f"trace/{g}_{p}"] = f * v
                m[f"trace/{g}_{p}_max"] = f * v
        return tau, (sol, jnp.asarray(refs.stance)), m


def run_trace(envs: int, steps: int, family: str, env_cfg: E.EnvConfig, seed: int = 0, log=print) -> dict:
    check(env_cfg.n_substeps >= 2, "the trace needs n_substeps >= 2 (a tick ms and others)")
    if env_cfg.qp_tick is None:        # mark the tick ms with the per-ms settings themselves
        env_cfg = dataclasses.replace(env_cfg, qp_tick=env_cfg.qp)
    env = E.LocoEnv(env_cfg)
    env.controller = TracingController(env_cfg, env.m, env.info)
    planner = HeuristicPlanner(env, PlannerConfig())
    keys = jax.random.split(jax.random.PRNGKey(seed))
    if family == "flat":
        h, ids = jnp.zeros((envs, env.tcfg.ny, env.tcfg.nx)), jnp.full(envs, -1, jnp.int32)
    else:
        ids = jnp.full(envs, T.family_id(family), jnp.int32)
        h = T.generate_batch(jax.random.split(keys[0], envs), ids, env.tcfg)
    st = jax.jit(jax.vmap(env.reset_on_terrain))(jax.random.split(keys[1], envs), h, ids)

    @jax.jit
    def rollout(st):
        def body(st, _):
            st = jax.vmap(env.step)(st, jax.vmap(planner)(st.obs))
            return st, {k: v for k, v in st.metrics.items() if k.startswith(("trace/", "qp/prim", "terminated"))}
        return jax.lax.scan(body, st, None, length=steps)

    t0 = time.perf_counter()
    _, ms = rollout(st)
    ms = {k: np.asarray(v) for k, v in jax.block_until_ready(ms).items()}
    log(f"traced {envs} envs x {steps} policy steps ({family}) in {time.perf_counter() - t0:.0f} s incl. compile")
    alive = np.cumsum(ms["terminated"], 0) == 0          # (steps, envs): steps before the first termination

    def dist(v):
        return {"mean": float(v.mean()), "p50": float(np.median(v)), "p99": float(np.percentile(v, 99)),
                "max": float(v.max())} if v.size else None

    stats = {k: dist(ms[k][alive]) for k in ("qp/prim_res", "qp/prim_res_max")}
    n_ms = {p: float(ms[f"trace/n_{p}"][alive].sum()) for p in PARTS}
    parts = {}
    for k in sorted(ms):
        if not k.startswith("trace/") or k.startswith("trace/n_") or k.endswith("_max"):
            continue
        g, p = k[len("trace/"):].rsplit("_", 1)
        has = ms[f"trace/n_{p}"][alive] > 0
        parts.setdefault(p, {})[g] = {
            "ms_mean": float(ms[k][alive].sum() / max(n_ms[p], 1e-9)),
            "step_max": dist(ms[k + "_max"][alive][has])}
    stats["parts"] = parts
    stats["ms_per_part"] = {p: n_ms[p] * env_cfg.n_substeps for p in PARTS}
    return {"envs": envs, "steps": steps, "family": family, "alive_frac": float(alive[-1].mean()),
            "qp_iters": env_cfg.qp.iters, "qp_tick_iters": env_cfg.qp_tick.iters,
            "qp_ruiz": env_cfg.qp.scaling, "qp_warm_scaling": env_cfg.qp.warm_scaling,
            "qp_triangular": env_cfg.qp.triangular, "qp_loop": env_cfg.qp.loop,
            "qp_pallas_warps": env_cfg.qp.pallas_warps, "qp_matvec": env_cfg.qp.matvec,
            "closed_chain": env_cfg.closed_chain, "contact_mode": env_cfg.tsid.contact_mode,
            "normal_rows": env_cfg.tsid.normal_rows,
            "backend": jax.default_backend(), "stats": stats}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--envs", type=int, default=8)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--family", default="flat", help="flat or one of " + ", ".join(T.FAMILIES))
    E.add_qp_cli(ap)
    ap.add_argument("--normal-rows", action=argparse.BooleanOptionalAction, default=None,
                    help="TSIDConfig.normal_rows (default off)")
    ap.add_argument("--open-chain", action="store_true")
    ap.add_argument("--out", default=None, help="write the statistics as JSON here")
    a = ap.parse_args(argv)
    check(a.envs >= 1 and a.steps >= 1, f"--envs {a.envs} and --steps {a.steps} must be >= 1")
    check(a.family == "flat" or a.family in T.FAMILIES,
          f"unknown --family {a.family!r}; allowed: flat, {', '.join(T.FAMILIES)}")
    cfg = dataclasses.replace(E.EnvConfig(terrain_obs="none", vx_range=(0.5, 0.5), vy_range=(0.0, 0.0),
                                          closed_chain=not a.open_chain),
                              episode_length=max(E.EnvConfig().episode_length, a.steps))
    cfg = E.with_qp_cli(cfg, a)
    if a.normal_rows is not None:
        cfg = cfg.with_tsid(normal_rows=a.normal_rows)
    res = run_trace(a.envs, a.steps, a.family, cfg)
    print(f"alive at the end: {res['alive_frac']:.2f}; qp iters {res['qp_iters']}, tick {res['qp_tick_iters']}")
    for k in ("qp/prim_res", "qp/prim_res_max"):
        d = res["stats"][k]
        print(f"{k:18s} mean {d['mean']:.2e} p50 {d['p50']:.2e} p99 {d['p99']:.2e} max {d['max']:.2e}")
    print("per part: ms count, then per row group the per-ms mean and the p99 / max of the per-step max")
    for p, groups in res["stats"]["parts"].items():
        print(f"  {p} ({res['stats']['ms_per_part'][p]:.0f} ms)")
        for g, d in groups.items():
            sm = d["step_max"]
            tail = "" if sm is None else f" p99 {sm['p99']:.2e} max {sm['max']:.2e}"
            print(f"    {g:10s} mean {d['ms_mean']:.2e}{tail}")
    if a.out:
        with open(a.out, "w") as f:
            json.dump(res, f, indent=1)
        print(f"wrote {a.out}")


if __name__ == "__main__":
    from mjx_loco.common import cli_main
    raise SystemExit(cli_main(main)())
