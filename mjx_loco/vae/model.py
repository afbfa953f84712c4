"""The CNN-VAE of section II-B/C (Fig. 4), in Flax linen.

Shapes (B = batch, n = history length, m = latent size, NHWC throughout):

  encoder  x (B, 20, 40, n)  -conv 32-> (B, 10, 20, 32) -conv 64-> (B, 5, 10, 64)
                             -conv 128-> (B, 2, 5, 128) -flatten-> (B, 1280)
                             -FC-> mu (B, m),  -FC-> logvar (B, m)          # section II-B
  sample   z = mu + sigma * eps,  sigma = exp(logvar / 2),  eps ~ N(0, I)   # eq. (2)-(3)
  decoder  z (B, m) -FC-> (B, 1280) -> (B, 2, 5, 128) -deconv 64-> (B, 5, 10, 64)
                    -deconv 32-> (B, 10, 20, 32) -deconv out-> (B, 20, 40, out)   # eq. (5)

Every conv has kernel 4, stride 2, padding 1 (section II-B). The paper gives no
activation; we use ReLU after every layer except the two heads and the output.

Why the decoder lands on exactly 20x40: a k=4, s=2, p=1 conv maps a size s to
floor(s / 2), so the encoder goes 20 -> 10 -> 5 -> 2 rows and 40 -> 20 -> 10 -> 5
columns; the 5 -> 2 step drops one row. The decoder is the exact mirror: each
transposed conv (k=4, s=2, p=1) doubles the size, plus an "output padding" of one
row where the encoder floored (PyTorch's `output_padding`), i.e. 2 -> 5 -> 10 -> 20
and 5 -> 10 -> 20 -> 40. This needs no crop, no extra FC rows and no wasted compute,
and the decoder's layer shapes mirror the encoder's one for one. In lax terms a
transposed conv with PyTorch padding p and output padding op is an input-dilated
conv with padding (k-1-p, k-1-p+op) = (2, 2+op); `_mirror_paddings` computes it.

Inputs are normalised once, outside the network (`normalize`): maps are heights
relative to the robot base (metres, about -0.92 on flat ground, paper section
II-A), so x_n = (x - offset) / scale with fixed constants stored in VAEConfig; the
checkpoint therefore carries everything needed to encode raw maps.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from mjx_loco.common import check

KERNEL, STRIDE, PAD = 4, 2, 1  # section II-B: "kernel size of 4, a stride of 2, and a padding of 1"


@dataclasses.dataclass(frozen=True)
class VAEConfig:
    """Architecture and input normalisation of the CNN-VAE (section II-B, II-D).

    latent:   m, the size of z, mu and log sigma^2 (paper ablation: 4..256; m = 16 for the policy).
    history:  n, number of stacked height maps (channels) in the input; 1 = single map.
    out_maps: 1 (single map or n-to-1, the latest map) or n (n-to-n), section II-D.
    beta:     weight of the KL term in eq. (4). The paper gives no value. Our MSE is a mean over
              the 800*out cells of normalised heights and our KL a sum over the m latent dims, so
              beta acts like a Gaussian decoder of variance 400*beta (normalised units): beta =
              1e-5 is a 0.063 * 0.3 m = 1.9 cm height noise, below the 5-25 cm steps of Table II,
              so the KL term regularises the code without erasing step edges. Measured on the CPU
              (6 x 2000 maps, 6 epochs, held-out recon m=4 vs m=64): beta 1e-3: 0.030 vs 0.045
              (the larger latent is *worse*, the KL dominates); 1e-4: 0.027 vs 0.022; 1e-5:
              0.029 vs 0.017 -- only small betas show Fig. 5's "larger m reconstructs better".
    offset, scale: input normalisation x_n = (x - offset) / scale, in metres. offset = -0.92
              is the map of flat ground under the nominal base height (N(0.92, 0.1), section
              II-A); scale = 0.3 m is the standard deviation of all cells of the default
              dataset (measured: 0.31 m over 6 x 5000 maps; base-height spread 0.1 m plus
              relief), so normalised maps have about unit spread.
    precision: matmul/conv precision, "default" (TF32 on NVIDIA GPUs) or "highest".
    conv_impl: how the (transposed) convs are computed; all give the same function of the
              same params (tests check it): "lax" (lax.conv, cuDNN on GPUs), "matmul" (im2col
              patches / col2im overlap-add around one matmul per layer) or "auto" (see `_impl`).
    """

    latent: int = 16
    history: int = 1
    out_maps: int = 1
    channels: tuple = (32, 64, 128)
    beta: float = 1e-5
    map_shape: tuple = (20, 40)
    offset: float = -0.92
    scale: float = 0.3
    precision: str = "default"
    conv_impl: str = "auto"

    def validate(self) -> "VAEConfig":
        check(isinstance(self.latent, int) and self.latent > 0,
              f"latent size m must be a positive integer, got {self.latent!r}")
        check(isinstance(self.history, int) and self.history >= 1,
              f"history n must be an integer >= 1, got {self.history!r}")
        check(self.out_maps in (1, self.history),
              f"out_maps must be 1 (n-to-1) or the history n={self.history} (n-to-n), got {self.out_maps!r}")
        check(self.beta >= 0, f"beta must be >= 0, got {self.beta!r}")
        check(self.scale > 0, f"normalisation scale must be > 0, got {self.scale!r}")
        check(self.conv_impl in ("auto", "lax", "matmul"),
              f"unknown conv_impl {self.conv_impl!r}; allowed: auto, lax, matmul")
        check(self.precision in ("default", "highest"),
              f"unknown precision {self.precision!r}; allowed: default, highest")
        check(len(self.channels) >= 1 and all(int(c) > 0 for c in self.channels),
              f"channels must be positive integers, got {self.channels!r}")
        check(min(encoder_shapes(self.map_shape, len(self.channels))[-1]) >= 1,
              f"map_shape {self.map_shape} too small for {len(self.channels)} stride-2 convs")
        return self

    @property
    def name(self) -> str:
        """Short tag: L16, 4x4 L32, 4x1 L64 (the paper's notation, Fig. 7 / Fig. 12)."""
        return f"L{self.latent}" if self.history == 1 else f"{self.history}x{self.out_maps} L{self.latent}"


def encoder_shapes(map_shape: Sequence[int], n_layers: int = 3) -> list[tuple[int, int]]:
    """Spatial sizes through the encoder: conv out = floor((s + 2p - k) / s) + 1."""
    shapes = [tuple(int(s) for s in map_shape)]
    for _ in range(n_layers):
        shapes.append(tuple((s + 2 * PAD - KERNEL) // STRIDE + 1 for s in shapes[-1]))
    return shapes  # e.g. [(20, 40), (10, 20), (5, 10), (2, 5)]


def _mirror_paddings(map_shape: Sequence[int], n_layers: int) -> list[tuple[tuple[int, int], ...]]:
    """lax paddings of the decoder's transposed convs, deepest first (see module doc)."""
    shapes = encoder_shapes(map_shape, n_layers)
    pads = []
    for big, small in zip(shapes[::-1][1:], shapes[::-1][:-1]):  # (5,10)<-(2,5), (10,20)<-(5,10), ...
        pads.append(tuple((KERNEL - 1 - PAD, KERNEL - 1 - PAD + (b - STRIDE * s)) for b, s in zip(big, small)))
    return pads


def _precision(cfg: VAEConfig):
    return jax.lax.Precision.HIGHEST if cfg.precision == "highest" else None


# conv_impl="auto" per backend, from measurements (same loss, same params either way):
# - gpu: matmul. H100, batch 256, m = 16, one Adam step inside the epoch scan: 0.41 ms with
#   matmul vs 1.74 ms with lax (cuDNN); at these tiny spatial sizes (20x40 -> 2x5) cuDNN's
#   per-layer strided / input-dilated conv kernels cost more than one big GEMM per layer.
# - cpu: matmul. XLA:CPU runs strided and input-dilated convs slowly (and slower again inside
#   lax.scan): on the shared 2-core dev box (jax 0.10.2), batch 256, m = 16, one step of an
#   8-step epoch scan took 255 ms with matmul vs 3720 ms with lax (15x), same loss.
# Other backends (TPU) were never measured: keep XLA's native conv there.
AUTO_IMPL = {"gpu": "matmul", "cuda": "matmul", "cpu": "matmul"}


def _impl(cfg: VAEConfig) -> str:
    if cfg.conv_impl != "auto":
        return cfg.conv_impl
    return AUTO_IMPL.get(jax.default_backend(), "lax")


class StridedConv(nn.Module):
    """Conv k=4, s=2, p=1 with flax nn.Conv's params {kernel (4,4,in,out), bias (out,)}.

    impl "lax": lax.conv_general_dilated, as nn.Conv. impl "matmul": im2col via
    space-to-depth, patches ordered (ki, kj, c) like the kernel's row-major layout, times
    the kernel reshaped to (16*in, out). Same function of the same params.
    """

    features: int
    impl: str = "lax"
    precision: Any = None

    @nn.compact
    def __call__(self, x):
        cin = x.shape[-1]
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (KERNEL, KERNEL, cin, self.features))
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,))
        if self.impl == "lax":  # exactly what nn.Conv computes
            return jax.lax.conv_general_dilated(x, kernel, (STRIDE, STRIDE), ((PAD, PAD), (PAD, PAD)),
                                                dimension_numbers=("NHWC", "HWIO", "NHWC"),
                                                precision=self.precision) + bias
        _, H, W, _ = x.shape
        ho, wo = (H + 2 * PAD - KERNEL) // STRIDE + 1, (W + 2 * PAD - KERNEL) // STRIDE + 1
        # Space-to-depth: padded row 2a + ki is row ki % 2 of block a + ki // 2, so a stride-2
        # 4x4 conv is a stride-1 2x2 conv over 2x2 blocks: 4 block slices, one matmul.
        hp, wp = H + 2 * PAD + (H + 2 * PAD) % 2, W + 2 * PAD + (W + 2 * PAD) % 2
        xp = jnp.pad(x, ((0, 0), (PAD, hp - H - PAD), (PAD, wp - W - PAD), (0, 0)))
        xb = xp.reshape((-1, hp // 2, 2, wp // 2, 2, cin))              # (B, a, ki%2, b, kj%2, c)
        cols = [xb[:, da:da + ho, :, db:db + wo, :, :] for da in (0, 1) for db in (0, 1)]
        patches = jnp.stack(cols, axis=1)                              # (B, da*2+db, ho, ki%2, wo, kj%2, c)
        patches = patches.reshape((-1, 2, 2, ho, 2, wo, 2, cin)).transpose(0, 3, 5, 1, 4, 2, 6, 7)
        patches = patches.reshape((-1, ho, wo, KERNEL * KERNEL * cin))  # order (ki, kj, c) as the kernel
        return jnp.matmul(patches, kernel.reshape(KERNEL * KERNEL * cin, self.features),
                          precision=self.precision) + bias


class StridedConvTranspose(nn.Module):
    """Transposed conv k=4, s=2 with lax padding `padding` (see `_mirror_paddings`), with
    flax nn.ConvTranspose's params {kernel (4,4,in,out), bias}.

    impl "lax": lax.conv_transpose, as nn.ConvTranspose(transpose_kernel=False). impl "matmul":
    tap (ki, kj) of input cell (i, j) lands on output (2i + 2 - ki, 2j + 2 - kj) (the lax
    semantics with padding (2, 2+op)); one matmul computes all 16 taps, and each output
    parity (sub-pixel phase) sums 4 shifted slices of it (col2im in depth-to-space form).
    """

    features: int
    padding: tuple
    impl: str = "lax"
    precision: Any = None

    @nn.compact
    def __call__(self, x):
        cin = x.shape[-1]
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (KERNEL, KERNEL, cin, self.features))
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,))
        if self.impl == "lax":  # exactly what nn.ConvTranspose(transpose_kernel=False) computes
            return jax.lax.conv_transpose(x, kernel, (STRIDE, STRIDE), tuple(map(tuple, self.padding)),
                                          dimension_numbers=("NHWC", "HWIO", "NHWC"),
                                          precision=self.precision) + bias
        (lo_h, hi_h), (lo_w, hi_w) = self.padding
        assert lo_h == lo_w == KERNEL - 1 - PAD and STRIDE == 2, "matmul impl covers k=4, s=2, p=1 only"
        _, h, w, _ = x.shape
        out_h, out_w = 2 * h + hi_h - lo_h, 2 * w + hi_w - lo_w
        # One matmul gives every tap's contribution, y[b, i, j, ki, kj] = x[b, i, j] @ kernel[ki, kj].
        # Output (2a + r, 2b + c) (sub-pixel phase r, c) sums 4 of them: per axis, phase 0 takes
        # (input a - 1, tap 0) and (a, tap 2), phase 1 takes (a, tap 1) and (a + 1, tap 3). With y
        # padded by (1, 2) cells, input a + off - 1 is at yp[a + off]. The 4 phases are then
        # interleaved (depth-to-space) and cropped to the output size.
        taps = (((0, 0), (1, 2)), ((1, 1), (2, 3)))  # phase -> ((offset, tap), (offset, tap))
        y = jnp.matmul(x.reshape((-1, cin)), kernel.transpose(2, 0, 1, 3).reshape(cin, KERNEL * KERNEL * self.features),
                       precision=self.precision).reshape((-1, h, w, KERNEL, KERNEL, self.features))
        yp = jnp.pad(y, ((0, 0), (1, 2), (1, 2), (0, 0), (0, 0), (0, 0)))
        rows = []
        for r in (0, 1):
            row = []
            for c in (0, 1):
                acc = 0.0
                for ro, kr in taps[r]:
                    for co, kc in taps[c]:
                        acc = acc + yp[:, ro:ro + h + 1, co:co + w + 1, kr, kc, :]
                row.append(acc)
            rows.append(jnp.stack(row, axis=3))            # (B, h+1, w+1, 2, out)
        y = jnp.stack(rows, axis=2)                         # (B, h+1, 2, w+1, 2, out)
        y = y.reshape((y.shape[0], 2 * h + 2, 2 * w + 2, self.features))
        return y[:, :out_h, :out_w, :] + bias


