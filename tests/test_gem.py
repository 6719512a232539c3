"""GeM pooling: finite and correct at every p (float64 references), golden parity at p = 5.

The float64 references are the naive formula and its analytic derivatives evaluated in numpy
float64, where ``eps ** p`` (1e-120 at p = 20) and ``1000 ** 20`` are both representable:
value ``G = M ** (1/p)`` with ``M = mean(v ** p)``, ``v = max(x, eps)``;
``dG/dp = G * (mean(v**p log v) / (p M) - log(M) / p**2)``;
``dG/dx_i = [x_i > eps] * v_i ** (p-1) * M ** (1/p - 1) / n``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import shared_path

from eventgem_jax.models.gem import GemHead, gem, l2_normalize

EPS = 1e-6
P_GRID = [1.0, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0, 6.3, 6.4, 7.5, 10.0, 15.0, 20.0]
# about 3x the worst case measured over P_GRID x INPUTS on XLA:CPU (value 4.9e-7 relative,
# dG/dp 5.6e-7, dG/dx 5.9e-7; experiments/results/gem_stability.md)
TOL_VALUE = 1.5e-6
TOL_GRAD_P = 1.5e-6
TOL_GRAD_X = 2e-6


def _inputs() -> dict:
    rng = np.random.default_rng(0)
    h = w = 6
    out = {}
    out["layernorm-like"] = rng.normal(size=(2, h, w, 8))
    x = rng.uniform(0, 3, size=(2, h, w, 8))
    x[0, ..., 0] = -1.0  # negative at every token: the underflow case (exactly eps)
    x[1, ..., 1] = -rng.uniform(0.1, 2, size=(h, w))
    x[0, ..., 2] = 3e-6 * rng.uniform(0.5, 1.5, size=(h, w))  # just above eps everywhere
    x[1, ..., 3] = np.where(rng.random((h, w)) < 0.9, -1.0, 2.0)  # eps almost everywhere, a few peaks
    out["underflow"] = x
    big = rng.uniform(0, 1000, size=(2, h, w, 8))  # 1000 ** 20 overflows float32 in the naive form
    big[..., 0] = 1e-3 * rng.random((2, h, w))
    out["large"] = big
    return {k: v.astype(np.float32) for k, v in out.items()}


INPUTS = _inputs()


def gem64(x, p):
    """(value, dG/dp, dG/dx) in float64 (see the module docstring).

    The powers are taken of ``v / max(v)`` (the formulas are homogeneous: ``v ** p`` and ``M``
    both carry ``max ** p``, which cancels) only so that float64 itself does not underflow at
    p = 100 (1e-6 ** 100); for p <= 20 this changes nothing at float64 precision."""
    x = np.asarray(x, np.float64)
    v = np.maximum(x, EPS)
    s = v.max(axis=(-3, -2), keepdims=True)
    n = x.shape[-3] * x.shape[-2]
    vp = (v / s) ** p  # v ** p / s ** p
    m = vp.mean(axis=(-3, -2))  # M / s ** p
    s = s[..., 0, 0, :]
    g = s * m ** (1 / p)
    log_m = np.log(m) + p * np.log(s)
    dp = g * ((vp * np.log(v)).mean(axis=(-3, -2)) / (p * m) - log_m / p ** 2)
    dx = (x > EPS) * (v / s[..., None, None, :]) ** (p - 1) * (m ** (1 / p - 1))[..., None, None, :] / n
    return g, dp, dx


@jax.jit
def _jax_parts(x, p):
    """(value, per-channel dG/dp, dG/dx of sum(G)) from the float32 ``gem``; p traced (one compile)."""
    val = gem(x, p)
    dp = jax.jacfwd(lambda q: gem(x, q))(p)  # (..., c): one column per channel
    dx = jax.grad(lambda y: jnp.sum(gem(y, p)))(x)
    return val, dp, dx


def max_errors(x, p) -> dict:
    """Max error of value (relative), dG/dp (relative to max(G, |dG/dp|)) and dG/dx (relative to
    the channel's largest |dG/dx|) against float64; used by experiments/gem_stability.py too."""
    val, dp, dx = (np.asarray(a) for a in _jax_parts(jnp.asarray(x), jnp.float32(p)))
    g, dp64, dx64 = gem64(x, p)
    finite = bool(np.isfinite(val).all() and np.isfinite(dp).all() and np.isfinite(dx).all())
    return {"finite": finite, "value": float(np.max(np.abs(val - g) / g)),
            "grad_p": float(np.max(np.abs(dp - dp64) / np.maximum(g, np.abs(dp64)))),
            "grad_x": float(np.max(np.abs(dx - dx64) / np.maximum(np.abs(dx64).max(axis=(-3, -2), keepdims=True),
                                                                   1e-300)))}


@pytest.mark.parametrize("name", sorted(INPUTS))
@pytest.mark.parametrize("p", P_GRID)
def test_value_and_gradients_equal_float64(name, p):
    err = max_errors(INPUTS[name], p)
    assert err["finite"], err
    assert err["value"] <= TOL_VALUE and err["grad_p"] <= TOL_GRAD_P and err["grad_x"] <= TOL_GRAD_X, err


@pytest.mark.slow
@pytest.mark.parametrize("p", [6.3, 6.4, 7.5, 20.0, 50.0, 100.0])
def test_issue_case_channel_negative_everywhere_stays_eps(p):
    """The issue's reproduction: (1, 14, 14, 2), channel 0 all -1, channel 1 all 0.5."""
    x = np.stack([-np.ones((14, 14)), np.full((14, 14), 0.5)], axis=-1)[None].astype(np.float32)
    val = np.asarray(gem(jnp.asarray(x), p))
    np.testing.assert_array_equal(val, np.array([[1e-6, 0.5]], np.float32))
    g = jax.grad(lambda q: jnp.sum(gem(jnp.asarray(x), q)))(jnp.float32(p))
    assert float(g) == 0.0  # both channels are constant: G does not depend on p


@pytest.mark.parametrize("p", [50.0, 100.0])
def test_very_high_p_tends_to_the_max_and_stays_finite(p):
    x = INPUTS["large"]
    err = max_errors(x, p)
    assert err["finite"] and err["value"] <= TOL_VALUE and err["grad_p"] <= TOL_GRAD_P, err
    val = np.asarray(gem(jnp.asarray(x), p))
    assert (val <= np.maximum(x, EPS).max(axis=(1, 2)) * (1 + 1e-6)).all()


def test_jit_equals_eager_and_l2_normalize_has_a_finite_gradient_at_zero():
    x = jnp.asarray(INPUTS["underflow"])
    np.testing.assert_array_equal(np.asarray(jax.jit(gem)(x, 7.5)), np.asarray(gem(x, 7.5)))
    v = np.random.default_rng(1).normal(size=(3, 5)).astype(np.float32)
    np.testing.assert_allclose(np.asarray(l2_normalize(jnp.asarray(v))),
                               v / np.linalg.norm(v.astype(np.float64), axis=-1, keepdims=True), rtol=3e-7)
    g = jax.grad(lambda y: jnp.sum(l2_normalize(y)))(jnp.zeros((2, 5)))
    assert np.isfinite(np.asarray(g)).all()


@pytest.mark.slow
def test_collapsed_whitening_has_finite_gradients():
    """A whitening that maps descriptors to 0 (W = 0, b = 0): the old ``x / max(||x||, eps)``
    had a NaN gradient there (the norm's gradient at 0)."""
    from flax import nnx

    head = GemHead(8, p=5.0, whiten=True)
    head.w[...] = jnp.zeros((8, 8))
    graphdef, params, rest = nnx.split(head, nnx.Param, ...)
    x = jnp.asarray(INPUTS["underflow"])

    def loss(params):
        return jnp.sum(nnx.merge(graphdef, params, rest)(x) * jnp.arange(8.0))

    grads = jax.grad(loss)(params)
    assert all(np.isfinite(np.asarray(g)).all() for g in jax.tree.leaves(grads))


@pytest.mark.golden
def test_golden_gem_at_p5_from_the_authors_tokens():
    """GeM alone on the fixture's ``patch_tokens`` against EventGeM's ``avg_pool2d`` GeM (p = 5)."""
    with np.load(shared_path("golden", "ecdpt", "cases.npz")) as d:
        tokens, want, want_l2 = d["patch_tokens"], d["gem"], d["gem_l2"]
    grid = jnp.asarray(tokens.reshape(-1, 14, 14, tokens.shape[-1]))
    got = np.asarray(jax.jit(gem)(grid, 5.0))
    np.testing.assert_allclose(got, want, rtol=0, atol=2e-6)  # tests/test_ecdpt.py's TOL_GEM
    np.testing.assert_allclose(np.asarray(l2_normalize(jnp.asarray(got))), want_l2, rtol=0, atol=1.5e-7)
    # channels negative at every token (22 here): ours gives eps exactly, the authors' naive
    # avg_pool2d(eps ** 5) ** 0.2 one float32 ulp above it
    neg = tokens.reshape(-1, 196, tokens.shape[-1]).max(axis=1) < 1e-6
    assert neg.sum() == 22
    np.testing.assert_array_equal(got[neg], np.float32(1e-6))
    np.testing.assert_allclose(want[neg], 1e-6, rtol=3e-7)
