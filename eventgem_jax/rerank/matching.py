"""Brute-force descriptor matching on padded keypoint sets, as pure jit-able functions.

Written for one (query, reference) pair; ``jax.vmap`` maps it over candidates and
queries. Keypoint sets are fixed-capacity arrays with a validity mask: descriptors
(n, d) float32, validity (n,) bool. A descriptor with a non-finite entry counts as
invalid, so NaN input never reaches a distance.

EventGeM (``feature_extraction.py``, keypoint re-rank) matches with
``cv2.BFMatcher(cv2.NORM_L2).knnMatch(query, ref, k=2)`` and keeps a match when
``m.distance < ratio * n.distance`` (Lowe's test, ratio 0.8). :func:`ratio_test_matches`
is that rule; ``mutual=True`` additionally requires the match to be the reference
keypoint's own nearest query keypoint.

The paper's "SuperEvent alone" baseline matches "keypoint descriptors using the Brute-Force
matcher from OpenCV": EventGeM's only implementation (``streamutils/stream.py``,
``bruteforce``) is ``cv2.BFMatcher(cv2.NORM_L2, crossCheck=True).match(query, ref)`` with the
pair's distance = the mean L2 distance of the cross-checked matches (1.0 without any), no
ratio test and no RANSAC: :func:`crosscheck_matches`, :func:`crosscheck_distance` and, for one
query against a whole reference set, :func:`crosscheck_distances`.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from eventgem_jax.errors import EventGemError

__all__ = ["MATCH_FILTERS", "clean_valid", "crosscheck_distance", "crosscheck_distances", "crosscheck_matches",
           "filtered_matches", "l2_distances", "mutual_nn_matches", "ratio_test_matches"]

MATCH_FILTERS = ("ratio", "mutual")  # --match-filter: Lowe's ratio test (EventGeM 0.1.0), mutual NN (HEAD 0611d85)


def clean_valid(desc: jax.Array, valid: jax.Array) -> jax.Array:
    """The validity mask with every non-finite descriptor row switched off."""
    return valid & jnp.all(jnp.isfinite(desc), axis=-1)


def l2_distances(desc_q: jax.Array, desc_r: jax.Array) -> jax.Array:
    """Euclidean distances between all rows, float32 (as OpenCV's NORM_L2).

    Expanded as |q|^2 + |r|^2 - 2 q.r so the work is one matmul; clipped at 0 before the
    square root, since rounding can make the expansion slightly negative for equal rows.
    """
    q = jnp.where(jnp.isfinite(desc_q), desc_q, 0.0).astype(jnp.float32)
    r = jnp.where(jnp.isfinite(desc_r), desc_r, 0.0).astype(jnp.float32)
    qq = jnp.sum(q * q, axis=-1)[:, None]
    rr = jnp.sum(r * r, axis=-1)[None, :]
    qr = jnp.matmul(q, r.T, precision=jax.lax.Precision.HIGHEST)
    return jnp.sqrt(jnp.maximum(qq + rr - 2.0 * qr, 0.0))


def ratio_test_matches(
    desc_q: jax.Array,
    valid_q: jax.Array,
    desc_r: jax.Array,
    valid_r: jax.Array,
    *,
    ratio: float = 0.8,
    mutual: bool = False,
) -> tuple[jax.Array, jax.Array]:
    """For each query keypoint, its nearest reference keypoint and whether it is a good match.

    Args:
      desc_q, valid_q: query descriptors (nq, d) and validity (nq,).
      desc_r, valid_r: reference descriptors (nr, d) and validity (nr,).
      ratio: Lowe ratio; a match is good when d1 < ratio * d2 (strict, as EventGeM).
        With a single valid reference keypoint there is no second neighbour and, as
        OpenCV's knnMatch returns one neighbour there, no match is good.
      mutual: also require the reference keypoint's nearest query keypoint to be this one.

    Returns:
      nn (nq,) int32 index of the nearest valid reference keypoint (0 where none), and
      good (nq,) bool.
    """
    valid_q = clean_valid(desc_q, valid_q)
    valid_r = clean_valid(desc_r, valid_r)
    d = l2_distances(desc_q, desc_r)
    d = jnp.where(valid_r[None, :], d, jnp.inf)
    # Two min passes instead of lax.top_k, which XLA:CPU lowers to a slow sort here.
    nn = jnp.argmin(d, axis=-1).astype(jnp.int32)
    d1 = jnp.take_along_axis(d, nn[:, None], -1)[:, 0]
    cols = jnp.arange(d.shape[1], dtype=jnp.int32)
    d2 = jnp.min(jnp.where(cols[None, :] == nn[:, None], jnp.inf, d), axis=-1)
    good = valid_q & jnp.isfinite(d1) & jnp.isfinite(d2) & (d1 < ratio * d2)
    if mutual:
        dq = jnp.where(valid_q[:, None], d, jnp.inf)
        back = jnp.argmin(dq, axis=0)
        good = good & (back[nn] == jnp.arange(d.shape[0]))
    return nn, good


def mutual_nn_matches(
    desc_q: jax.Array,
    valid_q: jax.Array,
    desc_r: jax.Array,
    valid_r: jax.Array,
) -> tuple[jax.Array, jax.Array]:
    """Mutual nearest neighbours by inner product, as EventGeM HEAD 0611d85's ``_rerank_mutual``.

    The authors' descriptors are L2-normalised, so they rank by ``s = desc_q @ desc_r.T``
    (float32): ``fwd = argmax(s, 1)``, ``back = argmax(s, 0)`` (numpy's argmax: the first
    index on ties, as ``jnp.argmax``), and query keypoint i matches ``fwd[i]`` when
    ``back[fwd[i]] == i``. Invalid keypoints (padding, non-finite rows) take no part: the
    authors slice each store to its count.

    Args:
      desc_q, valid_q: query descriptors (nq, d) and validity (nq,).
      desc_r, valid_r: reference descriptors (nr, d) and validity (nr,).

    Returns:
      nn (nq,) int32 the reference keypoint of largest inner product (0 where none is valid), and
      good (nq,) bool the mutual matches (ascending query index, as the authors' ``flatnonzero``).
    """
    valid_q = clean_valid(desc_q, valid_q)
    valid_r = clean_valid(desc_r, valid_r)
    q = jnp.where(valid_q[:, None], desc_q, 0.0).astype(jnp.float32)
    r = jnp.where(valid_r[:, None], desc_r, 0.0).astype(jnp.float32)
    s = jnp.matmul(q, r.T, precision=jax.lax.Precision.HIGHEST)
    ok = valid_q[:, None] & valid_r[None, :]
    s = jnp.where(ok, s, -jnp.inf)
    nn = jnp.argmax(s, axis=1).astype(jnp.int32)
    back = jnp.argmax(s, axis=0).astype(jnp.int32)
    rows = jnp.arange(s.shape[0], dtype=jnp.int32)
    good = valid_q & valid_r[nn] & (back[nn] == rows)
    return nn, good


def filtered_matches(desc_q, valid_q, desc_r, valid_r, *, match_filter: str = "ratio", ratio: float = 0.8,
                     mutual: bool = False) -> tuple[jax.Array, jax.Array]:
    """The keypoint re-rank's matches under ``match_filter`` (:data:`MATCH_FILTERS`): ``"ratio"``,
    :func:`ratio_test_matches` (``ratio``, ``mutual``: EventGeM 0.1.0's Lowe test, optionally
    also mutual), or ``"mutual"``, :func:`mutual_nn_matches` (EventGeM HEAD 0611d85's default)."""
    if match_filter == "ratio":
        return ratio_test_matches(desc_q, valid_q, desc_r, valid_r, ratio=ratio, mutual=mutual)
    if match_filter == "mutual":
        return mutual_nn_matches(desc_q, valid_q, desc_r, valid_r)
    raise EventGemError(f"unknown match filter {match_filter!r}; expected one of {', '.join(MATCH_FILTERS)}")


def crosscheck_matches(
    desc_q: jax.Array,
    valid_q: jax.Array,
    desc_r: jax.Array,
    valid_r: jax.Array,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Cross-checked nearest neighbours, as ``cv2.BFMatcher(cv2.NORM_L2, crossCheck=True).match``.

    Query keypoint i matches reference keypoint j = its nearest valid one when i is also j's
    nearest valid query keypoint (the lower index wins a tie, as OpenCV's strict ``<`` scan).

    Args:
      desc_q, valid_q: query descriptors (nq, d) and validity (nq,).
      desc_r, valid_r: reference descriptors (nr, d) and validity (nr,).

    Returns:
      nn (nq,) int32 the nearest valid reference keypoint, matched (nq,) bool, and dist (nq,)
      float32 the L2 distance to nn computed directly (sqrt of the summed squares, as OpenCV
      reports it, not from the matmul expansion used to rank).
    """
    valid_q = clean_valid(desc_q, valid_q)
    valid_r = clean_valid(desc_r, valid_r)
    d = l2_distances(desc_q, desc_r)
    d = jnp.where(valid_q[:, None] & valid_r[None, :], d, jnp.inf)
    nn = jnp.argmin(d, axis=1).astype(jnp.int32)
    back = jnp.argmin(d, axis=0).astype(jnp.int32)
    rows = jnp.arange(d.shape[0], dtype=jnp.int32)
    matched = valid_q & valid_r[nn] & (back[nn] == rows)
    q = jnp.where(jnp.isfinite(desc_q), desc_q, 0.0).astype(jnp.float32)
    r = jnp.where(jnp.isfinite(desc_r), desc_r, 0.0).astype(jnp.float32)
    dist = jnp.sqrt(jnp.sum(jnp.square(q - r[nn]), axis=-1))
    return nn, matched, dist


def crosscheck_distance(desc_q, valid_q, desc_r, valid_r, *, empty: float = 1.0) -> tuple[jax.Array, jax.Array]:
    """EventGeM's SuperEvent-alone distance of one pair (``streamutils/stream.py``, ``bruteforce``):
    the mean L2 distance over the cross-checked matches, ``empty`` (the authors' 1.0) when none.

    Returns:
      (distance () float32, matches () int32).
    """
    _, matched, dist = crosscheck_matches(desc_q, valid_q, desc_r, valid_r)
    n = jnp.sum(matched).astype(jnp.int32)
    total = jnp.sum(jnp.where(matched, dist, 0.0))
    return jnp.where(n > 0, total / jnp.maximum(n, 1).astype(jnp.float32), jnp.float32(empty)), n


@functools.partial(jax.jit, static_argnames=("empty", "refs_per_step"))
def crosscheck_distances(desc_q, valid_q, descs_r, valids_r, *, empty: float = 1.0, refs_per_step: int = 64):
    """:func:`crosscheck_distance` of one query against every reference, under one jit.

    Args:
      desc_q, valid_q: (nq, d), (nq,) the query's keypoints.
      descs_r, valids_r: (R, nr, d), (R, nr) every reference's.
      empty: the distance of a pair without a cross-checked match.
      refs_per_step: references per step of the ``lax.map`` (bounds the (step, nq, nr) block).

    Returns:
      (distances (R,) float32, matches (R,) int32).
    """
    pair = functools.partial(crosscheck_distance, desc_q, valid_q, empty=empty)
    return jax.lax.map(lambda a: pair(*a), (descs_r, valids_r), batch_size=refs_per_step)
