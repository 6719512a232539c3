"""The layers the networks share (models/layers.py) against torch's own ops."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from eventgem_jax.models.layers import attention, gelu


@pytest.mark.torch
@pytest.mark.parametrize("approximate", [False, True])
def test_gelu_matches_torch(approximate):
    import torch

    # Dense over the range where GELU is neither 0 nor x, plus the tails and exact zeros.
    x = np.concatenate([np.linspace(-12, 12, 200_001), [0.0, -0.0, -40.0, 40.0, -1e-30]]).astype(np.float32)
    ours = np.asarray(jax.jit(lambda v: gelu(v, approximate=approximate))(x))
    ref = torch.nn.functional.gelu(torch.from_numpy(x), approximate="tanh" if approximate else "none").numpy()
    # float32 erf/tanh of two libraries: a few ulp of the result (|x| <= 12: <= 2.4e-6).
    np.testing.assert_allclose(ours, ref, rtol=4e-7, atol=1.2e-6)
    assert np.all(ours[x <= -12] == 0.0) and np.all(ours[x >= 12] == x[x >= 12])  # the tails, exactly


@pytest.mark.torch
def test_attention_matches_torch_sdpa():
    import torch

    rng = np.random.default_rng(0)
    # ViT-S/14 on a 266x378 input: 6 heads of 64 over 514 tokens; q, k scaled so the softmax
    # is peaked (logit std ~9), where float32 rounding of the logits is amplified most.
    q, k, v = (rng.standard_normal((2, 6, 514, 64)).astype(np.float32) * s for s in (3.0, 3.0, 1.0))
    ours = np.asarray(jax.jit(attention)(q, k, v))
    ref = torch.nn.functional.scaled_dot_product_attention(*map(torch.from_numpy, (q, k, v))).numpy()
    exact = torch.nn.functional.scaled_dot_product_attention(
        *(torch.from_numpy(a.astype(np.float64)) for a in (q, k, v))).numpy()
    # The float32 noise floor is torch's own error against float64: ours may be at most twice it.
    torch_err, our_err = np.abs(ref - exact).max(), np.abs(ours - exact).max()
    assert 0 < torch_err < 1e-4
    assert our_err <= 2 * torch_err, (our_err, torch_err)
    np.testing.assert_allclose(ours, ref, rtol=0, atol=3 * torch_err)


@pytest.mark.parametrize("chunks", [2, 3])
def test_attention_query_chunks_are_bit_identical(chunks):
    # Chunking is a speed setting: every query row is computed exactly as unchunked (514 rows:
    # 2 x 257, and 172 + 172 + 170 for thirds).
    rng = np.random.default_rng(1)
    q, k, v = (rng.standard_normal((2, 6, 514, 64)).astype(np.float32) for _ in range(3))
    whole = np.asarray(jax.jit(attention)(q, k, v))
    chunked = np.asarray(jax.jit(lambda *a: attention(*a, query_chunks=chunks))(q, k, v))
    np.testing.assert_array_equal(chunked, whole)
