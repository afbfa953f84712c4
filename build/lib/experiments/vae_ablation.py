"""CNN-VAE ablation of paper section II-C (Fig. 5, 6) and II-D (Fig. 7), as named overrides.

Each run is {"name", "group", "overrides"}; the overrides use dotted keys of
mjx_loco.vae.train.TrainConfig and apply on top of the chosen preset (paper, default, smoke).
`python -m mjx_loco.vae.ablation` trains each in DIR/<name>/.
"""

LATENT_SIZES = (4, 8, 16, 32, 64, 128, 256)   # Fig. 5, Fig. 6
HISTORY = 4                                   # section II-D: n = 4
HISTORY_LATENTS = (32, 64, 128)               # Fig. 7 / Fig. 12: L32, L64, L128

RUNS = (
    [{"name": f"m{m}", "group": "latent", "overrides": {"vae.latent": m}} for m in LATENT_SIZES]
    + [{"name": f"h{HISTORY}x{HISTORY}-m{m}", "group": "history",
        "overrides": {"vae.latent": m, "vae.history": HISTORY, "vae.out_maps": HISTORY}} for m in HISTORY_LATENTS]
    + [{"name": f"h{HISTORY}x1-m{m}", "group": "history",
        "overrides": {"vae.latent": m, "vae.history": HISTORY, "vae.out_maps": 1}} for m in HISTORY_LATENTS]
)

# Not in the paper: the KL weight it does not state (see mjx_loco.vae.model.VAEConfig.beta).
BETAS = (1e-6, 1e-5, 1e-4, 1e-3)
BETA_LATENTS = (4, 64)
RUNS += [{"name": f"beta{b:g}-m{m}", "group": "beta", "overrides": {"vae.latent": m, "vae.beta": b}}
         for b in BETAS for m in BETA_LATENTS]

GROUPS = ("latent", "history", "beta")  # --group all = latent + history (the paper's figures)
