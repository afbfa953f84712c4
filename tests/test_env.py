"""The batched env (paper III-A/B/C/F): families, per-env terrain, obs layout, reward, termination, NaN.

One batch, compiled once per session: the five training families, two flat terrains 0.25 m apart
and one flat env that gets an out-of-range action, all under the TSID, stepped a few policy steps
(the env and its batched programs are shared with tests/test_walk.py: tests/conftest.py).
"""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_loco import heightmap as hmap
from mjx_loco import terrain as T
from mjx_loco.common import UsageError
from mjx_loco.env import (TERM_NAMES, EnvConfig, LocoEnv, foothold_target, is_terminated, quat_to_rpy,
                          reward_terms, weighted_reward)
from mjx_loco.planner import HeuristicPlanner

pytestmark = pytest.mark.slow

FAMS = T.TRAIN_FAMILIES
I_FLAT, I_RAISED, I_CLIP = len(FAMS), len(FAMS) + 1, len(FAMS) + 2
RAISE = 0.25
N_STEPS = 3
BIG_ACTION = np.array([10.0, -10.0, 10.0, 10.0, -10.0, 10.0], np.float32)


@pytest.fixture(scope="module")
def env(shared_env):
    return shared_env          # tests/conftest.py: the map-observing env, shared with test_walk.py


@pytest.fixture(scope="module")
def batch(env):
    tc = env.tcfg
    keys = jax.random.split(jax.random.PRNGKey(3), len(FAMS))
    hs = [T.generate(k, f, tc) for k, f in zip(keys, FAMS)]
    flat = jnp.zeros((tc.ny, tc.nx))
    hs += [flat, flat + RAISE, flat]
    fam = jnp.array([T.family_id(f) for f in FAMS] + [0, 0, 0], jnp.int32)
    heights = jnp.stack(hs)
    B = heights.shape[0]
    assert B == 8      # = tests/test_walk.py's ENVS: the walk reuses these compiled programs
    reset, step = env.batched_reset_on_terrain, env.batched_step
    planner = jax.jit(jax.vmap(HeuristicPlanner(env)))
    s0 = reset(jax.random.split(jax.random.PRNGKey(4), B), heights, fam)
    states, actions = [s0], []
    for i in range(N_STEPS):
        a = planner(states[-1].obs)
        if i == 0:
            a = a.at[I_CLIP].set(BIG_ACTION)
        actions.append(a)
        states.append(step(states[-1], a))
    return dict(heights=heights, states=states, actions=actions, step=step, planner=planner)


@pytest.mark.parametrize("k", range(len(FAMS)), ids=FAMS)
def test_family_jits_shapes_no_nan(env, batch, k):
    for s in batch["states"]:
        assert s.obs.shape == (len(batch["heights"]), env.obs_size)
        assert np.all(np.isfinite(np.asarray(s.obs[k])))
        assert np.isfinite(float(s.reward[k]))
        assert np.all(np.isfinite(np.asarray(s.data.qpos[k])))
        assert float(s.done[k]) == 0.0
        assert float(s.metrics["nan_terminations"][k]) == 0.0
    np.testing.assert_array_equal(np.asarray(batch["states"][-1].info["heights"][k]), np.asarray(batch["heights"][k]))
    assert int(batch["states"][0].info["family"][k]) == T.family_id(FAMS[k])


def test_per_env_terrain_reaches_physics(env, batch):
    # two flat terrains 0.25 m apart: if the physics did not see each env's own hfield, the raised
    # robot would be in free fall (no contact force) and its feet would not stay 0.25 m higher
    s = batch["states"][-1]
    feet = np.asarray(s.data.site_xpos[:, env.foot_sites, 2])            # (B, 2)
    stance = np.asarray(s.info["gait"].phase.stance)
    z_st = feet[np.arange(len(feet)), stance]
    assert abs(z_st[I_FLAT]) < 0.01 and abs(z_st[I_RAISED] - RAISE) < 0.01
    assert np.all(feet[[I_FLAT, I_RAISED]].min(axis=1) > np.array([0.0, RAISE]) - 0.01)
    f = np.asarray(jax.vmap(env._contacts.foot_forces)(s.data))          # (B, 2, 3)
    weight = 48.0 * 9.81 * 0.4
    assert f[I_FLAT, :, 2].sum() > weight and f[I_RAISED, :, 2].sum() > weight
    hd = [np.asarray(env.model_for(batch["heights"][i]).hfield_data) for i in range(len(FAMS))]
    assert all(not np.array_equal(hd[0], h) for h in hd[1:])


