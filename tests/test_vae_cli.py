"""The VAE command lines: bad input is one `error: ...` line on stderr, exit 2, nothing created or
overwritten; a run resumes mid-way with --resume; the ablation skips finished runs and writes its
figures and claims. Most calls go through each module's `main(argv)` in this process (the same code
`python -m` runs, minus ~5 s of imports per call); two subprocesses check the real exit status."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mjx_loco.vae import ablation as A
from mjx_loco.vae import checkpoint as C
from mjx_loco.vae import main as V
from mjx_loco.vae import train

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    # session-wide: test_vae.py generates the same smoke dataset into the same place
    return str(tmp_path_factory.getbasetemp() / "vae_dataset_cache")


def _one_line_error(rc, err, *needles):
    assert rc == 2, (rc, err[-2000:])
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


def _call(capsys, fn, *args):
    capsys.readouterr()
    rc = fn([str(a) for a in args])
    out, err = capsys.readouterr()
    return rc, out, err


def _snapshot(d: Path) -> dict:
    return {p: p.read_bytes() for p in d.rglob("*") if p.is_file()}


BAD = [
    (["--preset", "nope"], ["unknown preset 'nope'", "default, smoke, paper"]),
    (["--preset", "smoke", "--families", "hills,lava"], ["unknown terrain 'lava'", "squared_steps"]),
    (["--preset", "smoke", "--latent", "0"], ["latent size m", "0"]),
    (["--preset", "smoke", "--latent", "-3"], ["latent size m", "-3"]),
    (["--preset", "smoke", "--history", "0"], ["history n", "0"]),
    (["--preset", "smoke", "--history", "4", "--out-maps", "3"], ["out_maps", "3"]),
    (["--preset", "smoke", "--batch-size", "241"], ["batch size 241", "240 samples"]),
    (["--preset", "smoke", "--maps-per-family", "30"], ["maps_per_family 30", "multiple"]),
    (["--preset", "smoke", "--latent", "abc"], ["--latent", "abc"]),
]


@pytest.mark.parametrize("existing", [False, True], ids=["fresh-dir", "existing-dir-resume"])
@pytest.mark.parametrize("args,needles", BAD, ids=[" ".join(a[-2:]) for a, _ in BAD])
def test_bad_input_is_one_line_exit_2_and_writes_nothing(capsys, cache, tmp_path, args, needles, existing):
    run = tmp_path / "run"
    extra = []
    if existing:  # an existing run dir (even with --resume) is left byte-for-byte as it was
        run.mkdir()
        (run / "keep.txt").write_text("x")
        extra = ["--resume"]
    # the ablation shares the common options and their checks (it has no --latent/--history/--out-maps)
    fns = [V.main] + ([A.main] if not {"--latent", "--history", "--out-maps"} & set(args) else [])
    for fn in fns:
        rc, _, err = _call(capsys, fn, *args, *extra, "--run", run, "--cache-dir", cache)
        _one_line_error(rc, err, *needles)
        if existing:
            assert _snapshot(run) == {run / "keep.txt": b"x"}
        else:
            assert not run.exists()


def test_exit_status_of_the_real_commands(tmp_path):
    """Through `python -m` in fresh processes: the exit code really is 2 and stderr one line."""
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    for module, args, needle in [("mjx_loco.vae.main", ["--preset", "nope", "--run", tmp_path / "r"], "unknown preset"),
                                 ("mjx_loco.vae.checkpoint", [tmp_path / "nope"], "not found")]:
        r = subprocess.run([sys.executable, "-m", module, *map(str, args)], cwd=REPO, env=env,
                           capture_output=True, text=True, timeout=300)
        _one_line_error(r.returncode, r.stderr, needle)
    assert not (tmp_path / "r").exists()


def test_checkpoint_cli_missing_empty_and_corrupt(capsys, tmp_path):
    _one_line_error(*_call(capsys, C.main, tmp_path / "nope")[::2], "not found")
    (tmp_path / "empty").mkdir()
    _one_line_error(*_call(capsys, C.main, tmp_path / "empty")[::2], "no checkpoint")
    step = tmp_path / "bad" / "checkpoints" / "5" / "meta"
    step.mkdir(parents=True)
    (step / "metadata").write_text("{not json")
    _one_line_error(*_call(capsys, C.main, tmp_path / "bad")[::2], "corrupt checkpoint")


def test_train_resume_and_refusals(capsys, cache, tmp_path):
    """Train 1 epoch; an existing run dir is refused untouched without --resume/--force;
    --resume --epochs 2 continues at epoch 2 keeping epoch 1; a damaged checkpoint is refused,
    both by the checkpoint CLI and by --resume, and nothing is overwritten."""
    run = tmp_path / "run"
    rc, out, err = _call(capsys, V.main, "--preset", "smoke", "--epochs", "1", "--run", run, "--cache-dir", cache)
    assert rc == 0, err[-3000:]
    assert "ETA" in out
    m1 = json.loads((run / "metrics.json").read_text())
    assert [e["epoch"] for e in m1["epochs"]] == [1]
    before = _snapshot(run)

    _one_line_error(*_call(capsys, V.main, "--preset", "smoke", "--run", run, "--cache-dir", cache)[::2],
                    "exists", "--resume", "--force")
    assert _snapshot(run) == before
    # a different architecture cannot be resumed into the same run
    _one_line_error(*_call(capsys, V.main, "--latent", "8", "--resume", "--run", run, "--cache-dir", cache)[::2],
                    "different config")
    assert _snapshot(run) == before

    rc, out, err = _call(capsys, V.main, "--resume", "--epochs", "2", "--run", run, "--cache-dir", cache)
    assert rc == 0, err[-3000:]
    assert "resuming L16 from epoch 1" in out
    m2 = json.loads((run / "metrics.json").read_text())
    assert [e["epoch"] for e in m2["epochs"]] == [1, 2] and m2["finished"]
    assert m2["epochs"][0] == m1["epochs"][0]
    rc, out, err = _call(capsys, C.main, run)
    assert rc == 0 and "epoch 2" in out, err

    for f in (run / "checkpoints" / "2" / "params").rglob("*"):
        if f.is_file() and f.parent.name == "d":
            f.write_bytes(f.read_bytes()[:10])
    damaged = _snapshot(run)
    _one_line_error(*_call(capsys, C.main, run)[::2], "corrupt checkpoint", "checksum")
    _one_line_error(*_call(capsys, V.main, "--resume", "--epochs", "3", "--run", run, "--cache-dir", cache)[::2],
                    "corrupt checkpoint")
    assert _snapshot(run) == damaged


def test_ablation_refuses_existing_dir_and_bad_group(capsys, cache, tmp_path):
    run = tmp_path / "abl"
    run.mkdir()
    (run / "keep.txt").write_text("x")
    _one_line_error(*_call(capsys, A.main, "--preset", "smoke", "--run", run, "--cache-dir", cache)[::2], "exists")
    assert _snapshot(run) == {run / "keep.txt": b"x"}
    _one_line_error(*_call(capsys, A.main, "--preset", "smoke", "--group", "nope", "--run", tmp_path / "x",
                           "--cache-dir", cache)[::2], "unknown group 'nope'")
    assert not (tmp_path / "x").exists()


def test_ablation_shares_data_skips_finished_runs_and_checks_claims(capsys, cache, tmp_path):
    """Two latent sizes at the smoke preset, 1 epoch: per-run dirs, figures (small PNGs), tables,
    claims; a second call with resume retrains nothing and gives the same table."""
    cfg = train.preset("smoke", {"epochs": 1, "cache_dir": cache})
    runs = [{"name": "m16", "group": "latent", "overrides": {"vae.latent": 16}},
            {"name": "m4", "group": "latent", "overrides": {"vae.latent": 4}}]
    out = tmp_path / "abl"
    out.mkdir()
    res = A.run_ablation(cfg, out, runs=runs, tsne_points=60, docs=tmp_path / "docs")
    assert [r["name"] for r in res["rows"]] == ["m4", "m16"]  # table in experiments' order
    for name in ("m4", "m16"):
        assert json.loads((out / name / "metrics.json").read_text())["finished"]
        st = json.loads((out / name / "latent_stats.json").read_text())
        assert 0.0 <= st["knn"]["accuracy"] <= 1.0 and set(st["knn"]["per_family"]) == set(train.FAMILIES)
    for f in ("fig5_latent_recon.png", "fig5_latent_loss.png", "fig6_tsne.png"):
        data = (out / f).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) < 150_000, (f, len(data))
    table = (out / "results.md").read_text()
    assert "| L4 | 4 | 1 |" in table and "| L16 | 16 | 1 |" in table
    summ = json.loads((out / "summary.json").read_text())
    assert summ["claims"] == []  # 2 of 7 sizes: no claim of Fig. 5/6 can be decided, none is made up
    assert {p.name for p in (tmp_path / "docs").iterdir()} >= {"vae_ablation_fig6_tsne.png", "vae_ablation_summary.md",
                                                               "vae_ablation_reconstructions_m16.png"}
    rep = json.loads((out / "ablation.json").read_text())
    assert set(rep["runs"]) == {"m16", "m4"}

    mtime = (out / "m4" / "metrics.json").stat().st_mtime_ns
    capsys.readouterr()
    res2 = A.run_ablation(cfg, out, runs=runs, resume=True, tsne_points=60)
    assert capsys.readouterr().out.count("finished earlier, skipped") == 2
    assert (out / "m4" / "metrics.json").stat().st_mtime_ns == mtime
    assert (out / "results.md").read_text() == table
    assert [r["knn_accuracy"] for r in res2["rows"]] == [r["knn_accuracy"] for r in res["rows"]]
    assert len(json.loads((out / "ablation.json").read_text())["calls"]) == 2


def test_claims_are_decided_from_the_numbers():
    """check_claims on made-up rows shaped like the paper's Fig. 5/6 findings, then on rows that contradict them."""
    fams = list(train.FAMILIES)

    def rows(rec, knn, sil, worst):
        out = []
        for m in (4, 8, 16, 32, 64, 128, 256):
            per = {f: knn[m] for f in fams}
            per[worst] = knn[m] - 0.2 if m == 4 else knn[m]
            out.append({"group": "latent", "latent": m, "history": 1, "out_maps": 1, "heldout_recon": rec[m],
                        "knn_accuracy": knn[m], "knn_per_family": per, "silhouette": sil[m],
                        "silhouette_per_family": {f: sil[m] for f in fams}})
        return out

    rec = {4: 0.30, 8: 0.20, 16: 0.10, 32: 0.06, 64: 0.055, 128: 0.05, 256: 0.052}
    knn = {4: 0.5, 8: 0.7, 16: 0.9, 32: 0.92, 64: 0.93, 128: 0.93, 256: 0.92}
    sil = {m: v - 0.5 for m, v in knn.items()}
    c = A.check_claims(rows(rec, knn, sil, "squared_steps"))
    assert [x["holds"] for x in c] == [True, True, True, True, True], c
    assert c[0]["numbers"]["best_m"] == 128
    bad_rec = {4: 0.06, 8: 0.07, 16: 0.10, 32: 0.06, 64: 0.08, 128: 0.09, 256: 0.1}
    bad_knn = {m: 0.9 for m in knn}
    c = A.check_claims(rows(bad_rec, bad_knn, {m: 0.1 for m in knn}, "hills"))
    assert [x["holds"] for x in c] == [False, False, False, False, False], c
    assert np.isclose(c[2]["numbers"]["ratio_m4"], 0.6)
