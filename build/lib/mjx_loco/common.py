"""Small host-side helpers shared by the command-line entry points.

Everything here runs outside jit: run directories, one-line usage errors,
progress with an ETA, and dataclass config overrides.
"""
from __future__ import annotations

import dataclasses
import json
import shutil
import sys
import time
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence, TypeVar

T = TypeVar("T")


class UsageError(ValueError):
    """Bad user input. Entry points print it as one line and exit with status 2."""


def check(cond: bool, msg: str) -> None:
    """Raise UsageError(msg) unless cond. `msg` names the bad value and what is allowed."""
    if not cond:
        raise UsageError(msg)


def choice(name: str, value: str, allowed: Sequence[str]) -> str:
    check(value in allowed, f"unknown {name} {value!r}; allowed: {', '.join(allowed)}")
    return value


def cli_main(fn: Callable[[Sequence[str] | None], Any]) -> Callable[[Sequence[str] | None], int]:
    """Wrap an argv-taking main so that UsageError becomes `error: ...` and exit code 2."""

    def wrapped(argv: Sequence[str] | None = None) -> int:
        try:
            fn(argv)
        except UsageError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        return 0

    return wrapped


def prepare_run_dir(path: str | Path, *, resume: bool = False, force: bool = False) -> Path:
    """Create a run directory, refusing to overwrite one silently.

    An existing non-empty directory needs `resume` (keep and continue) or `force`
    (delete and start again). Checked before any work starts, so a refused run
    writes nothing.
    """
    p = Path(path)
    check(not (resume and force), "--resume and --force exclude each other; pass one")
    if p.exists() and not p.is_dir():
        raise UsageError(f"run path {str(p)!r} exists and is not a directory")
    if p.exists() and any(p.iterdir()):
        if force:
            shutil.rmtree(p)
        elif not resume:
            raise UsageError(f"run directory {str(p)!r} exists; pass --resume to continue it or --force to overwrite it")
    p.mkdir(parents=True, exist_ok=True)
    return p


def config_to_dict(cfg: Any) -> dict:
    """Dataclass (possibly nested) to a JSON-able dict."""
    return json.loads(json.dumps(dataclasses.asdict(cfg), default=_json_default))


def _json_default(o):
    if isinstance(o, Path):
        return str(o)
    if isinstance(o, tuple):
        return list(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def replace_config(cfg: T, overrides: Mapping[str, Any] | None) -> T:
    """`dataclasses.replace` with nested keys ("vae.latent") and a clear error on unknown names."""
    if not overrides:
        return cfg
    flat: dict[str, Any] = {}
    nested: dict[str, dict[str, Any]] = {}
    for key, value in overrides.items():
        head, _, rest = key.partition(".")
        if rest:
            nested.setdefault(head, {})[rest] = value
        else:
            flat[head] = value
    names = {f.name for f in dataclasses.fields(cfg)}  # type: ignore[arg-type]
    for k in list(flat) + list(nested):
        check(k in names, f"unknown config field {k!r} for {type(cfg).__name__}; allowed: {', '.join(sorted(names))}")
    for k, sub in nested.items():
        flat[k] = replace_config(getattr(cfg, k), sub)
    return dataclasses.replace(cfg, **flat)  # type: ignore[type-var]


def config_from_dict(cls: type[T], d: Mapping[str, Any]) -> T:
    """Inverse of config_to_dict for (nested) frozen dataclasses; tuples restored from lists."""
    kwargs = {}
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        if f.name not in d:
            continue
        v = d[f.name]
        ft = f.type if not isinstance(f.type, str) else None
        default = f.default if f.default is not dataclasses.MISSING else (
            f.default_factory() if f.default_factory is not dataclasses.MISSING else None)  # type: ignore[misc]
        if dataclasses.is_dataclass(default) and isinstance(v, Mapping):
            v = config_from_dict(type(default), v)
        elif isinstance(default, tuple) and isinstance(v, list):
            v = tuple(v)
        del ft
        kwargs[f.name] = v
    return cls(**kwargs)


class Progress:
    """Prints `label  i/n  xx%  elapsed  ETA` lines at most every `every_s` seconds."""

    def __init__(self, total: int, label: str = "", every_s: float = 5.0, stream=None):
        self.total, self.label, self.every_s = max(int(total), 1), label, every_s
        self.stream = stream or sys.stdout
        self.t0 = time.perf_counter()
        self._last = -1e9

    def update(self, done: int, extra: str = "", force: bool = False) -> None:
        now = time.perf_counter()
        if not force and now - self._last < self.every_s and done < self.total:
            return
        self._last = now
        el = now - self.t0
        eta = el / done * (self.total - done) if done > 0 else float("nan")
        print(f"{self.label} {done}/{self.total} {100 * done / self.total:5.1f}% "
              f"elapsed {_fmt(el)} ETA {_fmt(eta)} {extra}".rstrip(), file=self.stream, flush=True)


def _fmt(s: float) -> str:
    if s != s:  # NaN
        return "?"
    s = int(round(s))
    return f"{s // 3600:d}:{s // 60 % 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60:d}:{s % 60:02d}"


def write_json(path: str | Path, obj: Any) -> None:
    """Atomic JSON write (tmp file + rename) so a killed run never leaves half a file."""
    p = Path(path)
    tmp = p.with_suffix(p.suffix + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2, default=_json_default))
    tmp.replace(p)
