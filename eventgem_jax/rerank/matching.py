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
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["clean_valid", "l2_distances", "ratio_test_matches"]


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
