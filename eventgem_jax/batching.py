"""Running a per-window function over a batch on XLA:CPU.

A whole batch as one graph is slower per window on CPU than batch 1 (its activations
outgrow the caches), so the networks loop over windows with ``jax.lax.map``. :func:`map_pairs`
is that loop with two windows a step, each its own copy of the per-window graph: XLA's
runtime overlaps the two, so the small ops that leave one core idle in a batch-1 graph
(LayerNorms, residuals, reductions) fill it with the other window's work. Every window is
still computed by the batch-1 graph, bit for bit.

Measured on the 2-core CPU, A/B in one process, against one window a step: Depth AnyEvent
1-8% less wall time a window at batch 8 (12-14% together with DINOv2's query halves),
SuperEvent + keypoint extraction 5-7% (82 -> 76-78 ms a window at 240x320).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def map_pairs(fn, xs):
    """``jax.lax.map(fn, xs)`` with two items a step as independent graphs (an odd last item alone).

    Args:
        fn: one item (the pytree ``xs`` without its leading axis) -> a pytree of arrays.
        xs: a pytree whose leaves share the leading (batch) axis.

    Returns:
        fn's outputs stacked along a new leading axis, in order.
    """
    n = jax.tree.leaves(xs)[0].shape[0]
    paired = n // 2 * 2

    def step(pair):
        outs = [fn(jax.tree.map(lambda a: a[j], pair)) for j in range(2)]
        return jax.tree.map(lambda *a: jnp.stack(a), *outs)

    parts = []
    if paired:
        pairs = jax.tree.map(lambda a: a[:paired].reshape(paired // 2, 2, *a.shape[1:]), xs)
        parts.append(jax.tree.map(lambda a: a.reshape(paired, *a.shape[2:]), jax.lax.map(step, pairs)))
    if n % 2:
        parts.append(jax.tree.map(lambda a: a[None], fn(jax.tree.map(lambda a: a[n - 1], xs))))
    return parts[0] if len(parts) == 1 else jax.tree.map(lambda *a: jnp.concatenate(a), *parts)
