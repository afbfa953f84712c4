"""Walk before learning (issue section 5): the heuristic planner drives the env on every terrain family.

    python -m mjx_loco.walk_demo --preset smoke|full [--run DIR] [--force]

Writes DIR/walk.json: per terrain family (flat, then terrain.FAMILIES), the success rate (no
termination within the horizon; 300 policy steps = 9 s in the full preset, paper IV-D), the mean
forward speed, the steady forward speed (after the first third of the horizon) and closed-loop QP
residuals. Every env gets its own random terrain of its family (Table II draws) and its own noisy
initial state; the command is fixed at `--speed` m/s forward, 0 lateral.

The planner is blind by default (p_Z = 0, fixed clearance): it is not expected to climb stairs (issue 5).
`--perceptive` lets it land at the terrain height it reads from the observed raw height map.
"""
from __future__ import annotations

import argparse
import dataclasses
import functools
import time
from pathlib import Path
from typing import Sequence

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from mjx_loco import _compat
from mjx_loco import terrain as T
from mjx_loco.common import (Progress, check, cli_main, config_to_dict, prepare_run_dir, replace_config,
                             write_json)
from mjx_loco.env import EnvConfig, LocoEnv
from mjx_loco.planner import HeuristicPlanner, PlannerConfig

FLAT = "flat"
REPORT_FAMILIES = (FLAT,) + T.FAMILIES


@dataclasses.dataclass(frozen=True)
class WalkConfig:
    flat_envs: int = 1024          # the target: >= 1000 envs on flat ground
    envs_per_family: int = 256
    steps: int = 300               # policy steps (9 s at 33 Hz)
    chunk: int = 30                # policy steps per jitted call (progress granularity)
    speed: float = 0.5             # commanded forward speed, m/s (paper IV-C evaluates 0.5 m/s)
    families: tuple = REPORT_FAMILIES
    seed: int = 0


PRESETS = {
    "full": WalkConfig(),
    # CPU-friendly: a handful of envs over 0.9 s; shows that every family runs, not a success rate
    "smoke": WalkConfig(flat_envs=2, envs_per_family=1, steps=30, chunk=10),
}


@flax.struct.dataclass
class _Acc:
    alive: jax.Array          # (B,) bool, no termination yet
    fail_step: jax.Array      # (B,) int32, first terminated step (steps if none)
    x0: jax.Array             # (B,) base x at reset
    x_mid: jax.Array          # (B,) base x at the start of the steady window
    x: jax.Array              # (B,) base x now (last alive value)
    prim_mean: jax.Array      # (B,) sum over alive steps of the policy-step mean primal residual
    dual_mean: jax.Array
    prim_max: jax.Array       # (B,) max over alive steps
    dual_max: jax.Array
    not_conv: jax.Array       # (B,) sum over alive steps of the fraction of non-converged solves
    n: jax.Array              # (B,) alive steps
    nan: jax.Array            # (B,) NaN terminations


def _batch_terrains(cfg: WalkConfig, tcfg: T.TerrainConfig):
    """Family labels (B,) (index into REPORT_FAMILIES) and terrain ids (-1 = flat)."""
    labels, ids = [], []
    for f in cfg.families:
        n = cfg.flat_envs if f == FLAT else cfg.envs_per_family
        labels += [REPORT_FAMILIES.index(f)] * n
        ids += [-1 if f == FLAT else T.family_id(f)] * n
    return np.array(labels, np.int32), np.array(ids, np.int32)


def validate(cfg: WalkConfig) -> WalkConfig:
    check(len(cfg.families) > 0, "no terrain families; allowed: " + ", ".join(REPORT_FAMILIES))
    for f in cfg.families:
        check(f in REPORT_FAMILIES, f"unknown family {f!r}; allowed: {', '.join(REPORT_FAMILIES)}")
    check(cfg.steps >= 1, f"steps {cfg.steps} must be >= 1")
    check(cfg.chunk >= 1, f"chunk {cfg.chunk} must be >= 1")
    check(cfg.flat_envs >= 0 and cfg.envs_per_family >= 0, "env counts must be >= 0")
    check(sum(cfg.flat_envs if f == FLAT else cfg.envs_per_family for f in cfg.families) > 0,
          "no envs to run: raise --flat-envs / --envs-per-family")
    return cfg