@pytest.mark.parametrize("mode,size", [("map", 800), ("blind", 800), ("none", 0), ("latent", 3)])
def test_obs_layout_per_terrain_mode(env, batch, mode, size):
    enc = (lambda m: jnp.stack([m.mean(), m.min(), m.max()])) if mode == "latent" else None
    e = LocoEnv(dataclasses.replace(env.cfg, terrain_obs=mode), terrain_encoder=enc)
    assert e.obs_size == 21 + size
    lay = e.obs_layout()
    assert sum(sl.stop - sl.start for sl in lay.values()) == e.obs_size
    s = batch["states"][1]
    obs = jax.jit(jax.vmap(e._observe))(s.data, s.info)
    assert obs.shape == (len(batch["heights"]), e.obs_size)
    o = np.asarray(obs)
    np.testing.assert_allclose(o[:, lay["command"]], np.asarray(s.info["command"]), atol=1e-6)
    np.testing.assert_allclose(o[:, lay["prev_action"]], np.asarray(s.info["prev_action"]), atol=1e-6)
    k = 0
    d = jax.tree.map(lambda x: x[k], s.data)
    maps = np.asarray(hmap.sample(batch["heights"][k], e.tcfg, d.qpos[0:3], quat_to_rpy(d.qpos[3:7])[2]))
    terr = o[k, lay["terrain"]]
    if mode == "map":
        np.testing.assert_allclose(terr, maps.reshape(-1), atol=1e-5)
    elif mode == "blind":
        np.testing.assert_allclose(terr, e.cfg.blind_map_height)       # the flat map, whatever the terrain
    elif mode == "latent":
        np.testing.assert_allclose(terr, [maps.mean(), maps.min(), maps.max()], atol=1e-5)
    # stance-frame base height and swing-foot position agree with the data
    st = int(s.info["gait"].phase.stance[k])
    p_st = np.asarray(d.site_xpos[env.foot_sites[st]])
    np.testing.assert_allclose(o[k, lay["h_b"]][0], float(d.qpos[2]) - p_st[2], atol=1e-5)
    p_sw = np.asarray(d.site_xpos[env.foot_sites[1 - st]]) - p_st
    np.testing.assert_allclose(np.linalg.norm(o[k, lay["p_sw"]]), np.linalg.norm(p_sw), atol=1e-5)


def test_latent_mode_needs_an_encoder():
    with pytest.raises(UsageError):
        LocoEnv(EnvConfig(terrain_obs="latent"))
    with pytest.raises(UsageError):
        EnvConfig(terrain_obs="depth").validate()


def test_action_clipping(env, batch):
    lo, hi = env.action_low, env.action_high
    a = jnp.array([10.0, -10.0, 0.0, -1.0, 0.1, 10.0])
    np.testing.assert_allclose(env.clip_action(a), np.clip(np.asarray(a), lo, hi))
    s0, s1 = batch["states"][0], batch["states"][1]
    np.testing.assert_allclose(np.asarray(s1.info["prev_action"][I_CLIP]), np.clip(BIG_ACTION, lo, hi))
    # the swing target of that env came from the clipped action (landing point w.r.t. the base)
    # unless a touchdown replaced it within the step
    g = jax.tree.map(lambda x: x[I_CLIP], s1.info["gait"])
    if float(s1.metrics["touchdowns"][I_CLIP]) == 0:
        base0 = np.asarray(s0.data.qpos[I_CLIP, 0:3])
        yaw0 = float(quat_to_rpy(s0.data.qpos[I_CLIP, 3:7])[2])
        c, s_ = np.cos(yaw0), np.sin(yaw0)
        p = np.clip(BIG_ACTION, lo, hi)
        np.testing.assert_allclose(np.asarray(g.target[:2]), base0[:2] + [c * p[0] - s_ * p[1], s_ * p[0] + c * p[1]],
                                   atol=1e-5)
        assert float(g.clearance) == pytest.approx(hi[3])


def test_reward_terms_in_unit_interval_and_weighted_sum(env, batch):
    w = env.cfg.reward_weights
    for s in batch["states"][1:]:
        terms = {n: np.asarray(s.metrics[f"reward/{n}"]) for n in TERM_NAMES}
        for n, v in terms.items():
            assert np.all((v >= 0.0) & (v <= 1.0)), n
        np.testing.assert_allclose(np.asarray(s.reward), sum(wi * terms[n] for wi, n in zip(w, TERM_NAMES)),
                                   rtol=1e-5, atol=1e-6)
    # the reward is not constant: the swing-force and action terms respond
    s = batch["states"][2]
    assert float(s.metrics["reward/a"][I_CLIP]) < 0.5     # big action change after the clipped action