class Encoder(nn.Module):
    """x (B, H, W, n) normalised -> (mu, logvar), each (B, m). Section II-B."""

    cfg: VAEConfig

    @nn.compact
    def __call__(self, x):
        prec = _precision(self.cfg)
        for i, c in enumerate(self.cfg.channels):
            x = StridedConv(int(c), impl=_impl(self.cfg), precision=prec, name=f"conv{i}")(x)
            x = nn.relu(x)
        x = x.reshape((x.shape[0], -1))
        mu = nn.Dense(self.cfg.latent, precision=prec, name="fc_mu")(x)
        logvar = nn.Dense(self.cfg.latent, precision=prec, name="fc_logvar")(x)
        return mu, logvar


class Decoder(nn.Module):
    """z (B, m) -> x_hat (B, H, W, out_maps) in normalised units. Eq. (5), the encoder's mirror."""

    cfg: VAEConfig

    @nn.compact
    def __call__(self, z):
        cfg, prec = self.cfg, _precision(self.cfg)
        chans = tuple(int(c) for c in cfg.channels)
        h, w = encoder_shapes(cfg.map_shape, len(chans))[-1]
        x = nn.Dense(h * w * chans[-1], precision=prec, name="fc")(z)
        x = nn.relu(x).reshape((z.shape[0], h, w, chans[-1]))
        outs = chans[::-1][1:] + (cfg.out_maps,)  # 64, 32, out
        pads = _mirror_paddings(cfg.map_shape, len(chans))
        for i, (c, pad) in enumerate(zip(outs, pads)):
            x = StridedConvTranspose(c, pad, impl=_impl(self.cfg), precision=prec, name=f"deconv{i}")(x)
            if i < len(outs) - 1:
                x = nn.relu(x)
        return x  # linear output: normalised heights are unbounded


