"""batching.map_pairs: jax.lax.map with two items a step, as independent graphs."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from eventgem_jax.backend import map_pairs


def _fn(item):  # a pytree in, a pytree out; matmul + reduction + softmax, so XLA has work to fuse
    x, w = item["x"], item["w"]
    h = jax.nn.softmax(x @ w, axis=-1)
    return {"y": h @ w.T, "s": jnp.sum(h * x[:, :1], axis=0), "n": jnp.argmax(h, axis=-1)}


@pytest.mark.parametrize("n", [1, 2, 3, 4, 7])
def test_map_pairs_equals_lax_map(n):
    rng = np.random.default_rng(n)
    xs = {"x": rng.standard_normal((n, 33, 16)).astype(np.float32),
          "w": rng.standard_normal((n, 16, 24)).astype(np.float32)}
    want = jax.jit(lambda t: jax.lax.map(_fn, t))(xs)
    got = jax.jit(lambda t: map_pairs(_fn, t))(xs)
    assert jax.tree.structure(got) == jax.tree.structure(want)
    for g, w in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
        assert g.shape == w.shape and g.dtype == w.dtype
        np.testing.assert_array_equal(np.asarray(g), np.asarray(w))  # same graph per item: bit for bit
    # and each item is what fn gives it alone
    for i in range(n):
        alone = jax.jit(_fn)(jax.tree.map(lambda a: a[i], xs))
        np.testing.assert_array_equal(np.asarray(got["y"][i]), np.asarray(alone["y"]))


def test_map_pairs_keeps_none_leaves():
    x = np.arange(15, dtype=np.float32).reshape(5, 3)
    y, none = jax.jit(lambda a: map_pairs(lambda t: (t[0] * 2, t[1]), (a, None)))(x)
    assert none is None
    np.testing.assert_array_equal(np.asarray(y), x * 2)