def test_reward_terms_formula():
    z3, z6 = jnp.zeros(3), jnp.zeros(6)
    kw = dict(vbar=jnp.array([0.5, 0.0]), command=jnp.array([0.5, 0.0]), land_rel=z3, foothold=z3,
              z_max=jnp.asarray(0.05), clearance_ref=jnp.asarray(0.05), swing_force_sq=jnp.asarray(0.0),
              action=z6, prev_action=z6, scales=(1.0,) * 6 + (1e-4, 1.0))
    t = reward_terms(**kw)
    assert all(float(v) == pytest.approx(1.0) for v in t.values())
    assert float(weighted_reward(t, EnvConfig().reward_weights)) == pytest.approx(sum(EnvConfig().reward_weights))
    t = reward_terms(**{**kw, "vbar": jnp.array([0.0, 0.3]), "swing_force_sq": jnp.asarray(100.0 ** 2),
                        "action": jnp.ones(6)})
    assert float(t["vx"]) == pytest.approx(np.exp(-0.25))
    assert float(t["vy"]) == pytest.approx(np.exp(-0.09))
    assert float(t["swf"]) == pytest.approx(np.exp(-1.0))
    assert float(t["a"]) == pytest.approx(np.exp(-6.0))
    # foothold: x = v_x^d T (our reading of the paper's v/T), y = v_y^d T +- 0.1 on the swing side
    np.testing.assert_allclose(foothold_target(jnp.array([0.5, 0.1]), jnp.asarray(0), 0.4, 0.1), [0.2, -0.06], atol=1e-6)
    np.testing.assert_allclose(foothold_target(jnp.array([0.5, 0.1]), jnp.asarray(1), 0.4, 0.1), [0.2, 0.14], atol=1e-6)


def test_termination_rules():
    ok = jnp.array([0.1, -0.2, 0.0])
    assert not bool(is_terminated(ok, jnp.asarray(0.9), 1.0, 0.4))
    assert bool(is_terminated(jnp.array([0.0, 1.2, 0.0]), jnp.asarray(0.9), 1.0, 0.4))     # pitch
    assert bool(is_terminated(jnp.array([-1.1, 0.0, 0.0]), jnp.asarray(0.9), 1.0, 0.4))    # roll
    assert bool(is_terminated(ok, jnp.asarray(0.35), 1.0, 0.4))                           # base too low
    assert not bool(is_terminated(jnp.array([0.0, 0.0, 3.0]), jnp.asarray(0.9), 1.0, 0.4))  # yaw is free


def test_pitch_nan_and_truncation_in_the_batch(env, batch):
    s = batch["states"][-1]
    pitch = 1.3
    q = s.data.qpos.at[0, 3:7].set(jnp.array([np.cos(pitch / 2), 0.0, np.sin(pitch / 2), 0.0]))
    qvel = s.data.qvel.at[1, 7].set(jnp.nan)
    info = dict(s.info, step=s.info["step"].at[I_FLAT].set(env.cfg.episode_length - 1))
    s = s.replace(data=s.data.replace(qpos=q, qvel=qvel), info=info)
    n = batch["step"](s, batch["planner"](jnp.nan_to_num(s.obs)))
    done = np.asarray(n.done)
    nan = np.asarray(n.metrics["nan_terminations"])
    assert done[0] == 1.0 and float(n.metrics["terminated"][0]) == 1.0
    assert done[1] == 1.0 and nan[1] == 1.0
    assert np.all(np.isfinite(np.asarray(n.obs[1]))) and np.isfinite(float(n.reward[1]))
    assert done[I_FLAT] == 1.0 and float(n.info["truncation"][I_FLAT]) == 1.0
    others = [i for i in range(len(done)) if i not in (0, 1, I_FLAT, I_CLIP)]
    assert np.all(nan[[0] + others] == 0.0)
    assert np.all(done[others] == 0.0)
    assert np.all(np.isfinite(np.asarray(n.data.qpos)[others]))


def test_planner_steps_to_the_swing_side(env, batch):
    s = batch["states"][0]
    a = np.asarray(batch["planner"](s.obs))
    stance = np.asarray(s.info["gait"].phase.stance)
    # stance 0 (left) -> the right foot swings -> lands to the right of the base (p_Y < 0)
    np.testing.assert_array_equal(np.sign(a[:, 1]), np.where(stance == 0, -1.0, 1.0))


