"""`python -m mjx_loco.bench.env` (or, with --bench qp, `mjx_loco.bench.qp`) with the controller's QP
settings changed, for an A/B of a QPSettings variant on one warm machine without editing
control/tsid.py.

    python experiments/env_variant.py --variant factor_gemms=pallas_x3 -- --envs 4096 --breakdown-envs 0 --no-compare

`--variant` takes experiments/warm_gap.py's form (field=value[+field=value]: string fields, bool
ones as true / false, int ones as integers). Why a wrapper and not a bench.env flag: EnvConfig's QP settings are
defaults made from control.tsid.controller_qp_settings when mjx_loco.env is imported, so the
variant must be in place before that import; this script wraps the function first, then runs
bench.env's own main on the remaining arguments. Without --variant it runs bench.env unchanged
(the A side of the A/B).
"""
from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def main(argv=None):
    argv = list(sys.argv[1:] if argv is None else argv)
    rest = []
    if "--" in argv:
        i = argv.index("--")
        argv, rest = argv[:i], argv[i + 1:]
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--variant", default=None, help="field=value[+field=value] of QPSettings (warm_gap's form)")
    ap.add_argument("--bench", default="env", choices=("env", "qp"),
                    help="which benchmark runs on the remaining arguments: mjx_loco.bench.env (default) or "
                         "mjx_loco.bench.qp (its warm rows take controller_qp_settings too)")
    a = ap.parse_args(argv)
    if "mjx_loco.env" in sys.modules:
        raise SystemExit("env_variant: mjx_loco.env was imported before the variant could be applied")
    from experiments.warm_gap import parse_variant
    from mjx_loco.control import tsid
    from mjx_loco.qp import admm
    kw = parse_variant(a.variant)
    if kw:
        base = tsid.controller_qp_settings
        try:
            base(**kw).validate()
        except admm.UsageError as e:
            raise SystemExit(f"--variant {a.variant!r}: {e}") from None

        def patched(iters: int = 50, **k):
            for f, v in kw.items():
                k.setdefault(f, v)
            return base(iters, **k)
        tsid.controller_qp_settings = patched
        print(f"env_variant: controller_qp_settings with {kw}", flush=True)
    if a.bench == "qp":
        from mjx_loco.bench import qp as bench_qp
        return bench_qp.main(rest)
    from mjx_loco.bench import env as bench_env
    from mjx_loco import env as env_mod
    got = env_mod.EnvConfig().qp
    for f, v in kw.items():
        if getattr(got, f) != v:
            raise SystemExit(f"env_variant: EnvConfig().qp.{f} is {getattr(got, f)!r}, not {v!r}")
    return bench_env.main(rest)


if __name__ == "__main__":
    raise SystemExit(main())
