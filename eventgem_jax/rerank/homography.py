"""Homography estimation for keypoint re-ranking: normalised DLT and a jit-able RANSAC.

Conventions: points are (n, 2) float32 pixel coordinates (x, y); a homography H is a
(3, 3) float32 matrix mapping query points to reference points, ``[u, v, 1] ~ H [x, y, 1]``,
scaled so that H[2, 2] = 1 where possible. Correspondences travel as fixed-size arrays with
a boolean mask; everything is static-shape so :func:`ransac_homography` vmaps over
candidate pairs and queries.

The RANSAC stands in for ``cv2.findHomography(src, dst, cv2.USAC_FAST, 5.0, maxIters=100)``
(what EventGeM calls): a fixed number of uniformly drawn 4-point samples, degenerate
samples rejected (any three points collinear, or a triangle whose orientation flips
between the images, which no physically meaningful homography does), the forward
(query -> reference) squared reprojection error against ``threshold**2``, the model with
the most inliers, then least-squares refits on its inliers with a recount, each accepted
only if it does not lose inliers (USAC's local optimisation and final polishing play
this role in OpenCV). Unlike OpenCV there is no adaptive early stop: the hypothesis count
is the budget, always spent, which is what keeps shapes static.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = [
    "homography_4pt",
    "homography_lsq",
    "project",
    "ransac_homography",
    "reprojection_error2",
    "sample_indices",
    "sample_is_good",
]

_TRIPLETS = ((0, 1, 2), (0, 1, 3), (0, 2, 3), (1, 2, 3))
_TINY = 1e-12


def _normaliser(pts: jax.Array, w: jax.Array):
    """Hartley normalisation (centroid to 0, mean distance sqrt 2) of weighted points.

    Returns the scale s and centre c, so that the normalised points are (pts - c) * s.
    """
    sw = jnp.maximum(jnp.sum(w), _TINY)
    c = jnp.sum(pts * w[:, None], axis=0) / sw
    dist = jnp.sqrt(jnp.sum((pts - c) ** 2, axis=-1))
    mean = jnp.sum(dist * w) / sw
    s = jnp.sqrt(2.0) / jnp.maximum(mean, 1e-6)
    return s, c


def _denormalise(hn: jax.Array, s1, c1, s2, c2) -> jax.Array:
    """H = T2^-1 Hn T1 for T = [[s, 0, -s cx], [0, s, -s cy], [0, 0, 1]], scaled to H[2,2] = 1."""
    t1 = jnp.array([[s1, 0.0, -s1 * c1[0]], [0.0, s1, -s1 * c1[1]], [0.0, 0.0, 1.0]])
    t2inv = jnp.array([[1.0 / s2, 0.0, c2[0]], [0.0, 1.0 / s2, c2[1]], [0.0, 0.0, 1.0]])
    h = t2inv @ hn @ t1
    z = h[2, 2]
    return jnp.where(jnp.abs(z) > _TINY, h / jnp.where(jnp.abs(z) > _TINY, z, 1.0), h)


def _dlt_rows(src: jax.Array, dst: jax.Array) -> jax.Array:
    """The two DLT equations per correspondence, (n, 2, 9): A h = 0 for h = H.ravel()."""
    x, y = src[:, 0], src[:, 1]
    u, v = dst[:, 0], dst[:, 1]
    o, z = jnp.ones_like(x), jnp.zeros_like(x)
    r1 = jnp.stack([-x, -y, -o, z, z, z, u * x, u * y, u], axis=-1)
    r2 = jnp.stack([z, z, z, -x, -y, -o, v * x, v * y, v], axis=-1)
    return jnp.stack([r1, r2], axis=1)


def _adj_cols(c1, c2, c3):
    """Rows of adj([c1 c2 c3]) = det * inverse, for column vectors given as 3-lists of arrays."""
    def cross(a, b):
        return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    return cross(c2, c3), cross(c3, c1), cross(c1, c2)


def _basis(p):
    """The matrix B (3x3 nested lists) with B e_i ~ p_i (i < 3) and B (1,1,1) ~ p_4.

    p: 4 points, each [x, y] of arrays (batch last). B = [p1 p2 p3] diag(lambda) with
    lambda = adj([p1 p2 p3]) p4 (the adjugate keeps everything polynomial, no division).
    """
    cols = [[p[i][0], p[i][1], jnp.ones_like(p[i][0])] for i in range(3)]
    p4 = [p[3][0], p[3][1], jnp.ones_like(p[3][0])]
    rows = _adj_cols(*cols)
    lam = [r[0] * p4[0] + r[1] * p4[1] + r[2] for r in rows]
    return [[cols[j][i] * lam[j] for j in range(3)] for i in range(3)]


def _homography_4pt_batch(src4: jax.Array, dst4: jax.Array) -> jax.Array:
    """4-point homographies for a batch laid out batch-last: (4, 2, B) -> (3, 3, B).

    Closed form H = B_dst adj(B_src) in Hartley-normalised coordinates (each image's sample
    centred, mean distance sqrt 2), then denormalised and scaled to H[2,2] = 1. Batch-last
    keeps every operation a SIMD-wide elementwise op over hypotheses on CPU.
    """
    def norm(p):
        c = jnp.mean(p, axis=0)
        d = jnp.mean(jnp.sqrt(jnp.sum((p - c) ** 2, axis=1)), axis=0)
        s = jnp.sqrt(2.0) / jnp.maximum(d, 1e-6)
        return (p - c) * s, s, c

    ns, s1, c1 = norm(src4)
    nd, s2, c2 = norm(dst4)
    bs = _basis([[ns[i, 0], ns[i, 1]] for i in range(4)])
    bd = _basis([[nd[i, 0], nd[i, 1]] for i in range(4)])
    a = _adj_cols(*[[bs[i][j] for i in range(3)] for j in range(3)])  # rows of adj(bs)
    hn = [[sum(bd[i][k] * a[k][j] for k in range(3)) for j in range(3)] for i in range(3)]
    # H = T2^-1 Hn T1 with T = [[s, 0, -s cx], [0, s, -s cy], [0, 0, 1]].
    t1 = [[s1, 0.0, -s1 * c1[0]], [0.0, s1, -s1 * c1[1]], [0.0, 0.0, 1.0]]
    hn_t1 = [[sum(hn[i][k] * t1[k][j] for k in range(3)) for j in range(3)] for i in range(3)]
    h = [[hn_t1[0][j] / s2 + c2[0] * hn_t1[2][j] for j in range(3)],
         [hn_t1[1][j] / s2 + c2[1] * hn_t1[2][j] for j in range(3)],
         hn_t1[2]]
    h = jnp.stack([jnp.stack([jnp.broadcast_to(v, s1.shape) for v in row]) for row in h])
    z = h[2, 2]
    ok = jnp.abs(z) > _TINY
    return h / jnp.where(ok, z, 1.0)


def homography_4pt(src4: jax.Array, dst4: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Normalised 4-point homography (exact through the 4 correspondences).

    Args:
      src4, dst4: (4, 2) points.

    Returns:
      H (3, 3) and ok (), False when the result is not finite (a degenerate sample gives a
      singular H; :func:`sample_is_good` screens those out first).
    """
    h = _homography_4pt_batch(src4[..., None], dst4[..., None])[..., 0]
    return h, jnp.all(jnp.isfinite(h)) & (jnp.abs(jnp.linalg.det(h)) > _TINY)


