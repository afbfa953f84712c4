"""Figures of the CNN-VAE runs (matplotlib, Agg; small PNGs).

  reconstructions   ground truth vs reconstruction (from mu) per terrain type (cf. Fig. 9 layout)
  loss_curves       loss vs epoch per latent size, log y (Fig. 5) or per history variant (Fig. 7)
  tsne              t-SNE of held-out mu per latent size, coloured by terrain type (Fig. 6)

Maps are drawn as seen from above with the robot at the left edge looking right
(mjx_loco.heightmap layout: column = forward, 2 m over 40 cells; row 0 = leftmost, drawn on top).
"""
from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

FAMILY_COLOURS = ("tab:green", "tab:orange", "tab:blue", "tab:purple", "tab:red", "tab:brown")


def _pretty(name: str) -> str:
    return name.replace("_", " ")


def pick_per_family(labels: np.ndarray, n_families: int, seed: int = 0) -> list[int | None]:
    """One random index per family (None where a family has no sample)."""
    rng = np.random.default_rng(seed)
    out = []
    for f in range(n_families):
        idx = np.flatnonzero(np.asarray(labels) == f)
        out.append(int(rng.choice(idx)) if idx.size else None)
    return out


def reconstructions(params, cfg, split, families: Sequence[str], path: str | Path, seed: int = 0,
                    dpi: int = 90) -> Path:
    """One row per terrain type: ground truth | reconstruction from mu | error (metres).

    For history variants the latest map of the window is shown (channel n-1).
    Ground truth and reconstruction of a row share one colour scale.
    """
    from mjx_loco.vae import checkpoint as C

    labels = split.labels
    picks = [i for i in pick_per_family(labels, len(families), seed) if i is not None]
    rows = [int(labels[i]) for i in picks]
    x = split.inputs(picks)
    x_hat, _ = C.reconstruct(params, cfg, x)
    x_hat = np.asarray(x_hat)[..., -1]                   # latest map (B, H, W)
    gt = x if cfg.history == 1 else x[:, -1]             # (B, H, W)
    fig, axes = plt.subplots(len(picks), 3, figsize=(9.0, 1.4 * len(picks) + 0.6), squeeze=False,
                             layout="constrained")
    for r, (fam, g, h) in enumerate(zip(rows, gt, x_hat)):
        vmin, vmax = float(min(g.min(), h.min())), float(max(g.max(), h.max()))
        err = h - g
        emax = float(np.abs(err).max()) or 1e-6
        im = axes[r, 0].imshow(g, vmin=vmin, vmax=vmax, cmap="viridis")
        axes[r, 1].imshow(h, vmin=vmin, vmax=vmax, cmap="viridis")
        ime = axes[r, 2].imshow(err, vmin=-emax, vmax=emax, cmap="coolwarm")
        axes[r, 0].set_ylabel(_pretty(families[fam]), fontsize=8)
        axes[r, 2].set_title(f"MSE {np.mean(err ** 2):.2e} m²", fontsize=7, pad=2)
        for c in range(3):
            axes[r, c].set_xticks([])
            axes[r, c].set_yticks([])
        for mappable, ax in ((im, [axes[r, 0], axes[r, 1]]), (ime, [axes[r, 2]])):
            cb = fig.colorbar(mappable, ax=ax, fraction=0.04, pad=0.01, aspect=10)
            cb.ax.tick_params(labelsize=6)
    for c, t in enumerate(("ground truth (m, rel. base)", "reconstruction from μ", "error (m)")):
        axes[0, c].annotate(t, (0.5, 1.25), xycoords="axes fraction", ha="center", fontsize=8)
    fig.suptitle(f"CNN-VAE {cfg.name}: held-out maps (robot at left edge, looking right)", fontsize=9)
    path = Path(path)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def loss_curves(runs: Mapping[str, Mapping], path: str | Path, *, key: str = "total",
                splits: Sequence[str] = ("heldout", "train"), title: str = "", dpi: int = 90) -> Path:
    """runs: label -> metrics dict (metrics.json). One line per run and split, log y (Fig. 5/7)."""
    fig, axes = plt.subplots(1, len(splits), figsize=(4.6 * len(splits), 3.4), squeeze=False, sharey=True)
    cmap = plt.get_cmap("viridis")
    labels = list(runs)
    for j, split in enumerate(splits):
        ax = axes[0, j]
        for i, lab in enumerate(labels):
            ep = runs[lab].get("epochs", [])
            if not ep:
                continue
            ax.plot([e["epoch"] for e in ep], [e[split][key] for e in ep], marker=".", ms=3, lw=1.2,
                    color=cmap(i / max(len(labels) - 1, 1)), label=lab)
        ax.set_yscale("log")
        ax.set_xlabel("epoch")
        ax.set_title(f"{split.replace('heldout', 'held-out')} loss ({key})", fontsize=9)
        ax.grid(True, which="both", alpha=0.3)
    axes[0, 0].set_ylabel("β-VAE loss, eq. (4)" if key == "total" else f"{key} (normalised units)")
    axes[0, -1].legend(fontsize=7, ncol=1, loc="upper right")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def tsne_embed(z: np.ndarray, *, seed: int = 0, perplexity: float = 30.0, n_jobs: int = -1) -> np.ndarray:
    """(N, m) latents -> (N, 2) t-SNE embedding (sklearn, all CPU cores: it runs on the host)."""
    from sklearn.manifold import TSNE

    z = np.asarray(z, np.float64)
    perp = min(perplexity, max(5.0, (len(z) - 1) / 3.0))
    # Barnes-Hut runs on OpenMP threads, which crawl on a busy CPU next to XLA's threads (seen: 75 ms
    # per iteration for 60 points inside pytest); the exact O(N^2) method is plain numpy and cheap for small N.
    method = "exact" if len(z) <= 500 else "barnes_hut"
    return TSNE(n_components=2, perplexity=perp, init="pca", random_state=seed, method=method,
                n_jobs=n_jobs).fit_transform(z)


