"""LENS's evaluation around the network: sequence matching, its ground truth, recall tie bands.

Conventions: the network gives ``counts`` (Q, R), queries x references (the authors' ``out``);
everything returned here is refs x queries, as :mod:`eventgem_jax.evaluation.metrics` expects.

* Sequence matching (``run_model.py``): ``conv2d(out, eye(L)) / L``, transposed:
  ``S[r, q] = sum_l out[q + l, r + l] / L``, shape (R - L + 1, Q - L + 1), float32 (sums of
  integers are exact; the division is one float32 rounding, exact for L = 2). ``L <= 1``: ``out.T``.
* Ground truth: the first ``R - L + 1`` references and ``Q - L + 1`` queries (each sequence is
  labelled by its first frame), dilated by a ``(2 tol + 1)`` square (``binary_dilation``). The
  authors slice ``GT[L-2:-1, L-2:-1]``, which is this for their L = 2 only, and transpose the
  dilated matrix because their file is queries x references; the project's ground truth is
  refs x queries, so no transpose (identical for the example's identity GT).
* Models: :func:`train_model` trains one on a reference traverse's frames (one output neuron per
  reference frame), :func:`check_fits` refuses a model whose size does not fit the data.
* The authors rank with numpy's unstable ``argsort``; :func:`recall_tie_band` gives the lowest and
  highest Recall@K over every order of the ties, the band any tie rule falls in.
"""

from __future__ import annotations

import functools
import hashlib
import inspect

import jax
import jax.numpy as jnp
import numpy as np
from scipy.ndimage import binary_dilation

from eventgem_jax.checkpoint import model_params
from eventgem_jax.errors import EventGemError
from eventgem_jax.models import lens as L
from eventgem_jax.training import lens as T

__all__ = ["check_fits", "frames_sha256", "lens_ground_truth", "recall_tie_band", "save_model", "sequence_match",
           "train_model"]


@functools.partial(jax.jit, static_argnames=("length",))
def _seq(counts, length):
    q, r = counts.shape
    acc = counts[: q - length + 1, : r - length + 1]
    for l in range(1, length):
        acc = acc + counts[l: q - length + 1 + l, l: r - length + 1 + l]
    return (acc / jnp.float32(length)).T


def sequence_match(counts, length: int = 2) -> jax.Array:
    """(R - L + 1, Q - L + 1) float32 sequence-matched similarity from ``counts`` (Q, R)."""
    counts = jnp.asarray(counts, jnp.float32)
    if counts.ndim != 2:
        raise EventGemError(f"LENS similarity must be queries x references, got shape {counts.shape}")
    length = int(length)
    if length <= 1:
        return counts.T
    if length > min(counts.shape):
        raise EventGemError(f"sequence length {length} is longer than the traverses ({counts.shape[0]} queries, "
                            f"{counts.shape[1]} references)")
    return _seq(counts, length)


def lens_ground_truth(gt, length: int = 2, tolerance: int = 3) -> np.ndarray:
    """(R - L + 1, Q - L + 1) bool: the refs x queries ground truth of the sequences, dilated."""
    g = np.asarray(gt).astype(bool)
    if g.ndim != 2:
        raise EventGemError(f"ground truth must be refs x queries (2-D), got shape {g.shape}")
    length = max(int(length), 1)
    g = g[: g.shape[0] - length + 1, : g.shape[1] - length + 1]
    if tolerance > 0:
        g = binary_dilation(g, structure=np.ones((2 * tolerance + 1, 2 * tolerance + 1), bool))
    return g


def recall_tie_band(similarity, gt, ks=(1, 5, 10)) -> dict:
    """``{"lo": {K: r}, "hi": {K: r}}``: Recall@K with ties ordered worst and best for each query.

    Worst order: the K-th value's false references first, so a query is a sure hit when a true
    reference is strictly above the K-th value, or when a true one ties it and the tied false
    ones leave a place for it. Best order: a hit whenever a true reference is above or ties it.
    """
    s = np.asarray(similarity)
    g = np.asarray(gt).astype(bool)
    keep = g.any(axis=0)
    if not keep.any():
        raise EventGemError("no query has a true reference in the ground truth")
    s, g = s[:, keep], g[:, keep]
    lo, hi = {}, {}
    for k in ks:
        kk = min(int(k), s.shape[0])
        kth = -np.partition(-s, kk - 1, axis=0)[kk - 1]
        greater, equal = s > kth, s == kth
        slots = kk - greater.sum(axis=0)
        true_eq = (equal & g).sum(axis=0)
        false_eq = (equal & ~g).sum(axis=0)
        sure = (greater & g).any(axis=0) | ((true_eq > 0) & (false_eq < slots))
        possible = (greater & g).any(axis=0) | (true_eq > 0)
        lo[int(k)], hi[int(k)] = float(sure.mean()), float(possible.mean())
    return {"lo": lo, "hi": hi}


def frames_sha256(frames) -> str:
    f = np.ascontiguousarray(frames)
    return hashlib.sha256(str(f.shape).encode() + f.tobytes()).hexdigest()


def check_fits(cfg: L.LensConfig, *, n_reference: int, roi: int, what: str = "LENS model") -> None:
    """Raises unless the model has one place per reference frame and its input size is what
    frames of ``roi`` x ``roi`` pixels subsample to."""
    if cfg.n_places != n_reference:
        raise EventGemError(f"{what} ({cfg.name}) has {cfg.n_places} places but the reference traverse has "
                            f"{n_reference} frames: LENS needs a model trained on this reference")
    k = roi // cfg.dims
    if k < 1 or (roi - k) // k + 1 != cfg.dims:
        raise EventGemError(f"{what} ({cfg.name}) takes {cfg.dims}x{cfg.dims} inputs, which {roi}x{roi} frames "
                            f"do not subsample to")


def train_model(frames, *, seed: int = 0, dims: int = 10, feature_multiplier: float = 2.0,
                tcfg: T.LensTrainConfig = T.LensTrainConfig(), timebin: int = 250, progress=None) -> L.Lens:
    """A LENS model trained (from a seeded initial state) on reference frames (n, roi, roi) uint8.

    Architecture as the authors' ``main.py`` derives it: ``IN = dims**2``,
    ``FN = int(IN * feature_multiplier)``, ``DB = n``.
    """
    frames = np.asarray(frames)
    cfg = L.LensConfig(n_input=dims * dims, n_feature=int(dims * dims * feature_multiplier),
                       n_places=len(frames), timebin=timebin)
    check_fits(cfg, n_reference=len(frames), roi=frames.shape[1], what="the requested LENS network")
    x = T.training_inputs(frames, cfg.dims)
    layers = T.train(x, cfg, tcfg, key=jax.random.key(int(seed)), progress=progress)
    return L.SPEC.from_params(T.params_from_layers(layers), cfg)


def architecture_defaults() -> dict:
    """:func:`train_model`'s architecture settings and their defaults (``dims``,
    ``feature_multiplier``), read from its signature so that a cache key of a trained model
    never repeats them by hand."""
    params = inspect.signature(train_model).parameters
    return {k: params[k].default for k in ("dims", "feature_multiplier")}


def save_model(directory, model: L.Lens, *, source: str, source_sha256: str | None = None,
               overwrite: bool = False) -> None:
    """Writes a model as a weights folder that :func:`eventgem_jax.models.lens.load` reads."""
    L.SPEC.save(directory, model_params(model), model.cfg, source=source, source_sha256=source_sha256,
                overwrite=overwrite)