def test_random_reset_draws_families_and_terrains(env):
    """What LocoEnv.reset does (sample_terrain, then reset_on_terrain on the other half of the
    key): families from the training mix, a new terrain per env, and the feet resting on it. The
    reset runs through the shared env's compiled batch of 8, so only the sampler compiles here."""
    keys = jax.random.split(jax.random.PRNGKey(0), 8)
    kt, kr = jax.vmap(jax.random.split, out_axes=1)(keys)
    heights, fam = jax.jit(jax.vmap(env.sample_terrain))(kt)
    s = env.batched_reset_on_terrain(kr, heights, fam)
    fams = np.asarray(s.info["family"])
    assert set(fams.tolist()) <= {T.family_id(f) for f in FAMS} and len(set(fams.tolist())) >= 2
    h = np.asarray(s.info["heights"])
    assert all(not np.array_equal(h[i], h[i + 1]) for i in range(len(h) - 1))
    assert s.obs.shape == (8, env.obs_size)
    # feet rest on the terrain: the lowest foot sphere touches the ground under it
    z = np.asarray(s.data.site_xpos[:, env.foot_sites, 2]).min(axis=1)
    ground = np.asarray(jax.vmap(lambda hh, p: hmap.sample_points(hh, env.tcfg, p))(
        s.info["heights"], s.data.site_xpos[:, env.foot_sites, :2])).min(axis=1)
    assert np.all(z > ground - 0.05) and np.all(z < ground + 0.3) and np.isfinite(np.asarray(s.obs)).all()


def test_qp_tick_settings_used_on_the_first_ms_only(env, batch):
    """EnvConfig.qp_tick: the first ms after a policy tick solves with its settings (the default:
    150 iterations and OSQP's full equilibration, control.tsid.tick_qp_settings), the other 29 with
    `qp`. The fixture's env has the default; against the same env without the tick solve (None),
    the step stays finite and the flat env's policy-step mean QP residual (qp/prim_res) drops.
    The env's first step already ran the tick solve, so one more env compiles here."""
    s0, a0, s_tick = batch["states"][1], batch["actions"][1], batch["states"][2]
    e = LocoEnv(dataclasses.replace(env.cfg, qp_tick=None))
    s_none = jax.jit(jax.vmap(e.step))(s0, a0)
    assert np.isfinite(np.asarray(s_tick.data.qpos)).all() and np.isfinite(np.asarray(s_none.data.qpos)).all()
    res = {k: float(v.metrics["qp/prim_res"][I_FLAT]) for k, v in (("tick", s_tick), ("none", s_none))}
    assert res["tick"] < 0.8 * res["none"], res
    # both are the same physics otherwise: the flat env ends where it did, up to the QP's accuracy
    np.testing.assert_allclose(np.asarray(s_tick.data.qpos[I_FLAT]), np.asarray(s_none.data.qpos[I_FLAT]), atol=1e-2)


def test_tick_solve_routes_by_first_ms(env, batch):
    """TickSolve(settings, first) in the controller: a lax.cond on `first` around the QP solve only
    (LocoEnv.step), which runs the tick settings where first and `qp` elsewhere. Checked with a
    recording solve (TSIDController.solve_fn) that returns the iteration budget it was given."""
    from mjx_loco.env import TickSolve, TSIDController

    c = TSIDController(env.cfg, env.m, env.info)
    c.solve_fn = lambda P, q, A, l, u, warm=None, settings=None: warm.replace(
        prim_res=jnp.full_like(warm.prim_res, settings.iters))
    s = jax.tree.map(lambda x: x[I_FLAT], batch["states"][1])
    mx = env.model_for(s.info["heights"])
    refs = env._references(s.info["gait"], jnp.zeros(3))
    run = jax.jit(lambda first: c(mx, s.data, refs, s.info["ctrl"], TickSolve(env.cfg.qp_tick, first))[1].prim_res)
    assert env.cfg.qp_tick.iters != env.cfg.qp.iters
    assert float(run(jnp.array(True))) == env.cfg.qp_tick.iters
    assert float(run(jnp.array(False))) == env.cfg.qp.iters


