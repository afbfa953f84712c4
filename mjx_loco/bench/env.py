"""Environment throughput (issue section 6): the controlled env against bare MJX physics, same run.

    python -m mjx_loco.bench.env [--quick] [--envs 1024,4096,8192] [--breakdown-envs 4096] [--out DIR]

All variants run the same model on the same per-env terrains (drawn from the training family mix),
one policy step = 30 physics steps of 1 ms, timed as jitted `lax.scan`s of `--steps` policy steps:
  physics   bare mjx.step x 30 with joint-PD torques (LocoEnv.physics_step): no gait, TSID or obs
  full      the env as trained: gait + swing trajectories + TSID (warm-started ADMM) every ms, then the
            observation (20x40 height map through a randomly initialised m = 16 CNN-VAE encoder, the
            latent mode's cost) and the reward; actions from the heuristic planner, so it walks
Breakdown at `--breakdown-envs`, by ablation in the same run:
  assembly  the full env step, but the torques are the joint PD's: the TSID QP is built every ms (and
            every entry feeds the torques through a no-op dependency, so XLA keeps it) but not solved
  obs       the observation + reward alone, vmapped over the batch, once per policy step
  physics = physics; QP = full - assembly; observation + reward = obs; TSID assembly + gait +
  trajectories = assembly - physics - obs.
The QP residuals of the full variant (closed loop, warm-started) and the fraction of envs that fell
during the timed steps are reported. MJX's constraint solver stops early when it converges (while
loop, at most `iterations`), so physics cost depends a little on the state (standing vs walking).

Writes DIR/bench_env.json and prints a table last. `--quick` is CPU-sized (4 envs, no breakdown).
"""
from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from mjx_loco import _compat
from mjx_loco.common import check, cli_main, config_to_dict, write_json
from mjx_loco.control import tsid as tsid_lib
from mjx_loco.env import EnvConfig, LocoEnv, PDController, TSIDController
from mjx_loco.planner import HeuristicPlanner

VARIANTS = ("physics", "assembly", "obs", "full")


def random_vae_encoder(latent: int = 16, seed: int = 0):
    """maps (20, 40) -> mu (m,) of a randomly initialised CNN-VAE: the cost of policy A's encoder."""
    from mjx_loco.vae import model as M

    vcfg = M.VAEConfig(latent=latent)
    params = M.init_params(vcfg, jax.random.PRNGKey(seed))

    def enc(maps):
        x = M.normalize(M.to_nhwc(maps, vcfg), vcfg)
        return M.VAE(vcfg).apply({"params": params}, x, method=M.VAE.encode)[0][0]

    return enc


class AssemblyOnly:
    """Controller slot: builds the TSID QP (mjx_loco.control.tsid.build_qp) but applies joint-PD torques.

    The QP's entries are reduced into a term that is exactly 0 but depends on all of them, so XLA
    cannot drop the assembly; the robot stands, so the physics cost matches the bare variant.
    """

    def __init__(self, tsid_ctl: TSIDController, pd: PDController):
        self.ctl, self.pd = tsid_ctl, pd
        self.init, self.metrics0 = tsid_ctl.init, tsid_ctl.metrics0

    def __call__(self, mx, d, refs, cstate):
        c = self.ctl
        qp, aux = tsid_lib.build_qp(c.tm, c.tcfg, mx, d, c.refs(refs), jax.nn.one_hot(refs.stance, 2))
        s = sum(jnp.sum(jnp.where(jnp.isfinite(v), v, 0.0)) for v in (*qp, aux.tau_bias, aux.f_ref))
        tau, _, _ = self.pd(mx, d, refs, ())
        return tau + jnp.where(s == 1.2345e30, 1.0, 0.0), cstate, jax.tree.map(jnp.zeros_like, c.metrics0())


def make_envs(base: EnvConfig) -> dict:
    enc = random_vae_encoder()
    full = LocoEnv(dataclasses.replace(base, terrain_obs="latent"), terrain_encoder=enc)
    asm = LocoEnv(dataclasses.replace(base, terrain_obs="latent"), terrain_encoder=enc)
    asm.controller = AssemblyOnly(asm.controller, PDController(asm.info, base.pd_kp, base.pd_kd))
    return {"physics": full, "assembly": asm, "obs": full, "full": full}


