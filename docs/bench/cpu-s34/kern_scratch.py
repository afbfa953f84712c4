"""Session 34 scratch (screen only, not used by the package): the first K0 and Gram kernels, with the Gram
kernel in two forms (B: Bt = L⁻¹Āᵀ, S = BtᵀBt, as later committed in qp/fused.py; C: C = ĀL⁻ᵀ, S = CCᵀ).
Compiled by screen_variants.py."""
import functools

import jax
import jax.numpy as jnp

from mjx_loco.qp import fused
from mjx_loco.qp.fused import HIGHEST, _NSTAT, _mask2, _pow2, _program_specs

X3 = jax.lax.DotAlgorithmPreset.TF32_TF32_F32_X3


def _dg(a, b, ca, cb, prec):
    p = (HIGHEST, HIGHEST) if prec == "ieee" else X3
    return jax.lax.dot_general(a, b, (((ca,), (cb,)), ((), ())), precision=p,
                               preferred_element_type=jnp.float32)


def _k_kernel(P_ref, A_ref, r_ref, K_ref, dK_ref, st_ref, *, n, m, rows, sigma, max_cond, prec):
    from jax.experimental.pallas import triton as plt
    N, M = P_ref.shape[-1], A_ref.shape[-2]
    iN = jax.lax.broadcasted_iota(jnp.int32, (N,), 0)
    iM = jax.lax.broadcasted_iota(jnp.int32, (M,), 0)
    P = plt.load(P_ref, mask=_mask2(n, n, N, N), other=0.0)
    A = plt.load(A_ref, mask=_mask2(rows, n, M, N), other=0.0)
    r = plt.load(r_ref, mask=iM < m, other=1.0)
    K = P + _dg(A, A * r[:, None], 0, 0, prec)
    kmax = jnp.max(jnp.sum(jnp.abs(K), axis=1))
    sig = jnp.maximum(sigma, kmax / max_cond)
    sig = jnp.where(jnp.abs(sig) < jnp.inf, sig, sigma)
    eye = jax.lax.broadcasted_iota(jnp.int32, (N, N), 0) == jax.lax.broadcasted_iota(jnp.int32, (N, N), 1)
    dg = jnp.sum(jnp.where(eye, K, 0.0), axis=1)
    dK = jnp.sqrt(jnp.maximum(jnp.abs(dg + sig), sig))
    dK = jnp.where(jnp.abs(dK) < jnp.inf, dK, 1.0)
    plt.store(K_ref, K, mask=_mask2(n, n, N, N))
    plt.store(dK_ref, dK, mask=iN < n)
    iS = jax.lax.broadcasted_iota(jnp.int32, st_ref.shape, 0)
    st_ref[...] = jnp.where(iS == 0, sig, 0.0)


def k_call(P, A, rho, sigma, max_cond, prec="ieee", warps=4, interpret=None):
    """K0 = P + Aᵀdiag(ρ)A (A: (B, rows, n), rows ≥ m, zero past m), σ (B,), dK (B, n): admm._k_matrix."""
    from jax.experimental import pallas as pl
    Bn, n = P.shape[0], P.shape[-1]
    rows, m = A.shape[-2], rho.shape[-1]
    N, M = _pow2(n), _pow2(rows)
    f32 = jnp.float32
    interpret, vec, mat, kw = _program_specs(warps, interpret)
    kernel = functools.partial(_k_kernel, n=n, m=m, rows=rows, sigma=float(sigma), max_cond=float(max_cond),
                               prec=prec)
    K, dK, st = pl.pallas_call(
        kernel,
        out_shape=(jax.ShapeDtypeStruct((Bn, n, n), f32), jax.ShapeDtypeStruct((Bn, n), f32),
                   jax.ShapeDtypeStruct((Bn, _NSTAT), f32)),
        grid=(Bn,),
        in_specs=[mat(N, N), mat(M, N), vec(M)],
        out_specs=(mat(N, N), vec(N), vec(_NSTAT)),
        interpret=interpret, name="mjx_loco_qp_k", **kw,
    )(P.astype(f32), A.astype(f32), rho.astype(f32))
    return K, st[:, 0], dK


def _gram_kernel(L_ref, A_ref, Bt_ref, S_ref, *, n, rows, form, prec):
    from jax.experimental.pallas import triton as plt
    N, M = L_ref.shape[-1], A_ref.shape[-2]
    L = plt.load(L_ref, mask=_mask2(n, n, N, N), other=0.0)
    A = plt.load(A_ref, mask=_mask2(rows, n, M, N), other=0.0)
    if form == "C":         # C = Ā L⁻ᵀ = Btᵀ (M, N); S = C Cᵀ
        C = _dg(A, L, 1, 1, prec)
        S = _dg(C, C, 1, 1, prec)
        Bt = C.T
    else:                   # Bt = L⁻¹ Āᵀ (N, M); S = Btᵀ Bt
        Bt = _dg(L, A, 1, 1, prec)
        S = _dg(Bt, Bt, 0, 0, prec)
    plt.store(Bt_ref, Bt, mask=_mask2(n, rows, N, M))
    plt.store(S_ref, S, mask=_mask2(rows, rows, M, M))


def gram_call(L, A, form="B", prec="ieee", warps=4, interpret=None):
    """Bt = L Aᵀ (B, n, rows) and S = Btᵀ Bt (B, rows, rows) from L (B, n, ≥n) (columns past n
    ignored) and A (B, rows, n)."""
    from jax.experimental import pallas as pl
    Bn, n = L.shape[0], L.shape[1]
    rows = A.shape[-2]
    N, M = _pow2(n), _pow2(rows)
    f32 = jnp.float32
    interpret, vec, mat, kw = _program_specs(warps, interpret)
    kernel = functools.partial(_gram_kernel, n=n, rows=rows, form=form, prec=prec)
    return pl.pallas_call(
        kernel,
        out_shape=(jax.ShapeDtypeStruct((Bn, n, rows), f32), jax.ShapeDtypeStruct((Bn, rows, rows), f32)),
        grid=(Bn,),
        in_specs=[mat(N, N), mat(M, N)],
        out_specs=(mat(N, M), mat(M, M)),
        interpret=interpret, name="mjx_loco_qp_gram", **kw,
    )(L.astype(f32), A.astype(f32))