def test_with_qp_keeps_the_tick_solve_in_step():
    """EnvConfig.with_qp: the tick solve follows `qp` (backend, ...) except for its iterations;
    tick_iters=0 drops it; bad values are one-line UsageErrors."""
    c = EnvConfig()
    assert c.qp_tick is not None and c.qp_tick.iters > c.qp.iters   # the default (see EnvConfig.qp_tick)
    d = c.with_qp(iters=40, backend="pallas")
    assert d.qp.iters == 40 and d.qp.backend == "pallas"
    assert d.qp_tick.backend == "pallas" and d.qp_tick.iters == c.qp_tick.iters
    assert d.qp_tick == dataclasses.replace(d.qp, iters=c.qp_tick.iters)
    # ... and for its equilibration: with the controller's warm-started scaling (the default), the
    # tick solve runs OSQP's full one (control.tsid.tick_qp_settings); without it, the same as qp
    assert (c.qp.warm_scaling, c.qp_tick.warm_scaling, c.qp_tick.scaling) == (True, False, 10)
    e = c.with_qp(ruiz=3, warm_scaling=False, triangular="blocked", loop="pallas")
    assert e.qp_tick == dataclasses.replace(e.qp, iters=c.qp_tick.iters) and e.qp_tick.scaling == 3
    assert c.with_qp(tick_iters=0).qp_tick is None
    assert c.with_qp(tick_iters=0).with_qp(tick_iters=120).qp_tick.iters == 120
    g = c.with_qp(warps=4, matvec="einsum")       # --qp-warps / --qp-matvec: both solves
    assert (g.qp.pallas_warps, g.qp_tick.pallas_warps, g.qp_tick.matvec) == (4, 4, "einsum")
    h = c.with_qp(eq_rows=14)                     # --qp-eq-rows: both solves (LocoEnv checks the count)
    assert (h.qp.eq_rows, h.qp_tick.eq_rows, c.qp.eq_rows) == (14, 14, 0)
    for kw, msg in (({"iters": -1}, "qp iters -1 must be"), ({"tick_iters": -2}, "qp tick iters -2 must be"),
                    ({"eq_rows": -1}, "qp eq_rows -1 must be an int >= 0"),
                    ({"backend": "cuda"}, "qp backend 'cuda'; allowed"),
                    ({"loop": "lanes"}, "QPSettings.loop='lanes'; allowed: xla, pallas, auto$")):
        with pytest.raises(UsageError, match=msg):
            c.with_qp(**kw)


def test_eq_rows_past_the_leading_equalities_is_an_error(env):
    """QPSettings.eq_rows would read an inequality row's l as its right-hand side: the controller
    refuses more than TSIDModel.eq_rows (14 on the closed chain's single-stance soft QP)."""
    from mjx_loco import robot
    from mjx_loco.env import TSIDController
    info = robot.robot_info(env.m)
    assert TSIDController(env.cfg.with_qp(eq_rows=14), env.m, info).qp.eq_rows == 14
    with pytest.raises(UsageError, match=r"EnvConfig.qp.eq_rows=15: this QP has 14 leading equality rows of full "
                                         r"rank \(TSIDModel.eq_rows\); allowed 0..14"):
        TSIDController(env.cfg.with_qp(eq_rows=15), env.m, info)


def test_residual_trace_row_groups_cover_the_qp(env):
    """experiments/residual_trace.py splits the QP rows by tsid.build_qp's groups: they must add up to
    the QP's rows in both contact modes and without the normal rows, and the hard mode's 12 contact
    rows sit after the dynamics. (EnvConfig.with_tsid builds the variants and checks them.)"""
    from experiments.residual_trace import TracingController

    for mode, normal in (("soft", True), ("hard", True), ("soft", False)):
        cfg = env.cfg.with_tsid(contact_mode=mode, normal_rows=normal)
        assert (cfg.tsid.contact_mode, cfg.tsid.normal_rows, cfg.tsid.w_contact) == (mode, normal, env.cfg.tsid.w_contact)
        c = TracingController(cfg, env.m, env.info)
        names = [g for g, _ in c.groups]
        assert sum(r for _, r in c.groups) == c.tm.rows(cfg.tsid)
        assert names[:2] == (["dynamics", "contact"] if mode == "hard" else ["dynamics", "loop"])
        assert cfg.tsid.single_stance and c.tm.force_points(cfg.tsid) == c.tm.n_points // 2   # the env's default
        assert dict(c.groups)["friction"] == 4 * c.tm.force_points(cfg.tsid)
        assert dict(c.groups)["normal"] == (c.tm.force_points(cfg.tsid) if normal else 0)
        assert set(c.metrics0()) >= {"trace/friction_tick", "trace/all_rest_max", "qp/prim_res"}
    with pytest.raises(UsageError, match="contact_mode='firm'"):
        env.cfg.with_tsid(contact_mode="firm")