def _runner(env: LocoEnv, variant: str, n: int):
    planner = HeuristicPlanner(env)

    def obs_and_reward(s):
        i = s.info
        return env._observe(s.data, i), env._reward_terms(s.data, i, i["gait"], i["prev_action"],
                                                          i["prev_action"], jnp.zeros(()))

    def body(st, _):
        if variant == "physics":
            return jax.vmap(env.physics_step)(st), None
        if variant == "obs":
            o, r = jax.vmap(obs_and_reward)(st)
            # feed the result back into the state (times 0) so that XLA cannot hoist it out of the loop
            dep = 0.0 * (jnp.sum(o, -1) + r["vx"])[:, None]
            return st.replace(obs=o, data=st.data.replace(qpos=st.data.qpos + dep)), None
        return jax.vmap(env.step)(st, jax.vmap(planner)(st.obs)), None

    @jax.jit
    def run(st):
        st, _ = jax.lax.scan(body, st, None, length=n)
        return st

    return run


def time_variant(env, variant, state, steps: int, reps: int) -> dict:
    B = int(state.obs.shape[0])
    run = _runner(env, variant, steps)
    t0 = time.perf_counter()
    st = jax.block_until_ready(run(state))
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(reps):
        st = jax.block_until_ready(run(st))
    dt = (time.perf_counter() - t0) / reps
    out = {"envs": B, "policy_steps_per_s": B * steps / dt, "physics_steps_per_s": B * steps * env.cfg.n_substeps / dt,
           "ms_per_policy_step": 1e3 * dt / steps, "compile_s": max(first - dt, 0.0), "first_call_s": first}
    if variant == "full":
        m = jax.tree.map(np.asarray, st.metrics)
        out.update({"qp_prim_res_mean": float(m["qp/prim_res"].mean()),
                    "qp_prim_res_median_of_step_max": float(np.median(m["qp/prim_res_max"])),
                    "qp_prim_res_max": float(m["qp/prim_res_max"].max()),
                    "qp_dual_res_mean": float(m["qp/dual_res"].mean()),
                    "qp_not_converged_frac": float(m["qp/not_converged"].mean()),
                    "fallen_frac": float(np.mean(np.asarray(st.done) > 0)),
                    "nan_terminations": int(m["nan_terminations"].sum())})
    return out


def run_bench(envs: Sequence[int], breakdown_envs: int | None, steps: int, reps: int, base: EnvConfig = EnvConfig(),
              seed: int = 0, log=print) -> dict:
    env_by_variant = make_envs(base)
    full = env_by_variant["full"]
    Bmax = max(list(envs) + ([breakdown_envs] if breakdown_envs else []))
    log(f"reset {Bmax} envs (terrain families {', '.join(base.families)}) ...")
    t0 = time.perf_counter()
    state = jax.block_until_ready(jax.jit(jax.vmap(full.reset))(jax.random.split(jax.random.PRNGKey(seed), Bmax)))
    res = {"config": {"envs": list(envs), "breakdown_envs": breakdown_envs, "steps": steps, "reps": reps,
                      "env": config_to_dict(base)},
           "versions": _compat.versions(), "reset_compile_and_run_s": time.perf_counter() - t0,
           "sizes": {}, "breakdown": None}
    sl = lambda B: jax.tree.map(lambda x: x[:B], state)   # noqa: E731
    for B in envs:
        row = {}
        for v in ("physics", "full"):
            log(f"{v} @ {B} envs ...")
            row[v] = time_variant(env_by_variant[v], v, sl(B), steps, reps)
        row["ratio_full_over_physics"] = row["full"]["policy_steps_per_s"] / row["physics"]["policy_steps_per_s"]
        res["sizes"][str(B)] = row
    if breakdown_envs:
        B = breakdown_envs
        rows = dict(res["sizes"].get(str(B), {}))
        for v in VARIANTS:
            if v not in rows:
                log(f"{v} @ {B} envs ...")
                rows[v] = time_variant(env_by_variant[v], v, sl(B), steps, reps)
        ms = {v: rows[v]["ms_per_policy_step"] for v in VARIANTS}
        parts = {"physics": ms["physics"], "tsid_assembly_and_gait": ms["assembly"] - ms["physics"] - ms["obs"],
                 "qp": ms["full"] - ms["assembly"], "observation_and_reward": ms["obs"]}
        res["breakdown"] = {"envs": B, "ms_per_policy_step": ms, "parts_ms": parts,
                            "shares": {k: v / ms["full"] for k, v in parts.items()},
                            "variants": {v: rows[v] for v in VARIANTS}}
    return res


