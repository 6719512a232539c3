"""GeM pooling and the trainable GeM heads: ECDPT token grids in, unit descriptors out.

:func:`gem` is the pure generalised mean over the spatial axes, :class:`GeM` the module with a
learnable exponent that :class:`~eventgem_jax.models.ecdpt.EcdptGeM` ends in; :class:`GemHead`
is what ``eventgem train-gem`` trains on cached token grids (p and an optional whitening);
:func:`apply_gem` puts a trained run onto an ``EcdptGeM`` (:class:`WhitenedGeM` when the run
learned a whitening), :func:`with_p` a fixed exponent (``evaluate --gem-p``, the paper's Table IV). A run directory holds ``gem.json`` and, with whitening, ``gem_params``.
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from eventgem_jax.checkpoint import read_json_record, restore_tree
from eventgem_jax.errors import EventGemError
from eventgem_jax.precision import full

RUN_FORMAT = 1
RUN_KIND = "eventgem-gem-training"


def gem(x: jax.Array, p, eps: float = 1e-6) -> jax.Array:
    """Generalised mean pooling over the spatial axes: ``mean(clamp(x, eps) ** p) ** (1/p)``.

    Args:
      x: (..., h, w, c) token grids.
      p: the exponent, a float or a traced scalar (it is learnable); finite and correct for
        every ``p >= 1`` (tested against float64 for p in [1, 20] and at 50 and 100).
      eps: the clamp, EventGeM's 1e-6.

    Returns:
      (..., c) pooled features. A channel at or below eps everywhere gives exactly eps.

    Computed as ``m * mean((v / m) ** p) ** (1/p)`` with ``v = clamp(x, eps)`` and ``m`` the
    per-channel maximum of ``v``: the generalised mean is homogeneous of degree one, so this is
    the same function as EventGeM's ``avg_pool2d(x.clamp(min=eps).pow(p), (h, w)).pow(1/p)``,
    but every power is of a number in (0, 1] and the mean is at least 1/(h*w). The naive form
    underflows ``eps ** p`` below float32's smallest normal number once p > 6.32 (XLA:CPU
    flushes it to zero: the value becomes 0 and its p-gradient NaN) and overflows large
    tokens at high p. ``m`` is held constant under differentiation (``stop_gradient``): by
    homogeneity its derivative terms cancel, so the gradients are exact without routing them
    through the argmax. This is the one GeM of the package (the ECDPT model and training
    both call it); at p = 5 it stays within the golden fixture's tolerance of the authors'
    naive form (tests/test_ecdpt.py, tests/test_gem.py).
    """
    p = jnp.asarray(p, x.dtype)
    v = jnp.maximum(x, eps)
    m = jax.lax.stop_gradient(jnp.max(v, axis=(-3, -2), keepdims=True))
    return m[..., 0, 0, :] * jnp.mean((v / m) ** p, axis=(-3, -2)) ** (1.0 / p)


def l2_normalize(x: jax.Array, eps: float = 1e-12) -> jax.Array:
    """``F.normalize(x, p=2, dim=-1, eps)``: ``x / max(||x||, eps)``.

    Written as ``x / sqrt(max(sum(x**2), eps**2))``, the same value, so that the gradient of a
    vector shorter than eps (a whitening that collapses a descriptor to 0) is finite: the
    gradient of ``||x||`` at 0 is 0/0.
    """
    return x / jnp.sqrt(jnp.maximum(jnp.sum(x * x, axis=-1, keepdims=True), eps * eps))


class GeM(nnx.Module):
    """GeM pooling whose exponent ``p`` is a learnable ``nnx.Param`` (init ``cfg.gem_p``)."""

    def __init__(self, p: float = 5.0, eps: float = 1e-6):
        self.p = nnx.Param(jnp.asarray(p, jnp.float32))
        self.eps = eps

    def __call__(self, x: jax.Array) -> jax.Array:
        return gem(full(x), self.p[...], self.eps)  # clamp and power in float32 under every precision


class GemHead(nnx.Module):
    """The trainable part: GeM exponent ``p`` and, optionally, a whitening ``W``, ``b``."""

    def __init__(self, dim: int, *, p: float = 5.0, whiten: bool = False, eps: float = 1e-6):
        self.p = nnx.Param(jnp.asarray(p, jnp.float32))
        self.eps = eps
        self.whiten = whiten
        if whiten:
            self.w = nnx.Param(jnp.eye(dim, dtype=jnp.float32))
            self.b = nnx.Param(jnp.zeros((dim,), jnp.float32))

    def __call__(self, tokens: jax.Array) -> jax.Array:
        """(B, h, w, c) token grids (any float dtype) -> (B, c) unit descriptors."""
        d = l2_normalize(gem(tokens.astype(jnp.float32), self.p[...], self.eps))
        if self.whiten:
            d = l2_normalize(d @ self.w[...] + self.b[...])
        return d


def load_gem(run_dir) -> tuple[float, dict | None]:
    """(p, whitening {"w", "b"} or None) from a ``train-gem`` run directory."""

    meta = read_json_record(run_dir, "gem.json", label="train-gem result", fmt=RUN_FORMAT, kind=RUN_KIND,
                            record="train-gem result", missing="a train-gem run directory")
    if not meta.get("whiten"):
        return float(meta["p"]), None
    try:
        params = restore_tree(os.path.join(os.fspath(run_dir), "gem_params"))
    except Exception as exc:  # noqa: BLE001
        raise EventGemError(f"{os.fspath(run_dir)}: cannot read gem_params ({exc})") from None
    return float(meta["p"]), {"w": np.asarray(params["w"]), "b": np.asarray(params["b"])}


class WhitenedGeM(nnx.Module):
    """An ``EcdptGeM`` followed by a learned whitening: ``l2(model(x) @ w + b)``."""

    def __init__(self, model, w, b):
        self.model = model
        self.backbone = model.backbone  # DescriptorExtractor checks its input through it
        self.w = nnx.Param(jnp.asarray(w, jnp.float32))
        self.b = nnx.Param(jnp.asarray(b, jnp.float32))

    def __call__(self, x):
        return l2_normalize(self.model(x) @ self.w[...] + self.b[...])


def check_p(p, what: str = "GeM p") -> float:
    """``p`` as a float; a one-line error unless it is finite and positive."""
    try:
        v = float(p)
    except (TypeError, ValueError):
        raise EventGemError(f"{what} must be a number, got {p!r}") from None
    if not (np.isfinite(v) and v > 0):
        raise EventGemError(f"{what} must be positive and finite, got {p}")
    return v


def with_p(model, p):
    """``model`` (an ``EcdptGeM``) pooling with the fixed exponent ``p`` in place of its own."""
    model.gem.p[...] = jnp.asarray(check_p(p), jnp.float32)
    return model


def apply_gem(model, run_dir):
    """``model`` (an ``EcdptGeM``) with the trained p of ``run_dir`` (and its whitening, if any).

    The descriptor equals :class:`GemHead` applied to the backbone's token grids."""
    p, wh = load_gem(run_dir)
    model.gem.p[...] = jnp.asarray(p, jnp.float32)
    if wh is None:
        return model
    dim = model.cfg.embed_dim
    if wh["w"].shape != (dim, dim):
        raise EventGemError(f"{os.fspath(run_dir)}: whitening {wh['w'].shape} does not fit the model's {dim}-d "
                            f"descriptor")
    return WhitenedGeM(model, wh["w"], wh["b"])