def homography_lsq(src: jax.Array, dst: jax.Array, w: jax.Array) -> jax.Array:
    """Weighted least-squares normalised DLT: the smallest eigenvector of A^T W A.

    Args:
      src, dst: (n, 2) finite points.
      w: (n,) non-negative weights (an inlier mask as float).

    Returns:
      H (3, 3); not finite or meaningless when fewer than 4 points carry weight.
    """
    s1, c1 = _normaliser(src, w)
    s2, c2 = _normaliser(dst, w)
    a = _dlt_rows((src - c1) * s1, (dst - c2) * s2)
    m = jnp.einsum("nki,nkj,n->ij", a, a, w, precision=jax.lax.Precision.HIGHEST)
    _, vecs = jnp.linalg.eigh(m)
    hn = vecs[:, 0].reshape(3, 3)
    return _denormalise(hn, s1, c1, s2, c2)


def project(h: jax.Array, pts: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Points mapped by H, (n, 2), and the homogeneous depth z (n,)."""
    p = pts @ h[:, :2].T + h[:, 2]
    z = p[:, 2]
    safe = jnp.where(jnp.abs(z) > _TINY, z, 1.0)
    return p[:, :2] / safe[:, None], z


def reprojection_error2(h: jax.Array, src: jax.Array, dst: jax.Array) -> jax.Array:
    """Forward squared reprojection error |H src - dst|^2 (n,); +inf where H maps to infinity."""
    q, z = project(h, src)
    e2 = jnp.sum((q - dst) ** 2, axis=-1)
    return jnp.where((jnp.abs(z) > _TINY) & jnp.isfinite(e2), e2, jnp.inf)


def _errors_batch(h: jax.Array, src: jax.Array, dst: jax.Array) -> jax.Array:
    """Squared forward errors of (B, 3, 3) homographies on (n, 2) points, (B, n); inf at infinity."""
    x, y = src[None, :, 0], src[None, :, 1]
    c = [[h[:, i, j][:, None] for j in range(3)] for i in range(3)]
    z = c[2][0] * x + c[2][1] * y + c[2][2]
    ok = jnp.abs(z) > _TINY
    zs = jnp.where(ok, z, 1.0)
    du = (c[0][0] * x + c[0][1] * y + c[0][2]) / zs - dst[None, :, 0]
    dv = (c[1][0] * x + c[1][1] * y + c[1][2]) / zs - dst[None, :, 1]
    e2 = du * du + dv * dv
    return jnp.where(ok & jnp.isfinite(e2), e2, jnp.inf)


def _cross(a, b, c):
    return (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])


def _good_batch(src4: jax.Array, dst4: jax.Array, min_area: float) -> jax.Array:
    """sample_is_good for samples laid out batch-last, (4, 2, B) -> (B,)."""
    good = jnp.ones(src4.shape[2:], bool)
    for i, j, k in _TRIPLETS:
        cs = _cross(src4[i], src4[j], src4[k])
        cd = _cross(dst4[i], dst4[j], dst4[k])
        good &= (jnp.abs(cs) > 2 * min_area) & (jnp.abs(cd) > 2 * min_area)
        good &= jnp.sign(cs) == jnp.sign(cd)
    return good


def sample_is_good(src4: jax.Array, dst4: jax.Array, *, min_area: float = 0.5) -> jax.Array:
    """False for a degenerate 4-point sample (4, 2) -> () bool.

    Degenerate: any of the four triangles has an area <= ``min_area`` px^2 in either image
    (three points collinear or coincident, duplicates included), or a triangle's orientation
    differs between the images.
    """
    return _good_batch(src4[..., None], dst4[..., None], min_area)[0]


def sample_indices(key: jax.Array, mask: jax.Array, num: int, size: int) -> tuple[jax.Array, jax.Array]:
    """``num`` samples of ``size`` distinct indices, each uniform over the True rows of mask.

    Uses ``size`` random numbers per sample (the sequential draw without replacement: the
    j-th index is uniform over the m - j rows not drawn yet), not one per row, since the
    PRNG dominates the cost on CPU otherwise.

    Returns:
      indices (num, size) int32 into mask, and ok (num,) bool (False when mask has fewer
      than ``size`` True rows; the indices are then meaningless).
    """
    n = mask.shape[0]
    m = jnp.sum(mask).astype(jnp.int32)
    # rows[j] = index of the j-th True row (compaction by a scatter, no sort).
    pos = jnp.cumsum(mask) - 1
    rows = jnp.zeros((n,), jnp.int32).at[jnp.where(mask, pos, n)].set(
        jnp.arange(n, dtype=jnp.int32), mode="drop")
    u = jax.random.uniform(key, (num, size), jnp.float32)
    chosen = []
    for j in range(size):
        span = jnp.maximum(m - j, 1)
        r = jnp.minimum((u[:, j] * span.astype(jnp.float32)).astype(jnp.int32), span - 1)
        # Skip over the ranks already drawn, in increasing order.
        for c in _sorted_columns(chosen):
            r = r + (r >= c).astype(jnp.int32)
        chosen.append(r)
    ranks = jnp.stack(chosen, axis=-1)
    return rows[jnp.clip(ranks, 0, n - 1)], jnp.broadcast_to(m >= size, (num,))


def _sorted_columns(cols):
    """The columns sorted elementwise ascending (a tiny sorting network, len(cols) <= 3)."""
    cols = list(cols)
    for i in range(len(cols)):
        for j in range(len(cols) - 1 - i):
            a, b = cols[j], cols[j + 1]
            cols[j], cols[j + 1] = jnp.minimum(a, b), jnp.maximum(a, b)
    return cols


def ransac_homography(
    key: jax.Array,
    src: jax.Array,
    dst: jax.Array,
    mask: jax.Array,
    *,
    threshold: float = 5.0,
    num_hypotheses: int = 100,
    refine_iters: int = 2,
    min_area: float = 0.5,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """RANSAC homography from masked correspondences, deterministic for a given key.

    Args:
      key: PRNG key.
      src, dst: (n, 2) query and reference points of the candidate correspondences.
      mask: (n,) bool, which rows are correspondences (non-finite rows are dropped).
      threshold: inlier threshold in pixels on the forward reprojection error.
      num_hypotheses: how many 4-point samples are drawn and scored (static).
      refine_iters: least-squares refits on the best model's inliers, each followed by a
        recount and kept only if it has at least as many inliers (static).
      min_area: triangle area (px^2) at or below which a sample is degenerate.

    Returns:
      H (3, 3), inliers (n,) bool and the inlier count () int32. With fewer than 4 usable
      correspondences, or no non-degenerate sample, the count is 0, the inlier mask empty
      and H the identity.
    """
    finite = jnp.all(jnp.isfinite(src), -1) & jnp.all(jnp.isfinite(dst), -1)
    mask = mask & finite
    # Zeros in unused rows keep NaN out of the weighted sums (0 * NaN is NaN).
    src = jnp.where(mask[:, None], src, 0.0).astype(jnp.float32)
    dst = jnp.where(mask[:, None], dst, 0.0).astype(jnp.float32)
    thr2 = jnp.float32(threshold) ** 2

    idx, drawn = sample_indices(key, mask, num_hypotheses, 4)
    s4, d4 = src[idx], dst[idx]
    s4t, d4t = jnp.moveaxis(s4, 0, -1), jnp.moveaxis(d4, 0, -1)  # (4, 2, H): batch-last
    hs = jnp.moveaxis(_homography_4pt_batch(s4t, d4t), -1, 0)
    ok = (drawn & _good_batch(s4t, d4t, min_area)
          & jnp.all(jnp.isfinite(hs), (1, 2)))

    def inliers_of(h):  # the same arithmetic as the batched counts, so they agree exactly
        return mask & (_errors_batch(h[None], src, dst)[0] <= thr2)

    # Only the counts leave this fusion: the (hypotheses, n) inlier masks are never stored
    # (vmapped over a batch they would be the largest array of the whole re-rank); the
    # winner's mask is recomputed from its model.
    counts = jnp.sum(mask[None, :] & (_errors_batch(hs, src, dst) <= thr2), -1)
    counts = jnp.where(ok, counts, -1)
    best = jnp.argmax(counts)
    h_best = hs[best]
    in_best = inliers_of(h_best)
    c_best = jnp.where(counts[best] >= 0, jnp.sum(in_best), -1)

    for _ in range(refine_iters):
        h_new = homography_lsq(src, dst, in_best.astype(jnp.float32))
        in_new = inliers_of(h_new)
        c_new = jnp.sum(in_new)
        take = jnp.all(jnp.isfinite(h_new)) & (c_best >= 4) & (c_new >= c_best)
        h_best = jnp.where(take, h_new, h_best)
        in_best = jnp.where(take, in_new, in_best)
        c_best = jnp.where(take, c_new, c_best)

    found = c_best >= 4
    h_out = jnp.where(found, h_best, jnp.eye(3, dtype=jnp.float32))
    return h_out, in_best & found, jnp.where(found, c_best, 0).astype(jnp.int32)