def silhouettes(emb: np.ndarray, labels: np.ndarray, families: Sequence[str]) -> dict:
    """Silhouette of a (2-D) embedding by terrain type: mean and per family (-1..1, higher = apart)."""
    from sklearn.metrics import silhouette_samples

    labels = np.asarray(labels)
    if len(np.unique(labels)) < 2:
        return {}
    s = silhouette_samples(emb, labels)
    return {"silhouette": float(s.mean()),
            "per_family": {families[f]: float(s[labels == f].mean()) for f in range(len(families))
                           if np.any(labels == f)}}


def tsne_plot(embeddings: Mapping[str, np.ndarray], labels: np.ndarray, families: Sequence[str],
              path: str | Path, *, dpi: int = 90, title: str = "") -> Path:
    """embeddings: panel label -> (N, 2); one panel each, points coloured by terrain type (Fig. 6)."""
    labels = np.asarray(labels)
    n = len(embeddings)
    cols = min(n, 4)
    rows = -(-n // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(2.6 * cols, 2.5 * rows + 0.5), squeeze=False)
    for k, (lab, emb) in enumerate(embeddings.items()):
        ax = axes[k // cols, k % cols]
        for f, name in enumerate(families):
            sel = labels == f
            if np.any(sel):
                ax.scatter(emb[sel, 0], emb[sel, 1], s=1.5, alpha=0.6, color=FAMILY_COLOURS[f % 6],
                           label=_pretty(name), rasterized=True, linewidths=0)
        ax.set_title(lab, fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    for k in range(n, rows * cols):
        axes[k // cols, k % cols].axis("off")
    handles, names = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, names, loc="lower center", ncol=min(6, len(names)), fontsize=7, markerscale=5)
    fig.suptitle(title or "t-SNE of held-out latents μ by terrain type (cf. Fig. 6)", fontsize=10)
    fig.tight_layout(rect=(0, 0.06, 1, 0.97))
    path = Path(path)
    # 7 panels x ~2400 scattered points compress badly: at most 80 dpi keeps the PNG under ~150 KB
    fig.savefig(path, dpi=min(dpi, 80))
    plt.close(fig)
    return path


def tsne(latents: Mapping[str, np.ndarray], labels: np.ndarray, families: Sequence[str], path: str | Path,
         *, seed: int = 0, perplexity: float = 30.0, dpi: int = 90) -> tuple[Path, dict]:
    """latents: panel label -> (N, m) held-out mu; one t-SNE panel each (Fig. 6).

    Returns the path and, per panel, the 2-D embedding's silhouette score and a per-family
    silhouette (how well each terrain type separates; sklearn.metrics), for the summary table.
    """
    embs = {lab: tsne_embed(z, seed=seed, perplexity=perplexity) for lab, z in latents.items()}
    scores = {lab: silhouettes(e, labels, families) for lab, e in embs.items()}
    return tsne_plot(embs, labels, families, path, dpi=dpi), scores
