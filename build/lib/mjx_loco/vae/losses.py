"""beta-VAE loss, paper eq. (4): L = MSE(x, x_hat) + beta * KL(q(z|x) || N(0, I)).

Conventions (the paper does not fix them):
- MSE is the mean over all elements of a sample (H * W * out_maps) and over the batch,
  in normalised units (see model.normalize); multiply by scale**2 for m^2.
- KL is the closed form for a diagonal Gaussian posterior against N(0, I), summed over
  the m latent dims and averaged over the batch:
      KL = -1/2 * sum_j (1 + log sigma_j^2 - mu_j^2 - sigma_j^2).
So beta trades nats of the whole latent code against the per-element squared error.
"""
from __future__ import annotations

import jax.numpy as jnp


def kl_per_sample(mu, logvar):
    """(B, m), (B, m) -> (B,) closed-form KL(N(mu, sigma^2) || N(0, I)), summed over latent dims."""
    return -0.5 * jnp.sum(1.0 + logvar - mu ** 2 - jnp.exp(logvar), axis=-1)


def mse_per_sample(x, x_hat):
    """(B, ...) -> (B,) mean squared error over every element of a sample."""
    d = (x_hat - x).reshape((x.shape[0], -1))
    return jnp.mean(d ** 2, axis=-1)


def per_sample(x, x_hat, mu, logvar, beta):
    """Per-sample (total, recon, kl), each (B,). Eq. (4) per sample i."""
    recon = mse_per_sample(x, x_hat)
    kl = kl_per_sample(mu, logvar)
    return recon + beta * kl, recon, kl


def vae_loss(x, x_hat, mu, logvar, beta):
    """Batch eq. (4): returns (total, recon, kl) scalars, each averaged over the batch."""
    total, recon, kl = per_sample(x, x_hat, mu, logvar, beta)
    return jnp.mean(total), jnp.mean(recon), jnp.mean(kl)