def run_walk(cfg: WalkConfig, env_cfg: EnvConfig = EnvConfig(), planner_cfg: PlannerConfig = PlannerConfig(),
             log=print) -> dict:
    """The walk demo as a library call; returns the walk.json dict."""
    validate(cfg)
    env_cfg = replace_config(env_cfg, {"vx_range": (cfg.speed, cfg.speed), "vy_range": (0.0, 0.0),
                                       "terrain_obs": "map" if planner_cfg.perceptive else "none",
                                       "episode_length": max(env_cfg.episode_length, cfg.steps)})
    env = LocoEnv(env_cfg)
    planner = HeuristicPlanner(env, planner_cfg)
    labels, ids = _batch_terrains(cfg, env.tcfg)
    B = len(ids)
    steady_from = cfg.steps // 3
    log(f"walk demo: {B} envs ({', '.join(cfg.families)}), {cfg.steps} policy steps, "
        f"command {cfg.speed} m/s, {'perceptive' if planner_cfg.perceptive else 'blind'} planner, "
        f"backend {jax.default_backend()}")

    @jax.jit
    def reset(key):
        kt, kr = jax.random.split(key)
        fam = jnp.asarray(np.maximum(ids, 0))
        h = T.generate_batch(jax.random.split(kt, B), fam, env.tcfg)
        h = jnp.where(jnp.asarray(ids < 0)[:, None, None], 0.0, h)
        st = jax.vmap(env.reset_on_terrain)(jax.random.split(kr, B), h, jnp.asarray(ids))
        x0 = st.data.qpos[:, 0]
        z = jnp.zeros(B)
        acc = _Acc(alive=jnp.ones(B, bool), fail_step=jnp.full(B, cfg.steps, jnp.int32), x0=x0, x_mid=x0, x=x0,
                   prim_mean=z, dual_mean=z, prim_max=z, dual_max=z, not_conv=z, n=z, nan=z)
        return st, acc

    @functools.partial(jax.jit, static_argnames=("n",))
    def chunk(st, acc, k0, n):
        def body(carry, k):
            st, acc = carry
            st = jax.vmap(env.step)(st, jax.vmap(planner)(st.obs))
            m = st.metrics
            live = acc.alive
            term = m["terminated"] > 0
            lf = live.astype(jnp.float32)
            x = st.data.qpos[:, 0]
            acc = _Acc(
                alive=live & ~term,
                fail_step=jnp.where(live & term, k + 1, acc.fail_step),
                x0=acc.x0,
                x_mid=jnp.where(k + 1 == steady_from, x, acc.x_mid),
                x=jnp.where(live & ~term, x, acc.x),
                prim_mean=acc.prim_mean + lf * m["qp/prim_res"],
                dual_mean=acc.dual_mean + lf * m["qp/dual_res"],
                prim_max=jnp.where(live, jnp.maximum(acc.prim_max, m["qp/prim_res_max"]), acc.prim_max),
                dual_max=jnp.where(live, jnp.maximum(acc.dual_max, m["qp/dual_res_max"]), acc.dual_max),
                not_conv=acc.not_conv + lf * m["qp/not_converged"],
                n=acc.n + lf,
                nan=acc.nan + lf * m["nan_terminations"])
            return (st, acc), None

        (st, acc), _ = jax.lax.scan(body, (st, acc), k0 + jnp.arange(n))
        return st, acc

    t0 = time.perf_counter()
    st, acc = reset(jax.random.PRNGKey(cfg.seed))
    jax.block_until_ready(acc.x0)
    t_reset = time.perf_counter() - t0
    prog = Progress(cfg.steps, "walk")
    done, t_first = 0, None
    t1 = time.perf_counter()
    while done < cfg.steps:
        n = min(cfg.chunk, cfg.steps - done)
        st, acc = chunk(st, acc, jnp.asarray(done, jnp.int32), n)
        jax.block_until_ready(acc.x)
        if t_first is None:
            t_first = time.perf_counter() - t1
        done += n
        prog.update(done, f"alive {float(jnp.mean(acc.alive)):.3f}")
    t_total = time.perf_counter() - t1
    a = jax.tree.map(np.asarray, acc)
    dt = env_cfg.policy_dt
    out = {"config": config_to_dict(cfg), "planner": config_to_dict(planner_cfg),
           "env": {"controller": env_cfg.controller, "qp_iters": env_cfg.qp.iters,
                   "n_substeps": env_cfg.n_substeps, "step_duration": env_cfg.step_duration},
           "horizon_s": cfg.steps * dt, "families": {}}
    for i, f in enumerate(REPORT_FAMILIES):
        sel = labels == i
        if not sel.any():
            continue
        ok = a.alive[sel]
        n_alive = np.maximum(a.n[sel], 1.0)
        speed = (a.x[sel] - a.x0[sel]) / (cfg.steps * dt)
        steady = (a.x[sel] - a.x_mid[sel]) / ((cfg.steps - steady_from) * dt)
        out["families"][f] = {
            "envs": int(sel.sum()),
            "success_rate": float(ok.mean()),
            "mean_speed": float(speed[ok].mean()) if ok.any() else None,          # successful envs, whole horizon
            "steady_speed": float(steady[ok].mean()) if ok.any() else None,       # successful envs, last 2/3
            "speed_std": float(speed[ok].std()) if ok.any() else None,
            "mean_fail_time_s": float(a.fail_step[sel][~ok].mean() * dt) if (~ok).any() else None,
            "nan_terminations": int(a.nan[sel].sum()),
            "qp_prim_res_mean": float(np.mean(a.prim_mean[sel] / n_alive)),
            "qp_dual_res_mean": float(np.mean(a.dual_mean[sel] / n_alive)),
            "qp_prim_res_max_median": float(np.median(a.prim_max[sel])),
            "qp_prim_res_max": float(np.max(a.prim_max[sel])),
            "qp_dual_res_max": float(np.max(a.dual_max[sel])),
            "qp_not_converged_frac": float(np.mean(a.not_conv[sel] / n_alive)),
        }
    flat = out["families"].get(FLAT)
    if flat is not None:
        out["flat_targets"] = {
            "success_ge_0.95": flat["success_rate"] >= 0.95,
            "mean_speed_within_0.1": flat["mean_speed"] is not None and abs(flat["mean_speed"] - cfg.speed) <= 0.1,
            "full_horizon": cfg.steps >= 300 and cfg.flat_envs >= 1000,
        }
    out["timing"] = {"reset_compile_and_run_s": t_reset, "first_chunk_s_incl_compile": t_first,
                     "rollout_s": t_total,
                     "policy_steps_per_s_after_first_chunk": (
                         B * (cfg.steps - min(cfg.chunk, cfg.steps)) / max(t_total - t_first, 1e-9)
                         if cfg.steps > cfg.chunk else None)}
    out["versions"] = _compat.versions()
    return out