def format_table(res: dict) -> str:
    dev = res["versions"]["device"]
    lines = [f"device {dev} ({res['versions']['backend']}), jax {res['versions']['jax']}; "
             f"reset compile+run {res['reset_compile_and_run_s']:.1f} s", "",
             "| envs | bare physics policy steps/s | controlled env policy steps/s | ratio | env physics steps/s "
             "| compile physics / env (s) | QP prim res mean / max | fell |",
             "|---|---|---|---|---|---|---|---|"]
    for B, r in res["sizes"].items():
        p, f = r["physics"], r["full"]
        lines.append(f"| {B} | {p['policy_steps_per_s']:,.0f} | {f['policy_steps_per_s']:,.0f} | "
                     f"{r['ratio_full_over_physics']:.3f} | {f['physics_steps_per_s']:,.0f} | "
                     f"{p['compile_s']:.1f} / {f['compile_s']:.1f} | {f['qp_prim_res_mean']:.2e} / "
                     f"{f['qp_prim_res_max']:.2e} | {f['fallen_frac']:.3f} |")
    b = res.get("breakdown")
    if b:
        lines += ["", f"breakdown at {b['envs']} envs (ms per policy step, by ablation):", "",
                  "| part | ms | share |", "|---|---|---|"]
        for k, v in b["parts_ms"].items():
            lines.append(f"| {k} | {v:.2f} | {b['shares'][k]:.3f} |")
        lines.append(f"| total (full env) | {b['ms_per_policy_step']['full']:.2f} | 1.000 |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m mjx_loco.bench.env", description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="CPU-sized: 4 envs, 2 policy steps, no breakdown")
    ap.add_argument("--envs", default=None, help="comma-separated batch sizes (default 1024,4096,8192)")
    ap.add_argument("--breakdown-envs", type=int, default=None,
                    help="batch size of the ablation breakdown (default 4096; 0 = none; quick: none)")
    ap.add_argument("--steps", type=int, default=None, help="policy steps per timed call (default 10; quick 2)")
    ap.add_argument("--reps", type=int, default=None, help="timed calls after the compiling one (default 2; quick 1)")
    ap.add_argument("--qp-iters", type=int, default=None, help="warm ADMM iterations per physics step")
    ap.add_argument("--cache", default=None, help="persistent XLA compilation cache directory")
    ap.add_argument("--out", default="runs/bench-env")
    args = ap.parse_args(argv)
    q = args.quick
    try:
        envs = [int(s) for s in (args.envs or ("4" if q else "1024,4096,8192")).split(",") if s.strip()]
    except ValueError:
        envs = []
    check(len(envs) > 0 and all(b >= 1 for b in envs), f"--envs {args.envs!r}: need comma-separated positive ints")
    bd = args.breakdown_envs if args.breakdown_envs is not None else (0 if q else 4096)
    check(bd >= 0, f"--breakdown-envs {bd} must be >= 0")
    steps = args.steps if args.steps is not None else (2 if q else 10)
    reps = args.reps if args.reps is not None else (1 if q else 2)
    check(steps >= 1 and reps >= 1, f"--steps {steps} and --reps {reps} must be >= 1")
    base = EnvConfig()
    if args.qp_iters is not None:
        check(args.qp_iters >= 0, f"--qp-iters {args.qp_iters} must be >= 0")
        base = dataclasses.replace(base, qp=dataclasses.replace(base.qp, iters=args.qp_iters))
    if args.cache:
        jax.config.update("jax_compilation_cache_dir", args.cache)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    res = run_bench(envs, bd or None, steps, reps, base)
    write_json(out / "bench_env.json", res)
    print(f"wrote {out / 'bench_env.json'}")
    print(format_table(res))


if __name__ == "__main__":
    raise SystemExit(cli_main(main)())
