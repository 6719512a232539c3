"""The keypoint matches of one (query, reference) pair, as EventGeM's keypoint re-rank scores it.

Descriptor matching under the match filter (Lowe's ratio test, optionally mutual, or mutual
nearest neighbours: :mod:`eventgem_jax.rerank.matching`), then the homography RANSAC
(:mod:`eventgem_jax.rerank.homography`) on the matched coordinates: the pair's match set
(:class:`KeypointMatches`) and its inlier count, the number the re-rank fuses
(:mod:`eventgem_jax.rerank.fusion`). Written for one pair, ``jax.vmap``-ped by the re-rank over
candidates and queries.

Keypoint sets are padded: keypoints (n, 2) float32 (x, y) pixels, descriptors (n, d) float32,
validity (n,) bool; a database or a batch adds a leading axis (:class:`KeypointSet`). A
keypoint with a non-finite coordinate or descriptor counts as invalid.

Reference: EventGeM 0.1.0 ``feature_extraction.py`` (keypoint re-rank).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from eventgem_jax.rerank.homography import ransac_homography
from eventgem_jax.rerank.matching import clean_valid, filtered_matches

__all__ = ["KeypointMatches", "KeypointSet", "keypoint_inliers", "keypoint_matches"]


class KeypointSet(NamedTuple):
    """Padded keypoint sets (a pytree): keypoints (..., n, 2), descriptors (..., n, d), valid (..., n)."""

    keypoints: jax.Array
    descriptors: jax.Array
    valid: jax.Array


class KeypointMatches(NamedTuple):
    """One (query, reference) pair as the keypoint re-rank sees it (:func:`keypoint_matches`).

    nn: (nq,) int32 nearest valid reference keypoint of each query keypoint.
    good: (nq,) bool matches under the match filter (query keypoint i -> reference keypoint nn[i]).
    inliers: (nq,) bool the good matches that are inliers of the best homography.
    count: () int32 the inlier count the re-rank scores (0 when the pair has too few
      keypoints or matches; ``inliers`` is then all False).
    homography: (3, 3) float32 query -> reference (identity when none was found).
    """

    nn: jax.Array
    good: jax.Array
    inliers: jax.Array
    count: jax.Array
    homography: jax.Array


def keypoint_matches(
    key: jax.Array,
    kp_q: jax.Array,
    desc_q: jax.Array,
    valid_q: jax.Array,
    kp_r: jax.Array,
    desc_r: jax.Array,
    valid_r: jax.Array,
    *,
    ratio: float = 0.8,
    threshold: float = 5.0,
    num_hypotheses: int = 1000,
    refine_iters: int = 2,
    mutual: bool = False,
    min_keypoints: int = 4,
    min_matches: int = 4,
    match_filter: str = "ratio",
) -> KeypointMatches:
    """The matches and homography inliers of one (query, reference) pair, as EventGeM scores it.

    Matches query -> reference (``match_filter``: the ratio test or mutual nearest neighbours),
    then RANSAC on (query xy, matched reference xy).
    A keypoint with a non-finite coordinate or descriptor counts as invalid.
    :func:`keypoint_inliers` (what the re-rank uses) is this function's ``count``.

    Args:
      key: PRNG key for the RANSAC samples (for a shortlist entry of the re-rank:
        :func:`eventgem_jax.rerank.fusion.shortlist_pair_key`).
      kp_q, desc_q, valid_q: query keypoints (nq, 2) xy, descriptors (nq, d), validity (nq,).
      kp_r, desc_r, valid_r: reference keypoints (nr, 2), descriptors (nr, d), validity (nr,).
      match_filter, ratio, mutual: matching options (:func:`eventgem_jax.rerank.matching.filtered_matches`).
      threshold, num_hypotheses, refine_iters: RANSAC options
        (:func:`eventgem_jax.rerank.homography.ransac_homography`).
      min_keypoints, min_matches: fewer valid keypoints on a side, or fewer good matches,
        give 0 inliers.

    Returns:
      :class:`KeypointMatches`.
    """
    nq = kp_q.shape[0]
    if nq == 0 or kp_r.shape[0] == 0:  # an empty set (static shape): nothing to match
        none = jnp.zeros((nq,), bool)
        return KeypointMatches(jnp.zeros((nq,), jnp.int32), none, none, jnp.int32(0), jnp.eye(3, dtype=jnp.float32))
    vq = clean_valid(desc_q, valid_q) & jnp.all(jnp.isfinite(kp_q), -1)
    vr = clean_valid(desc_r, valid_r) & jnp.all(jnp.isfinite(kp_r), -1)
    nn, good = filtered_matches(desc_q, vq, desc_r, vr, match_filter=match_filter, ratio=ratio, mutual=mutual)
    dst = kp_r[nn]
    enough = (jnp.sum(vq) >= min_keypoints) & (jnp.sum(vr) >= min_keypoints)
    enough = enough & (jnp.sum(good) >= min_matches)
    h, inl, count = ransac_homography(key, kp_q, dst, good & enough, threshold=threshold,
                                      num_hypotheses=num_hypotheses, refine_iters=refine_iters)
    return KeypointMatches(nn, good, inl & enough, jnp.where(enough, count, 0).astype(jnp.int32), h)


def keypoint_inliers(key: jax.Array, kp_q: jax.Array, desc_q: jax.Array, valid_q: jax.Array, kp_r: jax.Array,
                     desc_r: jax.Array, valid_r: jax.Array, **options) -> jax.Array:
    """Homography inlier count for one (query, reference) pair, as EventGeM scores it.

    The ``count`` of :func:`keypoint_matches` (same arguments and options).

    Returns:
      () int32 inlier count.
    """
    return keypoint_matches(key, kp_q, desc_q, valid_q, kp_r, desc_r, valid_r, **options).count
