"""Latent-size and history ablation of the CNN-VAE (paper Fig. 5, 6, 7; `make ablate-vae`).

    python -m mjx_loco.vae.ablation --preset {default,smoke,paper} [--run DIR] [--resume | --force]
        [--group all|latent|history|beta] [--epochs E] [--maps-per-family K] [--tsne-points P]

The runs are the overrides in experiments/vae_ablation.py: m in {4..256} on single maps, and
the 4x4 (n-to-n) and 4x1 (n-to-1) history variants with m in {32, 64, 128}. The dataset is
generated (or read from its cache) once and shared. Each run trains in DIR/<name>/ and is
skipped when finished, and resumed from its checkpoint when not, so a killed ablation
continues where it stopped with --resume (also with another --group: the figures and
tables cover every finished run in DIR). Outputs in DIR/:

  fig5_latent_loss.png    total loss (eq. (4)) vs epoch per m, train and held-out, log y
  fig5_latent_recon.png   held-out reconstruction MSE vs epoch per m
  fig6_tsne.png           t-SNE of held-out mu per m, coloured by terrain type
  fig7_history_loss.png   loss vs epoch of the history variants
  fig_beta_recon.png      (--group beta) reconstruction vs epoch for beta in {1e-6..1e-3}, m in {4, 64}
  results.md, results.json   final held-out recon MSE / KL / total per run, t-SNE silhouettes
  summary.md              the table plus checks of the paper's claims with the numbers behind them
  ablation.json           per-run wall/compile/train times and the total
"""
from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from mjx_loco.common import check, choice, cli_main, prepare_run_dir, write_json
from mjx_loco.vae.main import ArgParser, add_common_args, build_config, common_overrides

GROUP_CHOICES = ("all", "latent", "history", "beta")


def runs_for(group: str) -> list[dict]:
    from experiments import vae_ablation as E

    return [r for r in E.RUNS if (group == "all" and r["group"] in ("latent", "history")) or r["group"] == group]


def _finished(sub: Path, epochs: int) -> bool:
    p = sub / "metrics.json"
    if not p.exists():
        return False
    try:
        m = json.loads(p.read_text())
    except json.JSONDecodeError:
        return False
    return bool(m.get("finished")) and len(m.get("epochs", [])) >= epochs


