"""The robot walks (issue section 5) before any learning: the heuristic LIP/Raibert planner
(mjx_loco.planner) drives the env's action interface over the 1 kHz TSID (one warm-started QP per
millisecond), on flat ground at the paper's 0.5 m/s evaluation command.

Runs the walk demo's library call (mjx_loco.walk_demo.run_walk) on a few randomised envs for a few
seconds of simulated time, so it also checks what walk.json reports. It can fail: a robot that
stands still, shuffles, falls or drifts off the command speed does.
"""
import numpy as np
import pytest

from mjx_loco import walk_demo as W

SPEED = 0.5
STEPS = 80           # policy steps at 33 Hz: 2.4 s, about 6 touchdowns (T = 0.4 s)
ENVS = 8             # = tests/test_env.py's batch, so the shared env's programs are reused


@pytest.fixture(scope="module")
def result(tmp_path_factory, shared_env):
    """8 flat envs on the session's shared env (tests/conftest.py): its batched reset and step at
    this batch size are the programs tests/test_env.py compiled, so nothing big compiles here."""
    assert shared_env.cfg.vx_range == (SPEED, SPEED)
    cfg = W.WalkConfig(flat_envs=ENVS, envs_per_family=0, steps=STEPS, chunk=STEPS // 2, speed=SPEED,
                       families=(W.FLAT,), seed=1)
    out = tmp_path_factory.mktemp("walk") / "walk.json"
    res = W.run_walk(cfg, out_path=out, log=lambda *a: None, env=shared_env)
    assert out.exists()
    return res


def test_walk_refuses_an_env_with_another_command(shared_env):
    from mjx_loco.common import UsageError
    with pytest.raises(UsageError, match=r"command ranges vx \(0.5, 0.5\) .* for a walk at 0.3 m/s"):
        W.run_walk(W.WalkConfig(flat_envs=2, envs_per_family=0, steps=5, speed=0.3, families=(W.FLAT,)),
                   env=shared_env, log=lambda *a: None)


def test_flat_walk_survives_and_tracks_command(result):
    r = result["families"][W.FLAT]
    assert result["complete"] and abs(r["horizon_s"] - STEPS * 0.03) < 1e-6
    assert r["envs"] == ENVS
    assert r["success_rate"] == 1.0, r             # no fall, tilt or NaN in 2.4 s
    assert r["nan_terminations"] == 0
    # it steps (stance/swing switches at touchdown, 0.4 s steps), it does not shuffle in place
    assert r["mean_touchdowns"] >= 5, r
    # forward speed: whole horizon (from rest) and steady part (last 2/3) near the command
    assert abs(r["steady_speed"] - SPEED) < 0.1, r
    assert abs(r["mean_speed"] - SPEED) < 0.15, r


def test_flat_walk_qp_residuals_small(result):
    # the warm-started controller QP (its iteration budget) stays accurate in closed loop
    r = result["families"][W.FLAT]
    assert np.isfinite(r["qp_prim_res_mean"]) and r["qp_prim_res_mean"] < 5e-3, r
    assert r["qp_not_converged_frac"] < 0.3, r


@pytest.mark.parametrize("argv, needle", [
    (["--contact-mode", "bogus"], "--contact-mode 'bogus'; allowed: hard, soft"),
    (["--qp-backend", "cuda"], "--qp-backend 'cuda'; allowed: xla, pallas, auto"),
    (["--qp-backend", "pallas", "--qp-warm-scaling"], "qp warm scaling is XLA-only; got backend 'pallas'"),
    (["--qp-ruiz", "-1"], "qp ruiz steps -1 must be an int >= 0"),
    (["--preset", "huge"], "unknown preset 'huge'"),
    (["--families", "flat,lava"], "unknown family 'lava'"),
])
def test_walk_demo_cli_refuses_bad_input(tmp_path, capsys, argv, needle):
    """Bad input: one line naming the value and what is allowed, exit code 2, no run dir written."""
    run = tmp_path / "run"
    rc = W.cli_main(W.main)(argv + ["--run", str(run)])
    err = capsys.readouterr().err
    assert rc == 2 and needle in err and err.count("\n") == 1, err
    assert not run.exists()


def test_walk_demo_cli_chain_flags_exclusive(tmp_path):
    with pytest.raises(SystemExit) as e:
        W.main(["--closed-chain", "--open-chain", "--run", str(tmp_path / "run")])
    assert e.value.code == 2
