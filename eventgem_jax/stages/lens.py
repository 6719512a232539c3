"""LENS's evaluation around the network: sequence matching, its ground truth, recall tie bands.

Conventions: the network gives ``counts`` (Q, R), queries x references (the authors' ``out``);
everything returned here is refs x queries, as :mod:`eventgem_jax.metrics` expects.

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

import jax
import jax.numpy as jnp
import numpy as np
from scipy.ndimage import binary_dilation

from eventgem_jax.errors import EventGemError

__all__ = ["frames_sha256", "lens_ground_truth", "recall_tie_band", "sequence_match"]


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