def format_table(res: dict) -> str:
    rows = [f"{'family':<14}{'envs':>6}{'success':>9}{'speed':>8}{'steady':>8}{'qp_prim':>10}{'qp_max':>10}"]
    for f, r in res["families"].items():
        sp = "-" if r["mean_speed"] is None else f"{r['mean_speed']:.3f}"
        ss = "-" if r["steady_speed"] is None else f"{r['steady_speed']:.3f}"
        rows.append(f"{f:<14}{r['envs']:>6}{r['success_rate']:>9.3f}{sp:>8}{ss:>8}"
                    f"{r['qp_prim_res_mean']:>10.2e}{r['qp_prim_res_max']:>10.2e}")
    return "\n".join(rows)


def main(argv: Sequence[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m mjx_loco.walk_demo", description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", default="smoke", help="smoke (CPU, seconds of sim) or full (GPU, >= 1000 envs)")
    p.add_argument("--run", default=None, help="output directory (default runs/walk-<preset>)")
    p.add_argument("--force", action="store_true", help="overwrite an existing run directory")
    p.add_argument("--speed", type=float, default=None, help="commanded forward speed (m/s)")
    p.add_argument("--steps", type=int, default=None, help="policy steps (33 Hz)")
    p.add_argument("--flat-envs", type=int, default=None)
    p.add_argument("--envs-per-family", type=int, default=None)
    p.add_argument("--families", default=None, help="comma-separated subset of " + ",".join(REPORT_FAMILIES))
    p.add_argument("--qp-iters", type=int, default=None, help="warm ADMM iterations per physics step")
    p.add_argument("--perceptive", action="store_true",
                   help="planner lands at the observed terrain height (raw height map), instead of blind")
    args = p.parse_args(argv)
    check(args.preset in PRESETS, f"unknown preset {args.preset!r}; allowed: {', '.join(PRESETS)}")
    cfg = PRESETS[args.preset]
    over = {k: v for k, v in {"speed": args.speed, "steps": args.steps, "flat_envs": args.flat_envs,
                              "envs_per_family": args.envs_per_family}.items() if v is not None}
    if args.families:
        over["families"] = tuple(s.strip() for s in args.families.split(",") if s.strip())
    cfg = validate(replace_config(cfg, over))
    env_cfg = EnvConfig()
    if args.qp_iters is not None:
        check(args.qp_iters >= 0, f"--qp-iters {args.qp_iters} must be >= 0")
        env_cfg = replace_config(env_cfg, {"qp": dataclasses.replace(env_cfg.qp, iters=args.qp_iters)})
    run = prepare_run_dir(args.run or f"runs/walk-{args.preset}", force=args.force)
    res = run_walk(cfg, env_cfg, PlannerConfig(perceptive=args.perceptive))
    res["preset"] = args.preset
    write_json(Path(run) / "walk.json", res)
    print(f"wrote {Path(run) / 'walk.json'}")
    print(format_table(res))


if __name__ == "__main__":
    raise SystemExit(cli_main(main)())