class VAE(nn.Module):
    """Full CNN-VAE. `__call__(x, eps)` takes eps explicitly so the loss is testable with fixed noise."""

    cfg: VAEConfig

    def setup(self):
        self.encoder = Encoder(self.cfg)
        self.decoder = Decoder(self.cfg)

    def __call__(self, x, eps):
        """x (B,H,W,n) normalised, eps (B,m) ~ N(0,I) -> (x_hat (B,H,W,out), mu, logvar)."""
        mu, logvar = self.encoder(x)
        z = reparameterize(mu, logvar, eps)
        return self.decoder(z), mu, logvar

    def encode(self, x):
        return self.encoder(x)

    def decode(self, z):
        return self.decoder(z)


def reparameterize(mu, logvar, eps):
    """Eq. (3): z = mu + sigma * eps with sigma = exp(log sigma^2 / 2)."""
    return mu + jnp.exp(0.5 * logvar) * eps


def param_shapes(cfg: VAEConfig):
    """The params pytree as ShapeDtypeStructs (traces the network once; compiles nothing)."""
    x = jax.ShapeDtypeStruct((1, *cfg.map_shape, cfg.history), jnp.float32)
    eps = jax.ShapeDtypeStruct((1, cfg.latent), jnp.float32)
    return jax.eval_shape(lambda k, x, e: VAE(cfg).init(k, x, e)["params"], jax.random.PRNGKey(0), x, eps)


