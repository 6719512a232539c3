"""Layers the ViTs share (ECDPT, DINOv2)."""

from __future__ import annotations

import jax.numpy as jnp


def attention(q, k, v):
    """Softmax attention over heads-major (B, H, N, Dh) arrays, scale Dh**-0.5 (as torch SDPA).

    Written as plain batched matmuls on (B, H, N, Dh) with the softmax normalisation
    applied after the value product (N x Dh divides instead of N x N): on XLA:CPU this
    runs about 3x faster than the equivalent einsum over (B, N, H, Dh); the results agree
    to float32 rounding (~4e-7).
    """
    s = (q * q.shape[-1] ** -0.5) @ jnp.swapaxes(k, -1, -2)
    e = jnp.exp(s - jnp.max(s, axis=-1, keepdims=True))
    return (e @ v) / jnp.sum(e, axis=-1, keepdims=True)
