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
from mjx_loco.env import EnvConfig, LocoEnv, add_qp_cli, with_qp_cli
from mjx_loco.planner import HeuristicPlanner, PlannerConfig

FLAT = "flat"
REPORT_FAMILIES = (FLAT,) + T.FAMILIES


@dataclasses.dataclass(frozen=True)
class WalkConfig:
    flat_envs: int = 1024          # the target: >= 1000 envs on flat ground
    envs_per_family: int = 256
    steps: int = 300               # policy steps (9 s at 33 Hz)
    chunk: int = 30                # policy steps between walk.json rewrites (progress granularity)
    speed: float = 0.5             # commanded forward speed, m/s (paper IV-C evaluates 0.5 m/s)
    families: tuple = REPORT_FAMILIES
    seed: int = 0
    # wall-clock guard (s, 0 = none): stop after the chunk that crosses it; walk.json then says how far
    # it got ("steps_done" < "steps", "complete": false). walk.json is rewritten after every chunk.
    time_budget_s: float = 0.0
    # envs per jitted batch (0 = all in one); batches run one after the other, flat first, all padded
    # to this size so that reset and step compile once
    batch_envs: int = 0


PRESETS = {
    # GPU: 1024 flat envs over the full 9 s (batch 1), then 6 x 170 terrain envs (batch 2, padded
    # to 1024): one compile; stops cleanly after 7 min in all
    "full": WalkConfig(flat_envs=1024, envs_per_family=170, batch_envs=1024, time_budget_s=420.0),
    # CPU-friendly: a handful of envs over 3 s (about 7 steps each); every family runs; the flat
    # numbers are a sanity check, not a success rate
    "smoke": WalkConfig(flat_envs=2, envs_per_family=1, steps=100, chunk=25),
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
    touchdowns: jax.Array     # (B,) touchdowns (steps taken) while alive
    n: jax.Array              # (B,) alive steps
    nan: jax.Array            # (B,) NaN terminations


def _all_terrains(cfg: WalkConfig):
    """Family labels (index into REPORT_FAMILIES) and terrain ids (-1 = flat) of every env."""
    labels, ids = [], []
    for f in cfg.families:
        n = cfg.flat_envs if f == FLAT else cfg.envs_per_family
        labels += [REPORT_FAMILIES.index(f)] * n
        ids += [-1 if f == FLAT else T.family_id(f)] * n
    return np.array(labels, np.int32), np.array(ids, np.int32)


def _batches(cfg: WalkConfig):
    """Split the envs into batches of one size (one compile for all): [(labels, ids)], where padding
    envs (flat ground) carry label -1 and are left out of walk.json."""
    labels, ids = _all_terrains(cfg)
    B = cfg.batch_envs or len(ids)
    out = []
    for i in range(0, len(ids), B):
        lab, tid = labels[i:i + B], ids[i:i + B]
        pad = B - len(lab)
        out.append((np.concatenate([lab, np.full(pad, -1, np.int32)]), np.concatenate([tid, np.full(pad, -1, np.int32)])))
    return out


def validate(cfg: WalkConfig) -> WalkConfig:
    check(len(cfg.families) > 0, "no terrain families; allowed: " + ", ".join(REPORT_FAMILIES))
    for f in cfg.families:
        check(f in REPORT_FAMILIES, f"unknown family {f!r}; allowed: {', '.join(REPORT_FAMILIES)}")
    check(cfg.steps >= 1, f"steps {cfg.steps} must be >= 1")
    check(cfg.chunk >= 1, f"chunk {cfg.chunk} must be >= 1")
    check(cfg.flat_envs >= 0 and cfg.envs_per_family >= 0, "env counts must be >= 0")
    check(cfg.batch_envs >= 0, f"batch_envs {cfg.batch_envs} must be >= 0 (0 = all envs in one batch)")
    check(cfg.time_budget_s >= 0, f"time_budget_s {cfg.time_budget_s} must be >= 0 (0 = no limit)")
    check(sum(cfg.flat_envs if f == FLAT else cfg.envs_per_family for f in cfg.families) > 0,
          "no envs to run: raise --flat-envs / --envs-per-family")
    return cfg


def walk_env_config(cfg: WalkConfig, env_cfg: EnvConfig = EnvConfig(),
                    planner_cfg: PlannerConfig = PlannerConfig()) -> EnvConfig:
    """The env run_walk builds from `env_cfg`: the command fixed at cfg.speed forward, episodes at
    least cfg.steps long, and the raw height map observed for the perceptive planner (none else)."""
    return replace_config(env_cfg, {"vx_range": (cfg.speed, cfg.speed), "vy_range": (0.0, 0.0),
                                    "terrain_obs": "map" if planner_cfg.perceptive else "none",
                                    "episode_length": max(env_cfg.episode_length, cfg.steps)})


def _check_env(env: LocoEnv, cfg: WalkConfig) -> None:
    """A prebuilt env for run_walk: the walk's command and horizon; any terrain observation (the blind
    planner reads none of it), the map for the perceptive one (HeuristicPlanner checks that)."""
    c = env.cfg
    check(c.vx_range == (cfg.speed, cfg.speed) and c.vy_range == (0.0, 0.0),
          f"the env's command ranges vx {c.vx_range} vy {c.vy_range} must be ({cfg.speed}, {cfg.speed}) and "
          f"(0.0, 0.0) for a walk at {cfg.speed} m/s (see walk_env_config)")
    check(c.episode_length >= cfg.steps, f"the env's episode_length {c.episode_length} is shorter than the walk's "
          f"{cfg.steps} policy steps (see walk_env_config)")


def run_walk(cfg: WalkConfig, env_cfg: EnvConfig = EnvConfig(), planner_cfg: PlannerConfig = PlannerConfig(),
             log=print, out_path=None, env: LocoEnv | None = None) -> dict:
    """The walk demo as a library call; returns the walk.json dict (also written to `out_path`, if
    given, after every chunk, so a run that is cut off still leaves its numbers so far).

    Envs run in batches of `cfg.batch_envs` (all at once when 0), in the order of `cfg.families`
    (flat first by default), every batch the same size so that reset and step compile once.

    env: a prebuilt env to run instead of LocoEnv(walk_env_config(cfg, env_cfg, planner_cfg)) (then
    `env_cfg` is not used): its batched reset and step (LocoEnv.batched_*) are compiled once per
    batch size for every caller that shares it. It must have the walk's command and horizon."""
    validate(cfg)
    if env is None:
        env = LocoEnv(walk_env_config(cfg, env_cfg, planner_cfg))
    else:
        _check_env(env, cfg)
    env_cfg = env.cfg
    planner = jax.jit(jax.vmap(HeuristicPlanner(env, planner_cfg)))
    batches = _batches(cfg)
    B = len(batches[0][0])
    steady_from = cfg.steps // 3
    log(f"walk demo: {sum(int((b[0] >= 0).sum()) for b in batches)} envs ({', '.join(cfg.families)}) in "
        f"{len(batches)} batch(es) of {B}, {cfg.steps} policy steps, command {cfg.speed} m/s, "
        f"{'perceptive' if planner_cfg.perceptive else 'blind'} planner, backend {jax.default_backend()}")

    @jax.jit
    def terrains(key, ids):
        h = T.generate_batch(jax.random.split(key, B), jnp.maximum(ids, 0), env.tcfg)
        return jnp.where((ids < 0)[:, None, None], 0.0, h)

    def reset(key, ids):
        kt, kr = jax.random.split(key)
        # all flat: no terrain generator to compile
        h = jnp.zeros((B, env.tcfg.ny, env.tcfg.nx)) if bool(np.all(ids < 0)) else terrains(kt, jnp.asarray(ids))
        st = env.batched_reset_on_terrain(jax.random.split(kr, B), h, jnp.asarray(ids))
        x0 = st.data.qpos[:, 0]
        z = jnp.zeros(B)
        acc = _Acc(alive=jnp.ones(B, bool), fail_step=jnp.full(B, cfg.steps, jnp.int32), x0=x0, x_mid=x0, x=x0,
                   prim_mean=z, dual_mean=z, prim_max=z, dual_max=z, not_conv=z, touchdowns=z, n=z, nan=z)
        return st, acc

    @jax.jit
    def accumulate(acc, st, k):
        """Fold policy step k's (0-based) metrics of the batch into the walk's statistics."""
        m = st.metrics
        live = acc.alive
        term = m["terminated"] > 0
        lf = live.astype(jnp.float32)
        x = st.data.qpos[:, 0]
        return _Acc(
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
            touchdowns=acc.touchdowns + lf * m["touchdowns"],
            n=acc.n + lf,
            nan=acc.nan + lf * m["nan_terminations"])

    def chunk(st, acc, k0, n):
        # One dispatch of the env's batched step per policy step, not a lax.scan of n: the step is
        # then the very program every other user of this env compiled (LocoEnv.batched_step). On a
        # GPU a policy step of 1024 envs takes tens of ms, so the per-step dispatch is noise.
        for k in range(k0, k0 + n):
            st = env.batched_step(st, planner(st.obs))
            acc = accumulate(acc, st, jnp.asarray(k, jnp.int32))
        return st, acc

    t0 = time.perf_counter()
    timing = {"batches": len(batches), "batch_envs": B}
    finished = []          # (labels, acc numpy, done) of completed or cut batches
    out, stop = None, False
    total = len(batches) * cfg.steps
    prog = Progress(total, "walk")
    t_first = None
    for bi, (labels, ids) in enumerate(batches):
        tb = time.perf_counter()
        st, acc = reset(jax.random.fold_in(jax.random.PRNGKey(cfg.seed), bi), ids)
        jax.block_until_ready(acc.x0)
        timing.setdefault("reset_compile_and_run_s", time.perf_counter() - tb)
        done = 0
        while done < cfg.steps:
            n = min(cfg.chunk, cfg.steps - done)
            tc = time.perf_counter()
            st, acc = chunk(st, acc, done, n)
            jax.block_until_ready(acc.x)
            if t_first is None:
                t_first = time.perf_counter() - tc
                timing["first_chunk_s_incl_compile"] = t_first
            else:
                timing["rollout_s_after_first_chunk"] = timing.get("rollout_s_after_first_chunk", 0.0) + (
                    time.perf_counter() - tc)
                timing["policy_steps_after_first_chunk"] = timing.get("policy_steps_after_first_chunk", 0) + B * n
                timing["policy_steps_per_s"] = (timing["policy_steps_after_first_chunk"]
                                                / max(timing["rollout_s_after_first_chunk"], 1e-9))
            done += n
            timing["total_s"] = time.perf_counter() - t0
            cur = finished + [(labels, jax.tree.map(np.asarray, acc), done)]
            out = _summary(cfg, env_cfg, planner_cfg, cur, steady_from, timing)
            if out_path is not None:
                write_json(out_path, out)
            prog.update(bi * cfg.steps + done, f"batch {bi + 1}/{len(batches)} alive {float(jnp.mean(acc.alive)):.3f}")
            if cfg.time_budget_s and time.perf_counter() - t0 > cfg.time_budget_s and (
                    done < cfg.steps or bi + 1 < len(batches)):
                log(f"time budget {cfg.time_budget_s:.0f} s reached in batch {bi + 1}/{len(batches)} after "
                    f"{done}/{cfg.steps} policy steps; stopping")
                stop = True
                break
        finished.append((labels, jax.tree.map(np.asarray, acc), done))
        if stop:
            break
    return out


def _summary(cfg: WalkConfig, env_cfg: EnvConfig, planner_cfg: PlannerConfig, parts, steady_from: int,
             timing: dict) -> dict:
    """walk.json from the batches run so far: parts = [(labels, acc (numpy), policy steps done)].
    Success = no termination within the steps that env ran."""
    dt = env_cfg.policy_dt
    labels = np.concatenate([p[0] for p in parts])
    a = jax.tree.map(lambda *xs: np.concatenate(xs), *[p[1] for p in parts])
    done = np.concatenate([np.full(len(p[0]), p[2]) for p in parts]).astype(np.float64)
    all_labels = np.concatenate([b[0] for b in _batches(cfg)])
    complete = bool(all(p[2] >= cfg.steps for p in parts)) and len(labels) == len(all_labels)
    out = {"config": config_to_dict(cfg), "planner": config_to_dict(planner_cfg),
           "env": {"controller": env_cfg.controller, "qp_iters": env_cfg.qp.iters, "qp_backend": env_cfg.qp.backend,
                   "qp_tick_iters": None if env_cfg.qp_tick is None else env_cfg.qp_tick.iters,
                   "n_substeps": env_cfg.n_substeps, "step_duration": env_cfg.step_duration,
                   "closed_chain": env_cfg.closed_chain, "contact_mode": env_cfg.tsid.contact_mode,
                   "normal_rows": env_cfg.tsid.normal_rows, "single_stance": env_cfg.tsid.single_stance,
                   "qp_ruiz_iters": env_cfg.qp.scaling, "qp_warm_scaling": env_cfg.qp.warm_scaling,
                   "qp_triangular": env_cfg.qp.triangular, "qp_loop": env_cfg.qp.loop,
                   "qp_pallas_warps": env_cfg.qp.pallas_warps, "qp_matvec": env_cfg.qp.matvec},
           "steps": cfg.steps, "complete": complete, "families": {}}
    for i, f in enumerate(REPORT_FAMILIES):
        if f not in cfg.families:
            continue
        sel = labels == i
        if not sel.any():
            out["families"][f] = {"envs": 0, "not_run": True}
            continue
        ok = a.alive[sel]
        dn = done[sel]
        n_alive = np.maximum(a.n[sel], 1.0)
        speed = (a.x[sel] - a.x0[sel]) / (dn * dt)
        has_steady = dn > steady_from
        steady = np.where(has_steady, (a.x[sel] - a.x_mid[sel]) / (np.maximum(dn - steady_from, 1) * dt), np.nan)
        okst = ok & has_steady
        out["families"][f] = {
            "envs": int(sel.sum()),
            "horizon_s": float(dn.min() * dt),
            "success_rate": float(ok.mean()),
            "mean_speed": float(speed[ok].mean()) if ok.any() else None,          # successful envs, whole horizon
            "steady_speed": float(steady[okst].mean()) if okst.any() else None,   # successful envs, last 2/3
            "speed_std": float(speed[ok].std()) if ok.any() else None,
            "mean_touchdowns": float(a.touchdowns[sel][ok].mean()) if ok.any() else None,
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
    if flat is not None and flat.get("envs"):
        out["flat_targets"] = {
            "success_ge_0.95": flat["success_rate"] >= 0.95,
            "mean_speed_within_0.1": flat["mean_speed"] is not None and abs(flat["mean_speed"] - cfg.speed) <= 0.1,
            "full_horizon_and_1000_envs": flat["horizon_s"] >= 300 * dt - 1e-9 and flat["envs"] >= 1000,
        }
    out["timing"] = dict(timing)
    out["versions"] = _compat.versions()
    return out


def format_table(res: dict) -> str:
    rows = [f"{res['steps']} policy steps per env{'' if res['complete'] else ' (INCOMPLETE: see horizon)'}",
            f"{'family':<14}{'envs':>6}{'horizon':>8}{'success':>9}{'speed':>8}{'steady':>8}{'steps':>7}"
            f"{'qp_prim':>10}{'qp_max':>10}"]
    for f, r in res["families"].items():
        if not r.get("envs"):
            rows.append(f"{f:<14}{0:>6}  not run")
            continue
        fmt = lambda v, p=3: "-" if v is None else f"{v:.{p}f}"   # noqa: E731
        rows.append(f"{f:<14}{r['envs']:>6}{r['horizon_s']:>8.2f}{r['success_rate']:>9.3f}{fmt(r['mean_speed']):>8}"
                    f"{fmt(r['steady_speed']):>8}{fmt(r['mean_touchdowns'], 1):>7}"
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
    p.add_argument("--batch-envs", type=int, default=None, help="envs per jitted batch (0 = all at once)")
    p.add_argument("--chunk", type=int, default=None, help="policy steps between walk.json rewrites")
    p.add_argument("--time-budget", type=float, default=None,
                   help="stop after the chunk that crosses this many seconds (0 = none; full preset: 420)")
    p.add_argument("--families", default=None, help="comma-separated subset of " + ",".join(REPORT_FAMILIES))
    add_qp_cli(p)
    chain = p.add_mutually_exclusive_group()
    chain.add_argument("--closed-chain", dest="closed_chain", action="store_true", default=None,
                       help="the closed-chain robot (toe rods closed by MJCF connect equalities)")
    chain.add_argument("--open-chain", dest="closed_chain", action="store_false",
                       help="the open-chain robot")
    p.add_argument("--contact-mode", default=None, help="stance-foot rows of the TSID: soft (default, TSIDConfig) | hard")
    p.add_argument("--normal-rows", action=argparse.BooleanOptionalAction, default=None,
                   help="the TSID's 0 <= f_n <= f_max rows, 8 QP rows (default: TSIDConfig.normal_rows, off)")
    p.add_argument("--perceptive", action="store_true",
                   help="planner lands at the observed terrain height (raw height map), instead of blind")
    args = p.parse_args(argv)
    check(args.preset in PRESETS, f"unknown preset {args.preset!r}; allowed: {', '.join(PRESETS)}")
    cfg = PRESETS[args.preset]
    over = {k: v for k, v in {"speed": args.speed, "steps": args.steps, "flat_envs": args.flat_envs,
                              "envs_per_family": args.envs_per_family, "chunk": args.chunk,
                              "batch_envs": args.batch_envs,
                              "time_budget_s": args.time_budget}.items() if v is not None}
    if args.families:
        over["families"] = tuple(s.strip() for s in args.families.split(",") if s.strip())
    cfg = validate(replace_config(cfg, over))
    env_cfg = with_qp_cli(EnvConfig(), args)
    if args.closed_chain is not None:
        env_cfg = replace_config(env_cfg, {"closed_chain": args.closed_chain})
    if args.contact_mode is not None:
        check(args.contact_mode in ("hard", "soft"), f"unknown --contact-mode {args.contact_mode!r}; allowed: hard, soft")
        env_cfg = env_cfg.with_tsid(contact_mode=args.contact_mode)
    if args.normal_rows is not None:
        env_cfg = env_cfg.with_tsid(normal_rows=args.normal_rows)
    run = prepare_run_dir(args.run or f"runs/walk-{args.preset}", force=args.force)
    res = run_walk(cfg, env_cfg, PlannerConfig(perceptive=args.perceptive), out_path=Path(run) / "walk.json")
    res["preset"] = args.preset
    write_json(Path(run) / "walk.json", res)
    print(f"wrote {Path(run) / 'walk.json'}")
    print(format_table(res))


if __name__ == "__main__":
    raise SystemExit(cli_main(main)())