def init_params(cfg: VAEConfig, key):
    """Fresh params: every kernel lecun_normal (truncated normal, std sqrt(1 / fan_in), fan_in =
    every axis but the last; flax's default for nn.Conv/Dense and the modules above), every bias
    zero. Drawn with numpy on the host, seeded from the JAX key: XLA:CPU takes seconds to compile
    each jax.random draw (measured on the 2-core box: 10 lecun_normal draws in one jit took 77 s,
    and `VAE.init` under jit 7-20 s), while these few arrays cost milliseconds on the host."""
    leaves, treedef = jax.tree_util.tree_flatten_with_path(param_shapes(cfg))
    try:
        seed = np.asarray(jax.random.key_data(key)).astype(np.uint64).tolist()
    except jax.errors.TracerArrayConversionError:  # traced (jit / eval_shape): the same init in JAX
        init = nn.initializers.lecun_normal()
        keys = jax.random.split(key, len(leaves))
        return jax.tree_util.tree_unflatten(treedef, [
            init(k, s.shape, jnp.float32) if jax.tree_util.keystr(p).endswith("['kernel']")
            else jnp.zeros(s.shape, jnp.float32) for k, (p, s) in zip(keys, leaves)])
    rng = np.random.default_rng(seed)
    vals = []
    for path, s in leaves:
        shape = tuple(s.shape)
        if jax.tree_util.keystr(path).endswith("['kernel']"):
            fan_in = int(np.prod(shape[:-1]))
            z = rng.standard_normal(shape)
            bad = np.abs(z) > 2.0
            while bad.any():  # truncate at 2 std by redrawing, as jax.random.truncated_normal
                z[bad] = rng.standard_normal(int(bad.sum()))
                bad = np.abs(z) > 2.0
            # .87962566103423978 = std of a standard normal truncated to [-2, 2] (as flax's variance_scaling)
            vals.append(jnp.asarray((z * np.sqrt(1.0 / fan_in) / 0.87962566103423978).astype(np.float32)))
        else:
            vals.append(jnp.zeros(shape, jnp.float32))
    return jax.tree_util.tree_unflatten(treedef, vals)