def _stratified(labels: np.ndarray, n: int, seed: int) -> np.ndarray:
    """About n indices with equal counts per label (sorted)."""
    rng = np.random.default_rng(seed)
    fams = np.unique(labels)
    per = max(1, n // len(fams))
    out = [rng.choice(np.flatnonzero(labels == f), min(per, int(np.sum(labels == f))), replace=False) for f in fams]
    return np.sort(np.concatenate(out))


def run_ablation(base_cfg, out: Path, *, group: str = "all", resume: bool = False, tsne_points: int = 2500,
                 dpi: int = 90) -> dict:
    from mjx_loco.common import replace_config
    from mjx_loco.vae import checkpoint as C
    from mjx_loco.vae import figures
    from mjx_loco.vae import train

    choice("group", group, GROUP_CHOICES)
    runs = runs_for(group)
    cfgs = {r["name"]: replace_config(base_cfg, r["overrides"]).validate() for r in runs}
    for cfg in cfgs.values():
        train.check_sizes(cfg, *train.expected_sizes(cfg))
    t_all = time.perf_counter()
    report_path = out / "ablation.json"
    report = json.loads(report_path.read_text()) if resume and report_path.exists() else {"runs": {}}
    report.update(preset=base_cfg.preset, group=group)

    t0 = time.perf_counter()
    train_ds, held_ds, info = train.load_dataset(base_cfg)  # once, shared by every run
    report["dataset_time_s"] = time.perf_counter() - t0
    data_by_n: dict[int, train.VAEData] = {}
    metrics: dict[str, dict] = {}
    for r in runs:
        name = r["name"]
        cfg = cfgs[name]
        sub = out / name
        if _finished(sub, cfg.epochs):
            print(f"[ablation] {name}: finished earlier, skipped", flush=True)
            metrics[name] = json.loads((sub / "metrics.json").read_text())
            continue
        n = cfg.vae.history
        if n not in data_by_n:
            data_by_n[n] = train.make_data(train_ds, held_ds, n, info)
        print(f"[ablation] {name}: training {cfg.vae.name} for {cfg.epochs} epochs", flush=True)
        t0 = time.perf_counter()
        m = train.train_and_evaluate(cfg, sub, resume=True, data=data_by_n[n])
        metrics[name] = m
        report["runs"][name] = {"wall_s": time.perf_counter() - t0, "compile_s": sum(m["compile_time_s"].values()),
                                "train_s": m["train_time_s"], "epochs": len(m["epochs"])}
        write_json(report_path, report)

    # ---- figures and tables over every finished run in DIR (also those of an earlier call with
    # another --group), redone on each call
    from experiments import vae_ablation as E

    done = []
    for r in E.RUNS:
        if r["name"] not in metrics and _finished(out / r["name"], base_cfg.epochs):
            metrics[r["name"]] = json.loads((out / r["name"] / "metrics.json").read_text())
        if r["name"] in metrics:
            done.append(r)
            cfgs.setdefault(r["name"], replace_config(base_cfg, r["overrides"]))
    runs = done
    latent_runs = [r["name"] for r in runs if r["group"] == "latent"]
    hist_runs = [r["name"] for r in runs if r["group"] == "history"]
    beta_runs = [r["name"] for r in runs if r["group"] == "beta"]
    label = {name: cfgs[name].vae.name for name in cfgs}
    label.update({n: f"β {cfgs[n].vae.beta:g} {cfgs[n].vae.name}" for n in beta_runs})
    files = []
    if latent_runs:
        lm = {label[n]: metrics[n] for n in latent_runs}
        files.append(figures.loss_curves(lm, out / "fig5_latent_loss.png", key="total", dpi=dpi,
                                         title=f"CNN-VAE loss vs latent size m (cf. Fig. 5), preset {base_cfg.preset}"))
        files.append(figures.loss_curves(lm, out / "fig5_latent_recon.png", key="recon", splits=("heldout",),
                                         dpi=dpi, title="held-out reconstruction MSE vs latent size m"))
    if hist_runs:
        hmx = {label[n]: metrics[n] for n in hist_runs}
        files.append(figures.loss_curves(hmx, out / "fig7_history_loss.png", key="total", dpi=dpi,
                                         title=f"history-aware CNN-VAEs (cf. Fig. 7), preset {base_cfg.preset}"))
    if beta_runs:
        files.append(figures.loss_curves({label[n]: metrics[n] for n in beta_runs}, out / "fig_beta_recon.png",
                                         key="recon", splits=("heldout", "train"), dpi=dpi,
                                         title="reconstruction MSE vs KL weight β (not in the paper)"))
    silhouettes = {}
    if latent_runs:
        t0 = time.perf_counter()
        d1 = data_by_n.get(1) or train.make_data(train_ds, held_ds, 1, info)
        idx = _stratified(d1.held.labels, tsne_points, base_cfg.seed)
        maps = d1.held.inputs(idx)
        latents = {}
        for name in latent_runs:
            vcfg, params = C.load(out / name)
            latents[f"m = {vcfg.latent}"] = np.asarray(C.encode(params, vcfg, maps))
        path, scores = figures.tsne(latents, d1.held.labels[idx], d1.families, out / "fig6_tsne.png",
                                    seed=base_cfg.seed, dpi=dpi)
        files.append(path)
        silhouettes = {name: scores.get(f"m = {cfgs[name].vae.latent}") for name in latent_runs}
        report["tsne_time_s"] = time.perf_counter() - t0
        report["tsne_points"] = int(len(idx))

    rows = []
    for r in runs:
        name, m = r["name"], metrics[r["name"]]
        f = m["final"]
        rows.append({"name": name, "label": label[name], "group": r["group"], "latent": m["latent"],
                     "history": m["history"], "out_maps": m["out_maps"], "epochs": len(m["epochs"]),
                     "heldout_total": f["heldout"]["total"], "heldout_recon": f["heldout"]["recon"],
                     "heldout_recon_mu": f["heldout"]["recon_mu"], "heldout_kl": f["heldout"]["kl"],
                     "heldout_recon_m2": f["heldout_recon_m2"], "train_total": f["train"]["total"],
                     "train_time_s": m["train_time_s"], "silhouette": (silhouettes.get(name) or {}).get("silhouette"),
                     "silhouette_per_family": (silhouettes.get(name) or {}).get("per_family")})
    report["calls_s"] = report.get("calls_s", []) + [time.perf_counter() - t_all]
    report["total_time_s"] = float(sum(report["calls_s"]))  # over every (resumed) call
    write_json(out / "results.json", {"preset": base_cfg.preset, "beta": base_cfg.vae.beta, "rows": rows})
    table = _table(rows)
    (out / "results.md").write_text(table + "\n")
    (out / "summary.md").write_text(_summary(base_cfg, rows, table, report, files) + "\n")
    write_json(report_path, report)
    return {"rows": rows, "report": report, "files": [str(f) for f in files]}


def _table(rows: list[dict]) -> str:
    head = ("| run | m | epochs | held-out recon (norm.) | recon from μ | recon (m²) | KL (nats) | total "
            "| t-SNE silhouette |\n|---|---|---|---|---|---|---|---|---|")
    lines = [head]
    for r in rows:
        sil = "" if r["silhouette"] is None else f"{r['silhouette']:.3f}"
        lines.append(f"| {r['label']} | {r['latent']} | {r['epochs']} | {r['heldout_recon']:.4g} | "
                     f"{r['heldout_recon_mu']:.4g} | {r['heldout_recon_m2']:.3g} | {r['heldout_kl']:.4g} | "
                     f"{r['heldout_total']:.4g} | {sil} |")
    return "\n".join(lines)


def _summary(cfg, rows, table, report, files) -> str:
    """The table and, where the runs exist, the paper's claims checked against the numbers."""
    lat = {r["latent"]: r for r in rows if r["group"] == "latent"}
    out = [f"# CNN-VAE ablation, preset `{cfg.preset}`", "",
           f"{cfg.maps_per_family} maps per terrain type, {cfg.epochs} epochs, batch {cfg.batch_size}, "
           f"lr {cfg.lr}, beta {cfg.vae.beta}, held-out {cfg.heldout_fraction:.0%} of trajectories. "
           "Losses in normalised units (heights / "
           f"{cfg.vae.scale} m); recon (m²) = recon × scale². Wall time over all calls "
           f"{report.get('total_time_s', 0):.0f} s.", "", table, ""]
    if all(m in lat for m in (4, 8, 16, 32, 64, 128, 256)):
        rec = {m: lat[m]["heldout_recon"] for m in lat}
        best = min(rec, key=rec.get)
        gain_small = rec[4] - rec[32]
        gain_large = rec[32] - min(rec[m] for m in (64, 128, 256))
        out += ["## Paper claims (section II-C) against these runs", "",
                f"- Lowest held-out reconstruction at m = {best} "
                f"({'m >= 64: holds' if best >= 64 else 'not at m >= 64: does not hold'}).",
                f"- Diminishing returns past 32: recon drops {gain_small:.3g} from m = 4 to 32 and a further "
                f"{gain_large:.3g} past 32 ({'holds' if 0 < gain_small and gain_large < 0.25 * gain_small else 'does not hold'}; "
                "criterion: the gain past 32 is under a quarter of the gain 4 -> 32).",
                f"- m = 4 and 8 markedly worse: recon / recon(m = 16) = {rec[4] / rec[16]:.2f} and "
                f"{rec[8] / rec[16]:.2f} ({'holds' if min(rec[4], rec[8]) > 1.5 * rec[16] else 'does not hold'}; "
                "criterion: both above 1.5)."]
        sil = {m: lat[m]["silhouette"] for m in lat if lat[m]["silhouette"] is not None}
        if len(sil) == 7:
            fam4 = lat[4]["silhouette_per_family"] or {}
            worst4 = min(fam4, key=fam4.get) if fam4 else None
            sep = all(sil[m] > sil[4] for m in (16, 32, 64, 128, 256))
            out += [f"- t-SNE clusters (silhouette of the 2-D embedding by terrain type, -1..1): "
                    + ", ".join(f"m={m}: {sil[m]:.2f}" for m in sorted(sil))
                    + f". Separation better for every m >= 16 than for m = 4: {'holds' if sep else 'does not hold'}.",
                    f"- At m = 4 the worst-separated type is {worst4} "
                    f"({'squared steps first: holds' if worst4 == 'squared_steps' else 'not squared steps: does not hold'}); "
                    "per-type silhouettes at m = 4: "
                    + ", ".join(f"{k} {v:.2f}" for k, v in sorted(fam4.items(), key=lambda kv: kv[1])) + "."]
        out.append("")
    out += ["## Files", ""] + [f"- `{Path(f).name}`" for f in files] + \
           ["- `results.md`, `results.json`, `ablation.json`; each run in its own subdirectory"]
    return "\n".join(out)


def _main(argv: Sequence[str] | None = None) -> None:
    ap = ArgParser(prog="python -m mjx_loco.vae.ablation", description=__doc__.splitlines()[0])
    add_common_args(ap)
    ap.add_argument("--group", default="all",
                    help="all (= latent + history, the paper's) | latent | history | beta (KL-weight check)")
    ap.add_argument("--tsne-points", type=int, default=None,
                    help="held-out latents per t-SNE panel (default 2500; smoke preset 300)")
    a = ap.parse_args(argv)
    choice("group", a.group, GROUP_CHOICES)
    cfg, run = build_config(a, common_overrides(a), a.run,
                            lambda c: Path("runs") / f"vae-ablation-{c.preset}")
    points = a.tsne_points if a.tsne_points is not None else (300 if cfg.preset == "smoke" else 2500)
    check(points >= 30, f"--tsne-points {points} must be >= 30")
    prepare_run_dir(run, resume=a.resume, force=a.force)
    from mjx_loco.common import config_to_dict

    write_json(run / "config.json", {"train": config_to_dict(cfg), "group": a.group, "tsne_points": points,
                                     "runs": runs_for(a.group)})
    t0 = time.perf_counter()
    run_ablation(cfg, run, group=a.group, resume=a.resume, tsne_points=points, dpi=cfg.figure_dpi)
    print((run / "results.md").read_text())
    print(f"ablation done in {time.perf_counter() - t0:.0f} s; figures and summary.md in {run}/")


main = cli_main(_main)

if __name__ == "__main__":
    raise SystemExit(main())
