"""Shortlist re-ranking: keypoint inliers (EventGeM) and depth SSIM (EventGeM-D).

Both stages are written for one (query, candidate) pair, vmapped over the k candidates of a
query and then over a batch of queries, and usable inside ``jax.jit``. Conventions:

* keypoint sets: keypoints (n, 2) float32 (x, y) pixels, descriptors (n, d) float32,
  validity (n,) bool; a database or a batch adds a leading axis
  (:class:`~eventgem_jax.rerank.pairs.KeypointSet`; one pair's matches and inliers:
  :mod:`eventgem_jax.rerank.pairs`).
* depth maps: (H, W) float32 metres (any positive unit works: only the ordering and the
  percentiles matter), invalid pixels <= 0.
* distances: smaller is better; a shortlist is (q, k) reference indices with their (q, k)
  base distances. Re-ranking returns the shortlist sorted by the new distance (stable:
  equal distances keep the shortlist order).

Reference: EventGeM 0.1.0 ``feature_extraction.py`` (keypoint re-rank, ``rerank_depth``,
``_compute_robust_depth_distance``); numbers in ``shared/docs/reference-facts.md``.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from eventgem_jax.errors import EventGemError
from eventgem_jax.frames.resize import area_resize
from eventgem_jax.rerank.matching import MATCH_FILTERS
from eventgem_jax.rerank.pairs import KeypointSet, keypoint_inliers

__all__ = [
    "AUTHORS_BUDGET",
    "DepthRerankConfig",
    "KeypointRerankConfig",
    "depth_ssim",
    "depth_ssim_thumb",
    "depth_thumbnails",
    "fuse_depth",
    "fuse_inliers",
    "masked_percentile",
    "masked_percentiles",
    "rerank_depth",
    "rerank_depth_thumbs",
    "rerank_keypoints",
    "shortlist",
    "shortlist_pair_key",
    "ssim_map",
]


# --------------------------------------------------------------------------- keypoints


@dataclasses.dataclass(frozen=True, kw_only=True)
class KeypointRerankConfig:
    """Keypoint re-rank settings (hashable, a static jit argument). Defaults are EventGeM's.

    match_filter: "ratio" (EventGeM 0.1.0: Lowe's test) or "mutual" (EventGeM HEAD 0611d85: mutual
      nearest neighbours by inner product, no ratio test; :func:`~eventgem_jax.rerank.matching.mutual_nn_matches`).
    ratio: Lowe ratio. mutual: with the ratio filter, also require mutual nearest neighbours
      (not in EventGeM).
    threshold: RANSAC reprojection threshold, px (query -> reference).
    num_hypotheses: RANSAC 4-point samples per pair. 1000 is the default (see
      ``experiments/rerank_agreement.py``: it recovers low-inlier-ratio true pairs that
      OpenCV's 100-iteration USAC_FAST misses); ``num_hypotheses=100`` is the authors' budget.
    refine_iters: least-squares refits on the inliers (each with a recount).
    min_keypoints / min_matches: below either, a pair scores 0 inliers (EventGeM: 4 / 4).
    alpha: distance -= alpha * inliers when inliers > 0. top_k: shortlist length.
    """

    match_filter: str = "ratio"
    ratio: float = 0.8
    mutual: bool = False
    threshold: float = 5.0
    num_hypotheses: int = 1000
    refine_iters: int = 2
    min_keypoints: int = 4
    min_matches: int = 4
    alpha: float = 0.05
    top_k: int = 50

    def __post_init__(self):
        if self.match_filter not in MATCH_FILTERS:
            raise EventGemError(f"unknown match filter {self.match_filter!r}; expected one of {', '.join(MATCH_FILTERS)}")


# The authors' RANSAC budget (cv2.findHomography maxIters=100), everything else default.
AUTHORS_BUDGET = KeypointRerankConfig(num_hypotheses=100)


def shortlist_pair_key(key: jax.Array, num_queries: int, k: int, query: int, position: int) -> jax.Array:
    """The RANSAC key :func:`rerank_keypoints` gives one pair of its batch.

    Args:
      key: the key passed to :func:`rerank_keypoints`.
      num_queries, k: the batch's (queries, shortlist length).
      query: the query's row in the batch; position: the candidate's column in the input
        shortlist.

    Returns:
      the key for :func:`~eventgem_jax.rerank.pairs.keypoint_matches` that reproduces the pair's scored inlier count.
    """
    if not (0 <= query < num_queries and 0 <= position < k):
        raise EventGemError(f"pair ({query}, {position}) lies outside a {num_queries} x {k} shortlist batch")
    return _pair_keys(key, num_queries, k)[query, position]


def _pair_keys(key, num_queries: int, k: int) -> jax.Array:
    """(num_queries, k) keys: split per query, then per candidate (the re-rank's derivation)."""
    return jax.vmap(lambda qk: jax.random.split(qk, k))(jax.random.split(key, num_queries))


def fuse_inliers(distances: jax.Array, inliers: jax.Array, *, alpha: float = 0.05,
                 max_count: int | None = None) -> jax.Array:
    """distance - alpha * inliers where inliers > 0 (EventGeM's fusion; the paper's C + alpha |I|).

    ``max_count`` (static, the most inliers a pair can have: its keypoint count): the product
    is then the float32 rounding of the exact ``inliers * alpha``, read from a table, as the
    authors' numpy forms it (a Python float, cast once by the float32 subtraction under NumPy
    2's NEP 50), so the fused distance equals theirs bit for bit; None: ``float32(alpha) *
    inliers`` in float32, which differs from it by an ulp for some counts (9, 13, 18, ...)."""
    inl = inliers.astype(distances.dtype)
    if max_count is None:
        bonus = jnp.asarray(alpha, distances.dtype) * inl
    else:
        table = np.float32(np.arange(int(max_count) + 1, dtype=np.float64) * float(alpha))
        bonus = jnp.asarray(table, distances.dtype)[jnp.clip(inliers, 0, int(max_count))]
    return jnp.where(inliers > 0, distances - bonus, distances)


def shortlist(distances: jax.Array, k: int) -> tuple[jax.Array, jax.Array]:
    """The k smallest distances of each query row: indices (q, k) int32 and distances (q, k).

    Args:
      distances: (q, R) query-by-reference distances.
      k: shortlist length (static), clipped to R.
    """
    distances = jnp.asarray(distances)
    if distances.ndim != 2:
        raise EventGemError(f"shortlist expects (queries, references) distances, got shape {distances.shape}")
    k = min(int(k), distances.shape[1])
    neg, idx = jax.lax.top_k(-distances, k)
    return idx.astype(jnp.int32), -neg


def _sort_shortlist(idx, dist):
    order = jnp.argsort(dist, axis=-1, stable=True)
    return jnp.take_along_axis(idx, order, -1), jnp.take_along_axis(dist, order, -1)


def _check_shortlist(indices, distances, n_refs):
    indices = np.shape(indices)
    if len(indices) != 2 or tuple(np.shape(distances)) != indices:
        raise EventGemError(
            f"shortlist indices and distances must both be (queries, k); got {indices} and {np.shape(distances)}")


def _check_indices(indices, n_refs: int) -> None:
    """Out-of-range shortlist indices would be clamped silently by the gather: refuse them."""
    if isinstance(indices, jax.core.Tracer):
        return
    a = np.asarray(indices)
    if a.size and (a.min() < 0 or a.max() >= n_refs):
        raise EventGemError(f"shortlist indices must lie in [0, {n_refs}); got [{a.min()}, {a.max()}]")


def _check_keypoint_set(name: str, s: KeypointSet, batch: int | None = None) -> None:
    kp, desc, valid = (np.shape(a) for a in s)
    if len(kp) != 3 or kp[-1] != 2 or len(desc) != 3 or len(valid) != 2:
        raise EventGemError(
            f"{name}: expected keypoints (m, n, 2), descriptors (m, n, d), valid (m, n); "
            f"got {kp}, {desc}, {valid}")
    if desc[:2] != kp[:2] or valid != kp[:2]:
        raise EventGemError(f"{name}: keypoints {kp}, descriptors {desc} and valid {valid} disagree on (m, n)")
    if batch is not None and kp[0] != batch:
        raise EventGemError(f"{name}: {kp[0]} keypoint sets for {batch} queries")


@functools.partial(jax.jit, static_argnames=("config",))
def _rerank_keypoints(key, indices, distances, query: KeypointSet, refs: KeypointSet, config):
    opts = dict(ratio=config.ratio, threshold=config.threshold, num_hypotheses=config.num_hypotheses,
                refine_iters=config.refine_iters, mutual=config.mutual, match_filter=config.match_filter,
                min_keypoints=config.min_keypoints, min_matches=config.min_matches)

    def one_query(keys, idx, kq, dq, vq):
        pair = functools.partial(keypoint_inliers, **opts)
        return jax.vmap(pair, in_axes=(0, None, None, None, 0, 0, 0))(
            keys, kq, dq, vq, refs.keypoints[idx], refs.descriptors[idx], refs.valid[idx])

    inliers = jax.vmap(one_query)(_pair_keys(key, *indices.shape), indices, *query)
    new = fuse_inliers(distances, inliers, alpha=config.alpha, max_count=query.keypoints.shape[-2])
    idx, dist = _sort_shortlist(indices, new)
    return idx, dist, inliers


def rerank_keypoints(
    key: jax.Array,
    indices: jax.Array,
    distances: jax.Array,
    query: KeypointSet,
    refs: KeypointSet,
    *,
    config: KeypointRerankConfig = KeypointRerankConfig(),
    return_inliers: bool = False,
):
    """Keypoint re-rank of a batch of shortlists in one compiled call.

    Args:
      key: PRNG key (split per query, then per candidate: the result is deterministic).
      indices: (q, k) int reference indices of each query's shortlist.
      distances: (q, k) base distances (smaller is better).
      query: :class:`KeypointSet` with (q, nq, ...) arrays.
      refs: :class:`KeypointSet` with (R, nr, ...) arrays, the whole reference database.
      config: :class:`KeypointRerankConfig`.
      return_inliers: also return the (q, k) inlier counts, in the input shortlist order.

    Returns:
      (indices, distances), each (q, k), sorted by the fused distance; plus the inliers.
    """
    _check_shortlist(indices, distances, None)
    _check_keypoint_set("query", query, np.shape(indices)[0])
    _check_keypoint_set("refs", refs)
    if np.shape(query.descriptors)[-1] != np.shape(refs.descriptors)[-1]:
        raise EventGemError(
            f"descriptor sizes differ: query {np.shape(query.descriptors)[-1]}, refs {np.shape(refs.descriptors)[-1]}")
    idx = jnp.asarray(indices, jnp.int32)
    _check_indices(indices, np.shape(refs.valid)[0])
    out = _rerank_keypoints(key, idx, jnp.asarray(distances, jnp.float32),
                            KeypointSet(*(jnp.asarray(a) for a in query)),
                            KeypointSet(*(jnp.asarray(a) for a in refs)), config)
    return out if return_inliers else out[:2]


# --------------------------------------------------------------------------- depth


@dataclasses.dataclass(frozen=True, kw_only=True)
class DepthRerankConfig:
    """Depth re-rank settings (hashable). Defaults are EventGeM-D's ``rerank_depth``.

    size: thumbnail side (INTER_AREA). min_valid: fewer valid pixels -> err = 1.
    percentiles: per-map normalisation range over the mask. win_size, k1, k2, data_range:
    SSIM as skimage's ``structural_similarity``. max_err, beta, tau: if err < max_err,
    distance -= beta * exp(-err / tau). top_k: shortlist length.
    constant: a map whose 1st and 99th percentiles agree: "authors" (default; EventGeM-D's
      ``normalize_depth`` divides by 1 there, so two constant maps are finite with err 0) or
      "invalid" (err = 1, the pair is never adjusted). "Constant" allows a 1e-6 relative span:
      float32 area resizing can leave a few-ulp ripple on a constant map (OpenCV's at some
      sizes, which the authors' code then divides by that ripple's own span; ours is not
      bit-identical to OpenCV's, so that case cannot be reproduced and counts as constant).
    """

    size: int = 28
    min_valid: int = 100
    percentiles: tuple[float, float] = (1.0, 99.0)
    win_size: int = 7
    k1: float = 0.01
    k2: float = 0.03
    data_range: float = 1.0
    max_err: float = 0.7
    beta: float = 0.15
    tau: float = 0.3
    top_k: int = 50
    constant: str = "authors"

    def __post_init__(self):
        if self.constant not in ("authors", "invalid"):
            raise EventGemError(f"constant must be 'authors' or 'invalid', got {self.constant!r}")


def masked_percentiles(x: jax.Array, mask: jax.Array, qs: tuple[float, ...]) -> jax.Array:
    """``np.percentile(x[mask], qs)`` (linear method) with a static shape.

    A percentile near an end only needs the few smallest (or largest) values around its
    rank, so each q takes a ``lax.top_k`` of static size from the nearer end instead of a
    full sort (on CPU a sort of 784 values costs ~15x more).

    Returns (len(qs),) float32; NaN where mask is empty.
    """
    x = x.ravel()
    mask = mask.ravel()
    size = x.shape[0]
    n = jnp.sum(mask)
    last = jnp.maximum(n - 1, 0)
    out = []
    for q in qs:
        low_end = q <= 50.0
        k = min(size, int(np.floor(min(q, 100.0 - q) / 100.0 * (size - 1))) + 2)
        # rank = q (n - 1) / 100, split as lo + t with t from the small residual (q (n - 1)
        # is exact in float32 for the q and n used here), as float64 numpy would give it.
        num = jnp.float32(q) * last.astype(jnp.float32)
        lo = jnp.clip(jnp.floor(num / 100.0).astype(jnp.int32), 0, last)
        lo = jnp.where(num - 100.0 * lo.astype(jnp.float32) < 0, lo - 1, lo)
        lo = jnp.where(num - 100.0 * (lo + 1).astype(jnp.float32) >= 0, lo + 1, lo)
        lo = jnp.clip(lo, 0, last)
        hi = jnp.clip(lo + 1, 0, last)
        if low_end:  # ascending k smallest: rank r is at r
            v = -jax.lax.top_k(-jnp.where(mask, x, jnp.inf), k)[0]
            a, b = v[jnp.minimum(lo, k - 1)], v[jnp.minimum(hi, k - 1)]
        else:  # descending k largest: ascending rank r is at (n - 1) - r
            v = jax.lax.top_k(jnp.where(mask, x, -jnp.inf), k)[0]
            a, b = v[jnp.clip(last - lo, 0, k - 1)], v[jnp.clip(last - hi, 0, k - 1)]
        t = jnp.clip((num - 100.0 * lo.astype(jnp.float32)) / 100.0, 0.0, 1.0)
        # numpy's lerp: a + (b - a) t, evaluated from b for t >= 0.5.
        out.append(jnp.where(t >= 0.5, b - (b - a) * (1.0 - t), a + (b - a) * t))
    return jnp.where(n > 0, jnp.stack(out), jnp.nan)


def masked_percentile(x: jax.Array, mask: jax.Array, q: float) -> jax.Array:
    """``np.percentile(x[mask], q)`` (linear method) with a static shape; NaN if mask is empty."""
    return masked_percentiles(x, mask, (q,))[0]


def ssim_map(x: jax.Array, y: jax.Array, *, win_size: int = 7, k1: float = 0.01, k2: float = 0.03,
             data_range: float = 1.0) -> jax.Array:
    """skimage ``structural_similarity(x, y, win_size, data_range, full=True)[1]`` for 2-D maps.

    Uniform win_size^2 window, scipy ``mode='reflect'`` borders (numpy 'symmetric'), sample
    covariance (divided by N - 1), C1 = (k1 R)^2, C2 = (k2 R)^2. skimage works in float64
    from E[x^2] - E[x]^2; here the (co)variances are two-pass sums over the window
    (centred first), which keeps float32 within ~1e-6 of skimage's float64 map.

    Written here rather than with ``dm_pix.ssim``: dm-pix uses the population covariance
    and one-pass E[x^2] - E[x]^2 moments, so it cannot reproduce the authors' skimage map.
    """
    r = win_size // 2
    n = win_size * win_size
    h, w = x.shape
    xp = jnp.pad(x.astype(jnp.float32), r, mode="symmetric")
    yp = jnp.pad(y.astype(jnp.float32), r, mode="symmetric")
    # Two passes over the n window offsets, each a sum of shifted views that XLA fuses into
    # one loop (stacking the n views materialises n copies and is 10x slower on CPU).
    offs = [(i, j) for i in range(win_size) for j in range(win_size)]

    def win(a, i, j):
        return a[i:i + h, j:j + w]

    ux = sum(win(xp, i, j) for i, j in offs) / n
    uy = sum(win(yp, i, j) for i, j in offs) / n
    vx = sum((win(xp, i, j) - ux) ** 2 for i, j in offs) / (n - 1)
    vy = sum((win(yp, i, j) - uy) ** 2 for i, j in offs) / (n - 1)
    vxy = sum((win(xp, i, j) - ux) * (win(yp, i, j) - uy) for i, j in offs) / (n - 1)
    c1 = (k1 * data_range) ** 2
    c2 = (k2 * data_range) ** 2
    return ((2 * ux * uy + c1) * (2 * vxy + c2)) / ((ux * ux + uy * uy + c1) * (vx + vy + c2))


def _normalise(d, mask, p_lo, p_hi):
    v1, v99 = masked_percentiles(d, mask, (p_lo, p_hi))
    span = v99 - v1
    # A constant map makes EventGeM divide 0 by 0 (NaN: no adjustment). After the float32
    # area resize a constant map is constant only to rounding, so a span within a few ulps
    # of the values counts as constant too.
    ok = jnp.isfinite(span) & (span > 1e-6 * jnp.maximum(jnp.abs(v1), jnp.abs(v99)))
    return jnp.clip((d - v1) / jnp.where(ok, span, 1.0), 0.0, 1.0), ok


def depth_ssim_thumb(t_q: jax.Array, t_r: jax.Array, *, config: DepthRerankConfig = DepthRerankConfig()):
    """:func:`depth_ssim` on thumbnails already at (size, size)."""
    t_q = jnp.where(jnp.isfinite(t_q), t_q, 0.0)
    t_r = jnp.where(jnp.isfinite(t_r), t_r, 0.0)
    mask = (t_q > 0) & (t_r > 0)
    nq, ok_q = _normalise(t_q, mask, *config.percentiles)
    nr, ok_r = _normalise(t_r, mask, *config.percentiles)
    s = ssim_map(nq, nr, win_size=config.win_size, k1=config.k1, k2=config.k2, data_range=config.data_range)
    m = mask.astype(jnp.float32)
    mean = jnp.sum(jnp.where(mask, s, 0.0)) / jnp.maximum(jnp.sum(m), 1.0)
    # EventGeM-D: fewer than min_valid pixels -> err = 1. A constant map (1st = 99th percentile)
    # is divided by 1 (normalize_depth's `if v_max > v_min else 1.0`): "authors"; "invalid"
    # instead gives it err = 1.
    ok = (jnp.sum(mask) >= config.min_valid) & jnp.isfinite(mean)
    if config.constant == "invalid":
        ok = ok & ok_q & ok_r
    ssim = jnp.where(ok, mean, 0.0)
    return ssim, jnp.where(ok, 1.0 - mean, 1.0)


def depth_ssim(depth_q: jax.Array, depth_r: jax.Array, *, config: DepthRerankConfig = DepthRerankConfig()):
    """Masked SSIM of two depth maps, as EventGeM-D's ``_compute_robust_depth_distance``.

    Both maps are area-resized to (size, size); valid = both > 0 (non-finite counts as 0);
    each map is normalised to its own 1st-99th percentile over the mask and clipped to
    [0, 1]; SSIM = the mean of the full SSIM map (borders included) over the mask.

    Args:
      depth_q, depth_r: (H, W) depth maps (metres; <= 0 is invalid).
      config: :class:`DepthRerankConfig`.

    Returns:
      (ssim, err) float32 scalars, err = 1 - ssim; (0, 1) with fewer than min_valid valid
      pixels (or, with ``config.constant="invalid"``, a constant map).
    """
    size = (config.size, config.size)
    q = area_resize(jnp.where(jnp.isfinite(depth_q), depth_q, 0.0), size)
    r = area_resize(jnp.where(jnp.isfinite(depth_r), depth_r, 0.0), size)
    return depth_ssim_thumb(q, r, config=config)


def fuse_depth(distances: jax.Array, err: jax.Array, *, max_err: float = 0.7, beta: float = 0.15,
               tau: float = 0.3) -> jax.Array:
    """distance - beta * exp(-err / tau) where err < max_err (EventGeM-D ``rerank_depth``)."""
    err = err.astype(jnp.float32)
    sim = jnp.exp(-err / jnp.float32(tau))
    return jnp.where(err < max_err, distances - jnp.float32(beta) * sim, distances)


def depth_thumbnails(depths: jax.Array, *, config: DepthRerankConfig = DepthRerankConfig()) -> jax.Array:
    """(m, H, W) depth maps -> (m, size, size) INTER_AREA thumbnails (non-finite -> 0)."""
    depths = jnp.asarray(depths)
    if depths.ndim != 3:
        raise EventGemError(f"expected (maps, H, W) depth maps, got shape {depths.shape}")
    return area_resize(jnp.where(jnp.isfinite(depths), depths, 0.0), (config.size, config.size))


@functools.partial(jax.jit, static_argnames=("config",))
def _rerank_depth(indices, distances, thumbs_q, thumbs_r, config):
    pair = functools.partial(depth_ssim_thumb, config=config)
    per_query = jax.vmap(pair, in_axes=(None, 0))
    _, err = jax.vmap(per_query)(thumbs_q, thumbs_r[indices])
    new = fuse_depth(distances, err, max_err=config.max_err, beta=config.beta, tau=config.tau)
    idx, dist = _sort_shortlist(indices, new)
    return idx, dist, err


def rerank_depth_thumbs(indices, distances, thumbs_q, thumbs_refs, *,
                        config: DepthRerankConfig = DepthRerankConfig(), return_err: bool = False):
    """Depth SSIM re-rank of a batch of shortlists on thumbnails, in one compiled call.

    The thumbnails are :func:`depth_thumbnails` of the depth maps; thumbnail the reference
    set once and pass it to every call (:func:`rerank_depth` thumbnails both sides per call).
    Usable inside ``jax.jit``.

    Args:
      indices: (q, k) reference indices (the keypoint-re-ranked shortlist in EventGeM-D).
      distances: (q, k) distances.
      thumbs_q: (q, size, size) query thumbnails.
      thumbs_refs: (R, size, size) reference thumbnails.
      config: :class:`DepthRerankConfig`.
      return_err: also return the (q, k) errors in the input shortlist order.

    Returns:
      (indices, distances), each (q, k), sorted by the fused distance; plus err.
    """
    _check_shortlist(indices, distances, None)
    tq, tr = np.shape(thumbs_q), np.shape(thumbs_refs)
    side = (config.size, config.size)
    if len(tq) != 3 or len(tr) != 3 or tq[1:] != side or tr[1:] != side:
        raise EventGemError(f"expected (q, {config.size}, {config.size}) query and (R, {config.size}, {config.size}) "
                            f"reference depth thumbnails, got {tq} and {tr}")
    if tq[0] != np.shape(indices)[0]:
        raise EventGemError(f"{tq[0]} query depth thumbnails for {np.shape(indices)[0]} shortlists")
    _check_indices(indices, tr[0])
    out = _rerank_depth(jnp.asarray(indices, jnp.int32), jnp.asarray(distances, jnp.float32),
                        jnp.asarray(thumbs_q, jnp.float32), jnp.asarray(thumbs_refs, jnp.float32), config)
    return out if return_err else out[:2]


def rerank_depth(indices, distances, depth_q, depth_refs, *, config: DepthRerankConfig = DepthRerankConfig(),
                 return_err: bool = False):
    """Depth SSIM re-rank of a batch of shortlists on depth maps: both sides thumbnailed
    (:func:`depth_thumbnails`), then :func:`rerank_depth_thumbs`.

    This resizes the whole reference set on every call; a caller re-ranking batch after
    batch against the same references thumbnails them once and calls
    :func:`rerank_depth_thumbs`.

    Args:
      indices: (q, k) reference indices (the keypoint-re-ranked shortlist in EventGeM-D).
      distances: (q, k) distances.
      depth_q: (q, H, W) query depth maps.
      depth_refs: (R, H', W') reference depth maps.
      config: :class:`DepthRerankConfig`.
      return_err: also return the (q, k) errors in the input shortlist order.

    Returns:
      (indices, distances), each (q, k), sorted by the fused distance; plus err.
    """
    _check_shortlist(indices, distances, None)
    dq, dr = np.shape(depth_q), np.shape(depth_refs)
    if len(dq) != 3 or len(dr) != 3:
        raise EventGemError(f"expected (q, H, W) query and (R, H, W) reference depth maps, got {dq} and {dr}")
    return rerank_depth_thumbs(indices, distances, depth_thumbnails(depth_q, config=config),
                               depth_thumbnails(depth_refs, config=config), config=config, return_err=return_err)