# ---------------------------------------------------------------- data layout / normalisation

def to_nhwc(maps, cfg: VAEConfig):
    """Raw maps in the dataset's layout -> (B, H, W, n) float32 (not yet normalised).

    history 1: (B, H, W) or (H, W); history n: (B, n, H, W) or (n, H, W), the dataset's
    window layout (oldest first, latest last; the latest map is channel n-1).
    """
    xp = jnp if isinstance(maps, jax.Array) else np
    maps = xp.asarray(maps, dtype=xp.float32)
    H, W = cfg.map_shape
    n = cfg.history
    if n == 1:
        check(maps.ndim in (2, 3) and tuple(maps.shape[-2:]) == (H, W),
              f"expected maps of shape (B, {H}, {W}) for history 1, got {tuple(maps.shape)}")
        maps = maps.reshape((-1, H, W))
        return maps[..., None]
    check(maps.ndim in (3, 4) and tuple(maps.shape[-3:]) == (n, H, W),
          f"expected map windows of shape (B, {n}, {H}, {W}) for history {n}, got {tuple(maps.shape)}")
    maps = maps.reshape((-1, n, H, W))
    return xp.transpose(maps, (0, 2, 3, 1))


def normalize(x, cfg: VAEConfig):
    """Metres (relative to the base) -> network units. Inverse: `denormalize`."""
    return (x - cfg.offset) / cfg.scale


def denormalize(x, cfg: VAEConfig):
    return x * cfg.scale + cfg.offset


def target_of(x, cfg: VAEConfig):
    """Reconstruction target for an input batch (B,H,W,n): all n maps (n-to-n) or the latest (n-to-1)."""
    return x if cfg.out_maps == cfg.history else x[..., -1:]
