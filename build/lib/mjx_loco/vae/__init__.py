"""CNN-VAE of the local height map (paper section II-B/C/D).

  model       VAEConfig, the Flax encoder/decoder, normalisation, reparameterisation
  losses      beta-VAE loss, eq. (4)
  train       TrainConfig, presets, train_and_evaluate (one jitted lax.scan per epoch)
  checkpoint  load(path) -> (config, params) in a fresh process; encode() -> mu
  figures     reconstructions, loss curves (Fig. 5/7), t-SNE (Fig. 6)
  main        `python -m mjx_loco.vae.main` (make train-vae)
  ablation    `python -m mjx_loco.vae.ablation` (make ablate-vae)
"""
