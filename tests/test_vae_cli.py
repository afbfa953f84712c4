"""The VAE command lines in subprocesses: bad input is one `error: ...` line on stderr, exit 2,
nothing overwritten; a killed run resumes mid-way with --resume."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    e = dict(os.environ)
    # compile once for the whole module's subprocesses (same shapes, same programs)
    e["JAX_COMPILATION_CACHE_DIR"] = str(tmp_path_factory.mktemp("jax_cache"))
    e["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
    e["JAX_PLATFORMS"] = "cpu"
    return e


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return str(tmp_path_factory.mktemp("vae_cli_cache"))


def _run(env, *args, module="mjx_loco.vae.main", timeout=600):
    return subprocess.run([sys.executable, "-m", module, *map(str, args)], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=timeout)


def _one_line_error(r, *needles):
    assert r.returncode == 2, (r.returncode, r.stdout[-1000:], r.stderr[-2000:])
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), r.stderr
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


@pytest.mark.parametrize("args,needles", [
    (["--preset", "nope"], ["unknown preset 'nope'", "default, smoke, paper"]),
    (["--preset", "smoke", "--latent", "0"], ["latent size m", "0"]),
    (["--preset", "smoke", "--history", "0"], ["history n", "0"]),
    (["--preset", "smoke", "--history", "4", "--out-maps", "3"], ["out_maps", "3"]),
    (["--preset", "smoke", "--batch-size", "241"], ["batch size 241", "240 samples"]),
    (["--preset", "smoke", "--maps-per-family", "30"], ["maps_per_family 30", "multiple"]),
    (["--preset", "smoke", "--latent", "abc"], ["--latent", "abc"]),
])
def test_bad_input_is_one_line_exit_2_and_writes_nothing(env, cache, tmp_path, args, needles):
    run = tmp_path / "run"
    r = _run(env, *args, "--run", run, "--cache-dir", cache)
    _one_line_error(r, *needles)
    assert not run.exists()


def test_checkpoint_cli_missing_and_corrupt(env, tmp_path):
    _one_line_error(_run(env, tmp_path / "nope", module="mjx_loco.vae.checkpoint"), "not found")
    step = tmp_path / "bad" / "checkpoints" / "5" / "meta"
    step.mkdir(parents=True)
    (step / "metadata").write_text("{not json")
    _one_line_error(_run(env, tmp_path / "bad", module="mjx_loco.vae.checkpoint"), "corrupt checkpoint")


def test_train_resume_and_refusals(env, cache, tmp_path):
    """Train 1 epoch; an existing run dir is refused untouched without --resume/--force;
    --resume --epochs 2 continues at epoch 2 keeping epoch 1; a damaged checkpoint is refused."""
    run = tmp_path / "run"
    r = _run(env, "--preset", "smoke", "--epochs", "1", "--run", run, "--cache-dir", cache)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "ETA" in r.stdout
    m1 = json.loads((run / "metrics.json").read_text())
    assert [e["epoch"] for e in m1["epochs"]] == [1]
    before = {p: p.read_bytes() for p in run.rglob("*") if p.is_file()}

    _one_line_error(_run(env, "--preset", "smoke", "--run", run, "--cache-dir", cache), "exists", "--resume", "--force")
    assert {p: p.read_bytes() for p in run.rglob("*") if p.is_file()} == before
    # a different architecture cannot be resumed into the same run
    _one_line_error(_run(env, "--latent", "8", "--resume", "--run", run, "--cache-dir", cache), "different config")
    assert {p: p.read_bytes() for p in run.rglob("*") if p.is_file()} == before

    r = _run(env, "--resume", "--epochs", "2", "--run", run, "--cache-dir", cache)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "resuming L16 from epoch 1" in r.stdout
    m2 = json.loads((run / "metrics.json").read_text())
    assert [e["epoch"] for e in m2["epochs"]] == [1, 2] and m2["finished"]
    assert m2["epochs"][0] == m1["epochs"][0]
    r = _run(env, str(run), module="mjx_loco.vae.checkpoint")
    assert r.returncode == 0 and "epoch 2" in r.stdout, r.stderr

    for f in (run / "checkpoints" / "2" / "params").rglob("*"):
        if f.is_file() and f.parent.name == "d":
            f.write_bytes(f.read_bytes()[:10])
    _one_line_error(_run(env, str(run), module="mjx_loco.vae.checkpoint"), "corrupt checkpoint", "checksum")
    _one_line_error(_run(env, "--resume", "--epochs", "3", "--run", run, "--cache-dir", cache), "corrupt checkpoint")


def test_ablation_cli_refuses_existing_dir_and_bad_group(env, cache, tmp_path):
    run = tmp_path / "abl"
    run.mkdir()
    (run / "keep.txt").write_text("x")
    _one_line_error(_run(env, "--preset", "smoke", "--run", run, "--cache-dir", cache, module="mjx_loco.vae.ablation"),
                    "exists")
    assert (run / "keep.txt").read_text() == "x" and len(list(run.iterdir())) == 1
    _one_line_error(_run(env, "--preset", "smoke", "--group", "nope", "--run", tmp_path / "x", "--cache-dir", cache,
                         module="mjx_loco.vae.ablation"), "unknown group 'nope'")
    assert not (tmp_path / "x").exists()
