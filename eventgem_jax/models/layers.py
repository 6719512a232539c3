"""Layers the networks share: attention (ECDPT, DINOv2) and GELU (those two and SuperEvent)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx


def gelu(x, approximate: bool = False):
    """torch's ``nn.GELU``: exact ``x/2 (1 + erf(x/sqrt 2))``, or its tanh form when ``approximate``.

    The exact form is written as torch writes it, with ``erf``: ``jax.nn.gelu`` goes through
    ``erfc`` of ``-x/sqrt 2`` instead, whose two-branch rational approximation costs twice
    as much on XLA:CPU (0.73 vs 0.36 ms on a 514x1536 ViT-S MLP activation, where a bare
    multiply is 0.28 ms) for no gain in agreement with torch (both within 1.2e-6 of it).
    """
    if approximate:
        return jax.nn.gelu(x, approximate=True)
    return 0.5 * x * (1.0 + jax.lax.erf(x * np.float32(0.7071067811865476)))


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


class Attention(nnx.Module):
    """timm / DINOv2 multi-head self-attention: one qkv Linear, :func:`attention`, proj."""

    def __init__(self, dim: int, num_heads: int, *, qkv_bias: bool = True, rngs: nnx.Rngs):
        self.num_heads = num_heads
        self.qkv = nnx.Linear(dim, 3 * dim, use_bias=qkv_bias, rngs=rngs)
        self.proj = nnx.Linear(dim, dim, rngs=rngs)

    def __call__(self, x):
        b, n, d = x.shape
        # torch: reshape(B, N, 3, heads, head_dim): [q | k | v], head_dim consecutive rows a head.
        qkv = self.qkv(x).reshape(b, n, 3, self.num_heads, d // self.num_heads)
        q, k, v = jnp.transpose(qkv, (2, 0, 3, 1, 4))  # (3, B, H, N, Dh)
        return self.proj(jnp.swapaxes(attention(q, k, v), 1, 2).reshape(b, n, d))
