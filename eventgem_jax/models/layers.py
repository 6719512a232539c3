"""Layers the ViTs share (ECDPT, DINOv2)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

# Most bytes of (batch, heads, N, N) float32 scores one attention step materialises. XLA:CPU
# fuses the whole softmax attention of a step into one kernel; once its scores outgrow the
# caches it runs several times slower per window (DINOv2 at 266x378: 514 tokens, 6.3 MB of
# scores a window; 8 windows at once took 3-4x as long per window as one). Larger batches
# are therefore split into steps of whole windows under this size (jax.lax.map).
SCORE_BYTES_PER_STEP = 8 << 20


def _softmax_attention(q, k, v):
    s = (q * q.shape[-1] ** -0.5) @ jnp.swapaxes(k, -1, -2)
    e = jnp.exp(s - jnp.max(s, axis=-1, keepdims=True))
    return (e @ v) / jnp.sum(e, axis=-1, keepdims=True)


def attention(q, k, v):
    """Softmax attention over heads-major (B, H, N, Dh) arrays, scale Dh**-0.5 (as torch SDPA).

    Written as plain batched matmuls on (B, H, N, Dh) with the softmax normalisation
    applied after the value product (N x Dh divides instead of N x N): on XLA:CPU this
    runs about 3x faster than the equivalent einsum over (B, N, H, Dh); the results agree
    to float32 rounding (~4e-7). Batches whose scores exceed ``SCORE_BYTES_PER_STEP`` run
    as a loop over groups of whole windows, each computed exactly as a batch of that size.
    """
    b, h, n, _ = q.shape
    per_window = h * n * k.shape[-2] * 4
    step = max(1, min(b, SCORE_BYTES_PER_STEP // per_window))
    while b % step:
        step -= 1
    if step == b:
        return _softmax_attention(q, k, v)
    group = lambda a: a.reshape(b // step, step, *a.shape[1:])
    out = jax.lax.map(lambda qkv: _softmax_attention(*qkv), (group(q), group(k), group(v)))
    return out.reshape(b, h, n, v.shape[-1])
