"""Layers the networks share: attention (ECDPT, DINOv2), GELU (those two and SuperEvent), 1x1 convs,
the ConvLSTM cell (E2VID, RecDAv2)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from eventgem_jax.backend import policy
from eventgem_jax.precision import at_use, full


def gelu(x, approximate: bool = False):
    """torch's ``nn.GELU``: exact ``x/2 (1 + erf(x/sqrt 2))``, or its tanh form when ``approximate``.

    The exact form is written as torch writes it, with ``erf``: ``jax.nn.gelu`` goes through
    ``erfc`` of ``-x/sqrt 2`` instead, whose two-branch rational approximation costs more
    on XLA:CPU for no gain in agreement with torch (both within 1.2e-6 of it; figures in
    ``experiments/results/design_measurements.md``).
    """
    if approximate:
        return jax.nn.gelu(x, approximate=True)
    return 0.5 * x * (1.0 + jax.lax.erf(x * np.float32(0.7071067811865476)))


def attention(q, k, v, *, query_chunks: int = 1):
    """Softmax attention over heads-major (B, H, N, Dh) arrays, scale Dh**-0.5 (as torch SDPA).

    Written as plain batched matmuls on (B, H, N, Dh) with the softmax normalisation
    applied after the value product (N x Dh divides instead of N x N), which XLA:CPU runs
    faster than the equivalent einsum over (B, N, H, Dh); the results agree to float32
    rounding (~4e-7).

    ``query_chunks > 1`` splits the queries into that many consecutive runs, each attending
    to all keys as its own graph. Every query row is computed exactly as before
    (bit-identical), but XLA's runtime overlaps the chunks, and each chunk's score matrix is a
    fraction of the whole, which helps XLA:CPU's caches (:class:`Attention` asks the backend
    policy, :mod:`eventgem_jax.backend`, whether to split).
    """
    if query_chunks > 1:
        n = q.shape[-2]
        step = -(-n // query_chunks)
        return jnp.concatenate([attention(q[..., i:i + step, :], k, v) for i in range(0, n, step)], axis=-2)
    s = full((q * q.shape[-1] ** -0.5) @ jnp.swapaxes(k, -1, -2))  # the softmax in float32 (eventgem_jax.precision)
    e = jnp.exp(s - jnp.max(s, axis=-1, keepdims=True))
    return (e.astype(v.dtype) @ v) / jnp.sum(e, axis=-1, keepdims=True)


class Attention(nnx.Module):
    """timm / DINOv2 multi-head self-attention: one qkv Linear, :func:`attention`, proj."""

    def __init__(self, dim: int, num_heads: int, *, qkv_bias: bool = True, split_queries: bool = False,
                 rngs: nnx.Rngs):
        self.num_heads = num_heads
        # split_queries: run attention() in the backend policy's query chunks (a speed setting,
        # never a result; DINOv2's 514-token score matrices gain from it on CPU, ECDPT's do not).
        self.split_queries = split_queries
        self.qkv = nnx.Linear(dim, 3 * dim, use_bias=qkv_bias, rngs=rngs)
        self.proj = nnx.Linear(dim, dim, rngs=rngs)

    def __call__(self, x):
        b, n, d = x.shape
        # torch: reshape(B, N, 3, heads, head_dim): [q | k | v], head_dim consecutive rows a head.
        qkv = self.qkv(x).reshape(b, n, 3, self.num_heads, d // self.num_heads)
        q, k, v = jnp.transpose(qkv, (2, 0, 3, 1, 4))  # (3, B, H, N, Dh)
        chunks = policy().attention_query_chunks if self.split_queries else 1
        return self.proj(jnp.swapaxes(attention(q, k, v, query_chunks=chunks), 1, 2).reshape(b, n, d))


class PointwiseConv(nnx.Conv):
    """``nn.Conv2d(i, o, 1)``: an ``nnx.Conv`` with a 1x1 kernel (same parameters, ``kernel``
    (1, 1, i, o) and ``bias``), computed as a matmul over the channel axis (in its compute ``dtype``,
    as ``nnx.Conv`` would, :mod:`eventgem_jax.precision`).

    XLA:CPU runs a 1x1 convolution through its convolution kernel well below its matmul
    speed (figures in ``experiments/results/design_measurements.md``). Same result bit for
    bit at 64 -> 64 channels; at 32 -> 1 within 2.4e-7 (another summation order).
    """

    def __init__(self, i: int, o: int, *, use_bias: bool = True, rngs: nnx.Rngs):
        super().__init__(i, o, (1, 1), padding="VALID", use_bias=use_bias, rngs=rngs)

    def __call__(self, x):
        if self.bias is None:
            x, k = at_use(self.dtype, x, self.kernel[...][0, 0])
            return x @ k
        x, k, b = at_use(self.dtype, x, self.kernel[...][0, 0], self.bias[...])
        return x @ k + b


class ConvLSTM(nnx.Module):
    """The ConvLSTM cell of E2VID (rpg_e2vid ``model/submodules.py``) and of RecDAv2's recurrent head.

    gates = ``Gates``(concat(x, h)), a 3x3 convolution (padding 1, with bias) from ``cin + hidden``
    to ``4 * hidden`` channels, chunked [input, forget (remember), output, cell];
    c' = sigmoid(f) c + sigmoid(i) tanh(g), h' = sigmoid(o) tanh(c'). The parameters are
    ``Gates.kernel`` (3, 3, cin + hidden, 4 hidden) and ``Gates.bias``, the torch tree's
    ``recurrent_block.Gates`` in both models. The state update runs in float32 whatever the
    compute precision (:func:`eventgem_jax.precision.full`): errors there would accumulate
    window after window.
    """

    def __init__(self, cin: int, hidden: int, *, rngs: nnx.Rngs):
        self.Gates = nnx.Conv(cin + hidden, 4 * hidden, (3, 3), padding=((1, 1), (1, 1)), use_bias=True, rngs=rngs)

    def __call__(self, x, state):
        """``x`` (B, H, W, cin), ``state`` (h, c) each (B, H, W, hidden) -> (h', c')."""
        h, c = state
        gates = full(self.Gates(jnp.concatenate([x, h], axis=-1)))
        i, f, o, g = jnp.split(gates, 4, axis=-1)
        c = jax.nn.sigmoid(f) * c + jax.nn.sigmoid(i) * jnp.tanh(g)
        return jax.nn.sigmoid(o) * jnp.tanh(c), c
