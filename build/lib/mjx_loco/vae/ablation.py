"""Latent-size and history ablation of the CNN-VAE (paper Fig. 5, 6, 7; `make ablate-vae`).

    python -m mjx_loco.vae.ablation --preset {default,smoke,paper} [--run DIR] [--resume | --force]
        [--group all|latent|history|beta] [--epochs E] [--maps-per-family K] [--tsne-points P]
        [--docs DOCS_DIR]

The runs are the overrides in experiments/vae_ablation.py: m in {4..256} on single maps, and
the 4x4 (n-to-n) and 4x1 (n-to-1) history variants with m in {32, 64, 128}. The dataset is
generated (or read from its cache) once per call and shared by every run; each run compiles
its epoch once (the shapes differ with m and n). Each run trains in DIR/<name>/ and is
skipped when finished, and resumed from its newest checkpoint when not, so a killed call loses
at most the run in progress (back to its last checkpoint); call again with --resume, also with
another --group: the figures and tables cover every finished run in DIR. Outputs in DIR/:

  fig5_latent_loss.png    total loss (eq. (4)) vs epoch per m, train and held-out, log y
  fig5_latent_recon.png   held-out reconstruction MSE vs epoch per m (Fig. 5)
  fig6_tsne.png           t-SNE of held-out mu per m, coloured by terrain type (Fig. 6)
  fig7_history_loss.png   held-out / train loss vs epoch of the history variants (Fig. 7)
  fig_beta_recon.png      (--group beta) reconstruction vs epoch for beta in {1e-6..1e-3}, m in {4, 64}
  results.md, results.json   final held-out recon MSE / KL / total per run, cluster scores
  summary.md, summary.json   the table plus the paper's claims checked against the numbers
  ablation.json           per-run wall/compile/train times, per call, and the total
  <run>/latent_stats.json, <run>/tsne.npz   the run's cluster scores and t-SNE embedding (cached)

Results (ablation.json, results.*) are rewritten after every run; the figures and the
t-SNE at the end of each call (t-SNE runs on the host CPU, all cores, and is cached per run).
--docs DOCS_DIR copies the figures, results.md and summary.md there (as vae_ablation_*).
"""
from __future__ import annotations

import json
import shutil
import threading
import os
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from mjx_loco.common import _fmt, check, choice, cli_main, prepare_run_dir, write_json
from mjx_loco.vae.main import ArgParser, add_common_args, build_config, common_overrides

GROUP_CHOICES = ("all", "latent", "history", "beta")
KNN_K = 10        # neighbours of the latent-space kNN label accuracy
KNN_FOLDS = 5


def runs_for(group: str) -> list[dict]:
    from experiments import vae_ablation as E

    choice("group", group, GROUP_CHOICES)
    return [r for r in E.RUNS if (group == "all" and r["group"] in ("latent", "history")) or r["group"] == group]


