"""Host helpers: run directories refuse to overwrite, config overrides reject unknown names."""
import dataclasses
import io

import pytest

from mjx_loco.common import (Progress, UsageError, cli_main, config_from_dict, config_to_dict,
                             prepare_run_dir, replace_config)


def test_existing_run_dir_needs_resume_or_force(tmp_path):
    run = tmp_path / "run"
    prepare_run_dir(run)
    (run / "metrics.json").write_text("keep me")
    with pytest.raises(UsageError, match="--resume"):
        prepare_run_dir(run)
    assert (run / "metrics.json").read_text() == "keep me"
    prepare_run_dir(run, resume=True)
    assert (run / "metrics.json").read_text() == "keep me"
    prepare_run_dir(run, force=True)
    assert not (run / "metrics.json").exists()
    with pytest.raises(UsageError):
        prepare_run_dir(run, resume=True, force=True)


@dataclasses.dataclass(frozen=True)
class _Inner:
    a: int = 1
    shape: tuple = (20, 40)


@dataclasses.dataclass(frozen=True)
class _Outer:
    inner: _Inner = _Inner()
    lr: float = 1e-3


def test_config_overrides_and_roundtrip():
    cfg = replace_config(_Outer(), {"lr": 0.1, "inner.a": 5})
    assert cfg.lr == 0.1 and cfg.inner.a == 5
    with pytest.raises(UsageError, match="unknown config field 'nope'"):
        replace_config(_Outer(), {"nope": 1})
    back = config_from_dict(_Outer, config_to_dict(cfg))
    assert back == cfg and isinstance(back.inner.shape, tuple)


def test_cli_main_turns_usage_error_into_exit_2(capsys):
    def main(argv):
        raise UsageError("bad value 'x'; allowed: a, b")

    assert cli_main(main)([]) == 2
    err = capsys.readouterr().err
    assert err.strip() == "error: bad value 'x'; allowed: a, b"


def test_progress_prints_eta():
    buf = io.StringIO()
    p = Progress(10, "epoch", every_s=0.0, stream=buf)
    p.update(5)
    assert "epoch 5/10" in buf.getvalue() and "ETA" in buf.getvalue()
