"""PCA whitening of global descriptors, fitted on the reference bank only (EventGeM HEAD 0611d85).

The authors' current EventGeM (``eventgem/feature_extraction.py`` ``fit_whitening``, golden
fixture ``shared/golden/eventgem_se``) whitens its 128-d SuperEvent GeM descriptors with a
transform fitted on the **reference** bank G (N, D) alone, never on queries, in float32:

* ``mean = G.mean(0)``;
* ``U, S, Vh = svd(G - mean)`` (thin), ``k = min(N, D)`` components, the rows of ``Vh``;
* ``scale = 1 / sqrt(max(S**2 / max(N - 1, 1), 1e-8))`` (the eps is on the eigenvalue);
* ``transform(x) = ((x - mean) @ Vh.T) * scale``, then L2 normalisation (``F.normalize``,
  eps 1e-12), and cosine similarity references x queries.

:func:`fit_whitening` reproduces that transform exactly (LAPACK's float32 SVD, as torch's);
:func:`whiten` applies it under jit (one matmul), so an offline bank, a deployed query and
``eventgem describe --whiten-on`` whiten a descriptor by the same arithmetic.

**Small banks.** With N <= D (128 for SuperEvent) the centred bank has rank N - 1: its last
direction's singular value is rounding noise (about 3e-7 on the fixture's 10-window bank), its
scale is clamped to 1e4, and a query's projection on that arbitrary direction dominates the
whitened descriptor (the golden README measures it: fp64 gives another similarity matrix, by up
to 0.13). The transform is reproduced as the authors compute it, and :func:`small_bank_warning`
says what to do about it (:func:`fit_whitening` issues it as a :class:`WhiteningWarning`).
"""

from __future__ import annotations

import dataclasses
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from eventgem_jax.errors import EventGemError
from eventgem_jax.models.gem import l2_normalize

__all__ = ["EIGEN_EPS", "Whitening", "WhiteningWarning", "apply_whitening", "fit_whitening", "small_bank_warning",
           "whiten", "whitened_similarity"]

EIGEN_EPS = 1e-8  # fit_whitening's clamp on S^2 / (N - 1)


class WhiteningWarning(UserWarning):
    """A whitening fitted on too few reference windows (see :func:`small_bank_warning`)."""


@dataclasses.dataclass(frozen=True)
class Whitening:
    """A fitted whitening: ``mean`` (1, D), ``components`` (k, D) (the rows of Vh, LAPACK's
    signs), ``scale`` (k,), ``singular_values`` (k,), all float32; ``n_fit`` the bank size."""

    mean: np.ndarray
    components: np.ndarray
    scale: np.ndarray
    singular_values: np.ndarray
    n_fit: int

    @property
    def dim(self) -> int:
        return int(self.components.shape[0])

    def arrays(self, prefix: str = "whiten_") -> dict:
        """The transform as named arrays (``whiten_mean``, ``whiten_components``, ``whiten_scale``),
        as ``describe --whiten-on``, a results folder and a reference bank store it."""
        return {f"{prefix}mean": self.mean, f"{prefix}components": self.components, f"{prefix}scale": self.scale}

    def padded(self, rows: int | None = None) -> dict:
        """:meth:`arrays` with ``components`` and ``scale`` padded by zero rows to ``rows``
        (default D), so that a bank of any size gives a transform of one shape: the padded
        directions contribute exact zeros to a whitened descriptor and its norm."""
        rows = self.mean.shape[1] if rows is None else int(rows)
        if rows < self.dim:
            raise EventGemError(f"cannot pad a whitening of {self.dim} components to {rows}")
        comp = np.zeros((rows, self.components.shape[1]), np.float32)
        comp[:self.dim] = self.components
        scale = np.zeros(rows, np.float32)
        scale[:self.dim] = self.scale
        return {"whiten_mean": self.mean, "whiten_components": comp, "whiten_scale": scale}

    @classmethod
    def identity(cls, dim: int) -> Whitening:
        """The transform that leaves a descriptor as it is (mean 0, the identity rotation, scale 1):
        whitening off (``--no-whiten``) as a bank stores it; :func:`whiten` then gives exactly the
        compiled L2 normalisation :func:`whitened_similarity` applies without a whitening (products
        by 1 and sums of zeros are exact in float32)."""
        return cls(np.zeros((1, dim), np.float32), np.eye(dim, dtype=np.float32), np.ones(dim, np.float32),
                   np.zeros(0, np.float32), 0)

    @classmethod
    def from_arrays(cls, arrays: dict, *, prefix: str = "whiten_", what: str = "whitening") -> Whitening:
        """The inverse of :meth:`arrays` (singular values recovered from the scales are not needed
        to apply it: ``singular_values`` is left empty); checks the shapes agree."""
        try:
            mean, comp, scale = (np.asarray(arrays[f"{prefix}{k}"], np.float32) for k in ("mean", "components",
                                                                                         "scale"))
        except KeyError as exc:
            raise EventGemError(f"{what}: no {exc.args[0]} array") from None
        if mean.ndim != 2 or mean.shape[0] != 1 or comp.ndim != 2 or comp.shape[1] != mean.shape[1] \
                or scale.shape != (comp.shape[0],):
            raise EventGemError(f"{what}: mean {mean.shape}, components {comp.shape} and scale {scale.shape} do not "
                                f"form a whitening ((1, D), (k, D), (k,))")
        return cls(mean, comp, scale, np.zeros(0, np.float32), int(arrays.get(f"{prefix}n_fit", -1)))