def _read_json(p: Path) -> dict | None:
    try:
        return json.loads(p.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def _finished(sub: Path, epochs: int) -> bool:
    m = _read_json(sub / "metrics.json")
    return bool(m and m.get("finished")) and len(m.get("epochs", [])) >= epochs


def _stratified(labels: np.ndarray, n: int, seed: int) -> np.ndarray:
    """About n indices with equal counts per label (sorted)."""
    rng = np.random.default_rng(seed)
    fams = np.unique(labels)
    per = max(1, n // len(fams))
    out = [rng.choice(np.flatnonzero(labels == f), min(per, int(np.sum(labels == f))), replace=False) for f in fams]
    return np.sort(np.concatenate(out))


def knn_accuracy(z: np.ndarray, labels: np.ndarray, families: Sequence[str], k: int = KNN_K,
                 folds: int = KNN_FOLDS, seed: int = 0) -> dict:
    """Cross-validated k-NN terrain-type accuracy in latent space (mu, not the t-SNE plane):
    how well the m-dim code separates the types. Overall and per family (its recall)."""
    from sklearn.model_selection import StratifiedKFold, cross_val_predict
    from sklearn.neighbors import KNeighborsClassifier

    labels = np.asarray(labels)
    folds = max(2, min(folds, int(np.min(np.bincount(labels)[np.unique(labels)]))))
    pred = cross_val_predict(KNeighborsClassifier(n_neighbors=min(k, len(z) // 2)), np.asarray(z, np.float64),
                             labels, cv=StratifiedKFold(folds, shuffle=True, random_state=seed))
    ok = pred == labels
    return {"accuracy": float(ok.mean()),
            "per_family": {families[f]: float(ok[labels == f].mean()) for f in range(len(families))
                           if np.any(labels == f)}}


_LOAD_LOCK = threading.Lock()


def latent_stats(sub: Path, maps: np.ndarray, labels: np.ndarray, families: Sequence[str], seed: int,
                 n_jobs: int = -1) -> dict:
    """t-SNE embedding, its silhouette and the latent kNN accuracy of the run in `sub`, on the
    given held-out maps; cached in sub/latent_stats.json + sub/tsne.npz (keyed by the sample)."""
    from mjx_loco.vae import checkpoint as C
    from mjx_loco.vae import figures

    key = {"n": int(len(labels)), "seed": int(seed), "labels_sum": int(np.sum(labels)),
           "maps_sum": float(np.round(np.sum(maps, dtype=np.float64), 3)),
           "epoch": C.latest_epoch(sub / C.CKPT_SUBDIR)}
    cached = _read_json(sub / "latent_stats.json")
    if cached and cached.get("key") == key and (sub / "tsne.npz").exists():
        with np.load(sub / "tsne.npz") as f:
            return dict(cached, embedding=f["embedding"])
    t0 = time.perf_counter()
    with _LOAD_LOCK:  # orbax restore + jit stay on one thread at a time; only t-SNE overlaps
        vcfg, params = C.load(sub)
        z = np.asarray(C.encode(params, vcfg, maps))
    emb = figures.tsne_embed(z, seed=seed, n_jobs=n_jobs)
    stats = {"key": key, "latent": vcfg.latent, "tsne": figures.silhouettes(emb, labels, families),
             "knn": knn_accuracy(z, labels, families, seed=seed), "time_s": time.perf_counter() - t0}
    np.savez(sub / "tsne.npz", embedding=emb.astype(np.float32), labels=labels)
    write_json(sub / "latent_stats.json", stats)
    return dict(stats, embedding=emb)


def run_ablation(base_cfg, out: Path, *, group: str = "all", runs: list[dict] | None = None,
                 resume: bool = False, tsne_points: int = 2500, dpi: int = 90, docs: Path | None = None,
                 log=print) -> dict:
    """Train the runs of `group` (or the explicit `runs`, each {"name", "group", "overrides"}) into
    out/<name>/, then redo the figures and tables over every finished run in `out`."""
    from mjx_loco.common import replace_config
    from mjx_loco.vae import figures
    from mjx_loco.vae import train

    runs = runs_for(group) if runs is None else list(runs)
    cfgs = {r["name"]: replace_config(base_cfg, r["overrides"]).validate() for r in runs}
    for cfg in cfgs.values():  # every bad size is refused before any training starts
        train.check_sizes(cfg, *train.expected_sizes(cfg))
    t_all = time.perf_counter()
    report_path = out / "ablation.json"
    report = (_read_json(report_path) if resume else None) or {"runs": {}, "calls": []}
    report.update(preset=base_cfg.preset)
    call = {"group": group, "runs": [r["name"] for r in runs]}
    report.setdefault("calls", []).append(call)

    todo = [r for r in runs if not _finished(out / r["name"], cfgs[r["name"]].epochs)]
    for r in runs:
        if r not in todo:
            log(f"[ablation] {r['name']}: finished earlier, skipped")
    t0 = time.perf_counter()
    train_ds, held_ds, info = train.load_dataset(base_cfg)  # once per call, shared by every run
    call["dataset_time_s"] = time.perf_counter() - t0
    data_by_n: dict[int, train.VAEData] = {}
    walls: list[float] = []
    for k, r in enumerate(todo):
        name, cfg = r["name"], cfgs[r["name"]]
        n = cfg.vae.history
        if n not in data_by_n:
            data_by_n[n] = train.make_data(train_ds, held_ds, n, info)
        eta = f", ETA of this call {_fmt(np.mean(walls) * (len(todo) - k))}" if walls else ""
        log(f"[ablation] run {k + 1}/{len(todo)} {name} ({cfg.vae.name}, {cfg.epochs} epochs){eta}")
        t0 = time.perf_counter()
        m = train.train_and_evaluate(cfg, out / name, resume=True, data=data_by_n[n], log=log,
                                     progress_every_s=10.0)
        walls.append(time.perf_counter() - t0)
        report["runs"][name] = {"wall_s": walls[-1], "compile_s": sum(m["compile_time_s"].values()),
                                "train_s": m["train_time_s"], "epochs": len(m["epochs"]),
                                "step_ms": 1e3 * m["train_time_s"] / max(1, len(m["epochs"]) * m["batches_per_epoch"])}
        left = len(todo) - k - 1
        log(f"[ablation] {name} done in {walls[-1]:.0f} s: held-out recon {m['final']['heldout']['recon']:.4g}; "
            f"{left} run(s) left" + (f", ETA {_fmt(np.mean(walls) * left)}" if left else ""))
        call["wall_s"] = time.perf_counter() - t_all
        report["total_time_s"] = float(sum(c.get("wall_s", 0.0) for c in report["calls"]))
        write_json(report_path, report)
        _tables(base_cfg, out, report, {})  # a kill later loses at most the next run

    # ---- figures over every finished run in DIR (also those of an earlier call with another --group)
    t0 = time.perf_counter()
    rows = _tables(base_cfg, out, report, None)  # None: no cluster scores yet
    names = {row["name"]: row for row in rows}
    latent_runs = [row["name"] for row in rows if row["group"] == "latent"]
    hist_runs = [row["name"] for row in rows if row["group"] == "history"]
    beta_runs = [row["name"] for row in rows if row["group"] == "beta"]
    metrics = {name: _read_json(out / name / "metrics.json") for name in names}
    files = []
    if latent_runs:
        lm = {names[n]["label"]: metrics[n] for n in latent_runs}
        files.append(figures.loss_curves(lm, out / "fig5_latent_recon.png", key="recon", splits=("heldout",),
                                         dpi=dpi, title=f"held-out reconstruction MSE vs latent size m "
                                                        f"(cf. Fig. 5), preset {base_cfg.preset}"))
        files.append(figures.loss_curves(lm, out / "fig5_latent_loss.png", key="total", dpi=dpi,
                                         title=f"CNN-VAE loss, eq. (4), vs latent size m, preset {base_cfg.preset}"))
    if hist_runs:
        hmx = {names[n]["label"]: metrics[n] for n in hist_runs}
        files.append(figures.loss_curves(hmx, out / "fig7_history_loss.png", key="total", dpi=dpi,
                                         title=f"history-aware CNN-VAEs (cf. Fig. 7), preset {base_cfg.preset}"))
    if beta_runs:
        files.append(figures.loss_curves({names[n]["label"]: metrics[n] for n in beta_runs},
                                         out / "fig_beta_recon.png", key="recon", splits=("heldout", "train"),
                                         dpi=dpi, title="reconstruction MSE vs KL weight β (not in the paper)"))
    call["loss_figures_s"] = time.perf_counter() - t0
    stats = {}
    if latent_runs:
        t0 = time.perf_counter()
        d1 = data_by_n.get(1) or train.make_data(train_ds, held_ds, 1, info)
        idx = _stratified(d1.held.labels, tsne_points, base_cfg.seed)
        maps, labels = d1.held.inputs(idx), d1.held.labels[idx]
        order = sorted(latent_runs, key=lambda n: names[n]["latent"])
        # The 7 t-SNEs are independent host work (51 s serially on a GPU host); one thread per run
        # overlaps them, since sklearn's Barnes-Hut gradient runs outside the GIL. On a small CPU
        # (CI, 2 cores) threads would only contend, so it stays serial there.
        workers = min(len(order), max(1, (os.cpu_count() or 1) // 2))
        if workers > 1:
            from concurrent.futures import ThreadPoolExecutor
            with ThreadPoolExecutor(workers) as pool:
                jobs = max(1, (os.cpu_count() or 1) // workers)
                futs = {n: pool.submit(latent_stats, out / n, maps, labels, d1.families, base_cfg.seed, jobs)
                        for n in order}
                stats = {n: futs[n].result() for n in order}
        else:
            for name in order:
                stats[name] = latent_stats(out / name, maps, labels, d1.families, base_cfg.seed)
        call["tsne_workers"] = int(workers)
        embs = {f"m = {names[n]['latent']}": stats[n]["embedding"] for n in stats}
        files.append(figures.tsne_plot(embs, labels, d1.families, out / "fig6_tsne.png", dpi=dpi,
                                       title=f"t-SNE of {len(idx)} held-out latents μ by terrain type "
                                             f"(cf. Fig. 6), preset {base_cfg.preset}"))
        call["tsne_s"] = time.perf_counter() - t0
        call["tsne_points"] = int(len(idx))
    call["wall_s"] = time.perf_counter() - t_all
    report["total_time_s"] = float(sum(c.get("wall_s", 0.0) for c in report["calls"]))
    write_json(report_path, report)
    rows = _tables(base_cfg, out, report, stats, files)
    if docs is not None:
        files_docs = _copy_to_docs(out, Path(docs), files)
        log(f"[ablation] copied {len(files_docs)} files to {docs}/")
    return {"rows": rows, "report": report, "files": [str(f) for f in files]}


def _copy_to_docs(out: Path, docs: Path, files: list) -> list[Path]:
    docs.mkdir(parents=True, exist_ok=True)
    copied = []
    srcs = [Path(f) for f in files] + [out / "results.md", out / "summary.md"]
    if (out / "m16" / "reconstructions.png").exists():
        srcs.append(out / "m16" / "reconstructions.png")
    for src in srcs:
        name = "reconstructions_m16.png" if src.parent.name == "m16" else src.name
        dst = docs / f"vae_ablation_{name}"
        shutil.copyfile(src, dst)
        copied.append(dst)
    return copied


def _tables(cfg, out: Path, report: dict, stats: dict | None, files: Sequence = ()) -> list[dict]:
    """results.json/.md and summary.json/.md over every finished run in `out`. stats: cluster
    scores per latent run (None or {}: read those cached in each run dir, if any)."""
    from experiments import vae_ablation as E
    from mjx_loco.common import replace_config

    rows = []
    for r in E.RUNS:
        sub = out / r["name"]
        rcfg = replace_config(cfg, r["overrides"])
        if not _finished(sub, rcfg.epochs):
            continue
        m = _read_json(sub / "metrics.json")
        st = (stats or {}).get(r["name"]) or _read_json(sub / "latent_stats.json") or {}
        f = m["final"]
        label = rcfg.vae.name if r["group"] != "beta" else f"β {rcfg.vae.beta:g} {rcfg.vae.name}"
        rows.append({"name": r["name"], "label": label, "group": r["group"], "latent": m["latent"],
                     "history": m["history"], "out_maps": m["out_maps"], "epochs": len(m["epochs"]),
                     "heldout_total": f["heldout"]["total"], "heldout_recon": f["heldout"]["recon"],
                     "heldout_recon_mu": f["heldout"]["recon_mu"], "heldout_kl": f["heldout"]["kl"],
                     "heldout_recon_m2": f["heldout_recon_m2"], "train_total": f["train"]["total"],
                     "train_recon": f["train"]["recon"], "train_time_s": m["train_time_s"],
                     "silhouette": (st.get("tsne") or {}).get("silhouette"),
                     "silhouette_per_family": (st.get("tsne") or {}).get("per_family"),
                     "knn_accuracy": (st.get("knn") or {}).get("accuracy"),
                     "knn_per_family": (st.get("knn") or {}).get("per_family")})
    table = _table(rows)
    write_json(out / "results.json", {"preset": cfg.preset, "beta": cfg.vae.beta, "rows": rows})
    (out / "results.md").write_text(table + "\n")
    claims = check_claims(rows)
    write_json(out / "summary.json", {"preset": cfg.preset, "epochs": cfg.epochs, "maps_per_family": cfg.maps_per_family,
                                      "claims": claims, "rows": rows,
                                      "total_time_s": report.get("total_time_s")})
    (out / "summary.md").write_text(_summary(cfg, table, claims, report, files) + "\n")
    return rows


def _table(rows: list[dict]) -> str:
    head = ("| run | m | epochs | held-out recon (norm.) | recon from μ | recon (m²) | KL (nats) | total "
            "| kNN acc. (latent) | t-SNE silhouette |\n|---|---|---|---|---|---|---|---|---|---|")
    lines = [head]
    for r in rows:
        sil = "" if r["silhouette"] is None else f"{r['silhouette']:.3f}"
        knn = "" if r["knn_accuracy"] is None else f"{r['knn_accuracy']:.3f}"
        lines.append(f"| {r['label']} | {r['latent']} | {r['epochs']} | {r['heldout_recon']:.4g} | "
                     f"{r['heldout_recon_mu']:.4g} | {r['heldout_recon_m2']:.3g} | {r['heldout_kl']:.4g} | "
                     f"{r['heldout_total']:.4g} | {knn} | {sil} |")
    return "\n".join(lines)


def _claim(claim: str, holds, criterion: str, **numbers) -> dict:
    return {"claim": claim, "holds": None if holds is None else bool(holds), "criterion": criterion,
            "numbers": numbers}


def check_claims(rows: list[dict]) -> list[dict]:
    """The paper's findings (section II-C/D, Fig. 5, 6, 7) decided from the final held-out numbers.
    A claim whose runs are missing has holds = None."""
    lat = {r["latent"]: r for r in rows if r["group"] == "latent"}
    need = (4, 8, 16, 32, 64, 128, 256)
    out = []
    if all(m in lat for m in need):
        rec = {m: lat[m]["heldout_recon"] for m in need}
        best = min(rec, key=rec.get)
        out.append(_claim("m >= 64 reaches the lowest held-out reconstruction loss (Fig. 5)", best >= 64,
                          "argmin over m of the final held-out recon MSE is 64, 128 or 256",
                          best_m=best, recon=rec))
        g_small, g_large = rec[4] - rec[32], rec[32] - min(rec[m] for m in (64, 128, 256))
        out.append(_claim("diminishing returns past m = 32 (Fig. 5)", g_small > 0 and g_large < 0.25 * g_small,
                          "recon gain from m = 32 to the best m >= 64 is under a quarter of the gain from m = 4 to 32",
                          gain_4_to_32=g_small, gain_past_32=g_large))
        r4, r8 = rec[4] / rec[16], rec[8] / rec[16]
        out.append(_claim("m = 4 and 8 are markedly worse (Fig. 5)", min(r4, r8) > 1.5,
                          "recon(m) / recon(m = 16) > 1.5 for both m = 4 and m = 8", ratio_m4=r4, ratio_m8=r8))
        knn = {m: lat[m]["knn_accuracy"] for m in need}
        sil = {m: lat[m]["silhouette"] for m in need}
        if all(v is not None for v in knn.values()):
            big = (16, 32, 64, 128, 256)
            out.append(_claim("terrain-type clusters separate for m >= 16 and blur at m = 4 (Fig. 6)",
                              all(knn[m] > knn[4] for m in big) and all(sil[m] > sil[4] for m in big),
                              f"both the latent-space {KNN_K}-NN accuracy ({KNN_FOLDS}-fold) and the t-SNE "
                              "silhouette by type are higher for every m >= 16 than for m = 4",
                              knn_accuracy=knn, tsne_silhouette=sil))
            fam4 = lat[4]["knn_per_family"]
            fam16 = lat[16]["knn_per_family"]
            worst = min(fam4, key=fam4.get)
            drop = {f: fam16[f] - fam4[f] for f in fam4 if f in fam16}
            out.append(_claim("squared steps blur first at m = 4 (Fig. 6)", worst == "squared_steps",
                              "at m = 4, squared_steps has the lowest per-type kNN accuracy "
                              "(the drop from m = 16 to 4 per type is reported too)",
                              worst_type_m4=worst, knn_per_family_m4=fam4, knn_drop_m16_to_m4=drop,
                              largest_drop=max(drop, key=drop.get) if drop and max(drop.values()) > 0 else None,
                              tsne_silhouette_per_family_m4=lat[4]["silhouette_per_family"]))
    for kind, tag in (("4x4", "n-to-n"), ("4x1", "n-to-1")):
        h = {r["latent"]: r["heldout_recon"] for r in rows
             if r["group"] == "history" and f"{r['history']}x{r['out_maps']}" == kind}
        if all(m in h for m in (32, 64, 128)):
            g1, g2 = h[32] - h[64], h[64] - h[128]
            out.append(_claim(f"history {kind} ({tag}): diminishing returns with latent size (Fig. 7)",
                              g1 > 0 and g2 < g1,
                              "recon improves from m = 32 to 64, and the gain from 64 to 128 is smaller",
                              recon=h, gain_32_to_64=g1, gain_64_to_128=g2))
    return out


def _summary(cfg, table, claims, report, files) -> str:
    out = [f"# CNN-VAE ablation, preset `{cfg.preset}`", "",
           f"{cfg.maps_per_family} maps per terrain type, {cfg.epochs} epochs, batch {cfg.batch_size}, "
           f"lr {cfg.lr}, beta {cfg.vae.beta}, held-out {cfg.heldout_fraction:.0%} of trajectories. "
           f"Losses in normalised units (heights / {cfg.vae.scale} m); recon (m²) = recon × scale². "
           f"kNN acc.: {KNN_K}-NN terrain-type accuracy of held-out μ ({KNN_FOLDS}-fold CV). "
           f"Wall time over all calls {report.get('total_time_s') or 0:.0f} s.", "", table, ""]
    if claims:
        out += ["## Paper claims against these runs", ""]
        for c in claims:
            verdict = {True: "**holds**", False: "**does not hold**", None: "not decided"}[c["holds"]]
            nums = "; ".join(f"{k} = {_short(v)}" for k, v in c["numbers"].items())
            out.append(f"- {c['claim']}: {verdict}. Criterion: {c['criterion']}. Numbers: {nums}.")
        out.append("")
    if files:
        out += ["## Files", ""] + [f"- `{Path(f).name}`" for f in files] + \
               ["- `results.md`, `results.json`, `summary.json`, `ablation.json`; each run in its own subdirectory"]
    return "\n".join(out)


def _short(v):
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k}: {_short(x)}" for k, x in v.items()) + "}"
    return str(v)


def _main(argv: Sequence[str] | None = None) -> None:
    ap = ArgParser(prog="python -m mjx_loco.vae.ablation", description=__doc__.splitlines()[0])
    add_common_args(ap)
    ap.add_argument("--group", default="all",
                    help="all (= latent + history, the paper's) | latent | history | beta (KL-weight check)")
    ap.add_argument("--tsne-points", type=int, default=None,
                    help="held-out latents per t-SNE panel (default 2400; smoke preset 300)")
    ap.add_argument("--docs", default=None, help="also copy the figures, results.md and summary.md into this dir")
    a = ap.parse_args(argv)
    choice("group", a.group, GROUP_CHOICES)
    cfg, run = build_config(a, common_overrides(a), a.run,
                            lambda c: Path("runs") / f"vae-ablation-{c.preset}")
    points = a.tsne_points if a.tsne_points is not None else (300 if cfg.preset == "smoke" else 2400)
    check(points >= 30, f"--tsne-points {points} must be >= 30")
    runs = runs_for(a.group)
    # every run's config and size is checked before the run dir is touched
    from mjx_loco.common import replace_config
    from mjx_loco.vae import train

    for r in runs:
        rc = replace_config(cfg, r["overrides"]).validate()
        train.check_sizes(rc, *train.expected_sizes(rc))
    prepare_run_dir(run, resume=a.resume, force=a.force)
    from mjx_loco.common import config_to_dict

    write_json(run / "config.json", {"train": config_to_dict(cfg), "group": a.group, "tsne_points": points,
                                     "runs": runs})
    t0 = time.perf_counter()
    run_ablation(cfg, run, group=a.group, resume=a.resume, tsne_points=points, dpi=cfg.figure_dpi,
                 docs=Path(a.docs) if a.docs else None)
    print((run / "results.md").read_text())
    summary = (run / "summary.md").read_text()
    if "## Paper claims" in summary:
        print("## Paper claims" + summary.split("## Paper claims", 1)[1].split("## Files")[0].rstrip())
    print(f"ablation done in {time.perf_counter() - t0:.0f} s; figures, results.md and summary.md in {run}/")


main = cli_main(_main)

if __name__ == "__main__":
    raise SystemExit(main())