def small_bank_warning(n: int, dim: int) -> str | None:
    """The warning for a whitening fitted on ``n`` <= ``dim`` reference windows, or None."""
    if n > dim:
        return None
    return (f"whitening fitted on {n} reference windows (<= {dim}, the descriptor size): the centred bank has rank "
            f"{n - 1}, so its last direction is rounding noise scaled by up to 1e4 that dominates every whitened "
            f"query descriptor (the result is not reproducible across machines); use a reference traverse of more "
            f"than {dim} windows (a longer traverse or shorter windows), or run without whitening (--no-whiten)")


def fit_whitening(bank, *, warn: bool = True) -> Whitening:
    """The authors' PCA whitening of a reference bank (module docstring), in float32.

    Args:
      bank: (N, D) reference descriptors (the GeM before whitening); N >= 2.
      warn: issue :func:`small_bank_warning` as a :class:`WhiteningWarning` when N <= D.

    Returns:
      :class:`Whitening` with k = min(N, D) components.
    """
    g = np.asarray(bank)
    if g.ndim != 2 or g.shape[0] < 2 or g.shape[1] < 1:
        raise EventGemError(f"a whitening needs (N >= 2, D) reference descriptors, got shape {g.shape}")
    g = g.astype(np.float32)
    if not np.isfinite(g).all():
        raise EventGemError("the reference descriptors hold NaN or infinite values; no whitening can be fitted")
    n, d = g.shape
    mean = g.mean(axis=0, keepdims=True, dtype=np.float32)
    # numpy's float32 SVD is LAPACK's sgesdd, the driver torch.linalg.svd uses on the CPU.
    _, s, vh = np.linalg.svd(g - mean, full_matrices=False)
    var = np.maximum(s * s / np.float32(max(n - 1, 1)), np.float32(EIGEN_EPS))
    scale = (np.float32(1.0) / np.sqrt(var)).astype(np.float32)
    msg = small_bank_warning(n, d)
    if warn and msg is not None:
        warnings.warn(msg, WhiteningWarning, stacklevel=2)
    return Whitening(mean.astype(np.float32), vh.astype(np.float32), scale, s.astype(np.float32), n)


def apply_whitening(x, mean, components, scale):
    """``l2_normalize(((x - mean) @ components.T) * scale)``: the transform as pure jax (the one
    function :func:`whiten` compiles and a deployed query chain runs). Zero rows of
    ``components`` with zero ``scale`` (:meth:`Whitening.padded`) add exact zeros."""
    y = jnp.matmul(x - mean, components.T, precision=jax.lax.Precision.HIGHEST) * scale
    return l2_normalize(y)


_whiten = jax.jit(apply_whitening)
_normalize = jax.jit(l2_normalize)  # compiled as _whiten is: the identity whitening gives these bits


def whiten(x, w: Whitening):
    """(n, D) descriptors -> (n, k) whitened and L2-normalised (``F.normalize``, eps 1e-12), float32."""
    x = jnp.asarray(x, jnp.float32)
    if x.ndim != 2 or x.shape[1] != w.mean.shape[1]:
        raise EventGemError(f"descriptors of shape {tuple(x.shape)} do not fit a whitening of {w.mean.shape[1]}-d "
                            f"descriptors")
    return _whiten(x, jnp.asarray(w.mean), jnp.asarray(w.components), jnp.asarray(w.scale))


def whitened_similarity(ref, qry, w: Whitening | None) -> np.ndarray:
    """(R, Q) float32 cosine similarity of whitened, L2-normalised descriptors (``w`` None: of the
    L2-normalised descriptors unwhitened, the authors' ``--gem-whiten`` off)."""
    if w is None:
        r, q = _normalize(jnp.asarray(ref, jnp.float32)), _normalize(jnp.asarray(qry, jnp.float32))
    else:
        r, q = whiten(ref, w), whiten(qry, w)
    return np.asarray(jnp.matmul(r, q.T, precision=jax.lax.Precision.HIGHEST), np.float32)
