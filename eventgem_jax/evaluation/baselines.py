"""The numerics of the classic place-recognition baselines that need no learned weights, which
the methods ``sad`` and ``sparse-event-vpr`` (:mod:`eventgem_jax.evaluation.methods`) compose
into a **similarity** matrix, refs x queries (R, Q), float32, higher = more similar (the
negated distance), so they rank the same way as the cosine similarity of the learned methods.

* SAD (:func:`sad_features`, :func:`pairwise_neg_l1` with ``mean``) -- sum of absolute differences (reported as the mean over pixels, a
  constant factor that changes no ranking) of downsampled, normalised frames. Downsampling is
  area averaging (OpenCV's ``INTER_AREA`` for shrinking: two small matrix products with
  :func:`eventgem_jax.frames.resize.area_weights`); normalisation is per frame: subtract the mean, divide by the standard deviation
  (+1e-8), the usual SeqSLAM-style whole-image normalisation.
* Sparse-Event-VPR (:func:`saliency_probabilities`, :func:`choose_sparse_pixels`,
  :func:`pairwise_neg_l1`) -- Fischer & Milford 2022, "How Many Events Do You Need?",
  single-frame: event-count frames (both polarities summed), bursts clipped at 10 events per
  pixel; pixels chosen once, on the reference traverse, by sampling with probability
  proportional to the pixel's mean clipped count over the reference frames (pixels above mean +
  2 std get weight 0.01, the outlier correction), rejecting any pixel within 7 px (Euclidean,
  ``<=``) of one already chosen; the same pixels are read in the query; distance = sum of
  absolute differences (cityblock) over those pixels.
* As Event-LAB runs it (``baselines/sparse_event.py`` + ``sparse_event.yaml``): 150 pixels
  (:data:`SPARSE_NUM_PIXELS`); :func:`sequence_distances` (their ``compute_distance_matrices``:
  a 'valid' convolution of the cityblock matrix with an L x L identity kernel, / L; L = 10 in
  the yaml, :data:`SPARSE_SEQ_LEN`) gives the (R - L + 1, Q - L + 1) matrix that is scored; and
  its metrics step (``run_metrics``) resizes the ground truth nearest-neighbour to that shape and
  dilates it again by ``ground_truth_tolerance`` rows (:func:`eventlab_metric_gt`). Event-LAB
  draws the pixels with numpy's unseeded global generator; here the draw is seeded.
  :func:`choose_sparse_pixels` shrinks the 7 px radius where a small sensor cannot hold the
  pixels at that spacing (150 pixels cannot sit 7 px apart on an 80x80 Speck frame).

The pairwise L1 runs under ``jit`` in fixed-size query chunks (the last one padded) and loops
over reference rows inside, so memory stays under ``memory_bytes`` (default 256 MiB) and the
compiled shape never changes.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from eventgem_jax.errors import EventGemError
from eventgem_jax.evaluation.groundtruth import resize_nearest
from eventgem_jax.frames.resize import area_weights

SPARSE_BURST_CLIP = 10.0
SPARSE_NUM_PIXELS = 150  # Event-LAB's sparse_event.yaml (the paper of Fischer & Milford: up to 100s)
SPARSE_SUPPRESSION_RADIUS = 7.0
SPARSE_SEQ_LEN = 10  # Event-LAB's sparse_event.yaml (5 in an earlier commit)
# Random sequential placement of discs jams near 55 % cover; a radius of 0.59 sqrt(area / n)
# keeps the cover near half of that, where a draw rarely needs 100 tries in a row.
SPARSE_RADIUS_FIT = 0.59
DEFAULT_MEMORY_BYTES = 256 << 20


# --------------------------------------------------------------------------- helpers


def _as_frames(frames, name) -> np.ndarray:
    f = np.asarray(frames)
    if f.ndim == 4:
        f = f.sum(axis=-1)  # channels (e.g. polarities) summed
    if f.ndim != 3:
        raise EventGemError(f"{name} frames must be (N, H, W) or (N, H, W, C), got shape {f.shape}")
    if f.shape[0] == 0:
        raise EventGemError(f"{name} traverse has no frames")
    if not np.isfinite(f).all():
        raise EventGemError(f"{name} frames contain NaN or infinite values")
    return f.astype(np.float32)


REF_ROWS_PER_STEP = 16


@jax.jit
def _neg_l1_chunk(refs, qry):
    """-(sum |r - q|) for refs (R, D) x queries (c, D) -> (R, c).

    Loops over reference rows, 16 at a time (``lax.map``), so each step is a small
    (16, c, D) fused reduction instead of one (R, c, D) broadcast that outgrows the caches.
    """
    return -jax.lax.map(lambda rr: jnp.sum(jnp.abs(rr[None, :] - qry), axis=-1), refs,
                        batch_size=REF_ROWS_PER_STEP)


def pairwise_neg_l1(refs, qrys, *, mean: bool = False, memory_bytes: int = DEFAULT_MEMORY_BYTES) -> np.ndarray:
    """(R, Q) negated L1 distance between rows of ``refs`` (R, D) and ``qrys`` (Q, D).

    Queries go in fixed-size chunks (the last padded, so one compiled shape), sized so that
    both the (16, chunk, D) step and the (R, chunk) block stay under ``memory_bytes``.
    """
    refs = jnp.asarray(refs, jnp.float32)
    qrys = np.asarray(qrys, np.float32)
    R, D = refs.shape
    Q = qrys.shape[0]
    per_query = max(REF_ROWS_PER_STEP * D * 4, R * 4)
    chunk = int(max(1, min(Q, memory_bytes // per_query)))
    out = np.empty((R, Q), np.float32)
    for j0 in range(0, Q, chunk):
        q = qrys[j0:j0 + chunk]
        n = len(q)
        if n < chunk:
            q = np.concatenate([q, np.zeros((chunk - n, D), np.float32)])
        out[:, j0:j0 + n] = np.asarray(_neg_l1_chunk(refs, jnp.asarray(q)))[:, :n]
    if mean:
        out /= D
    return out


# --------------------------------------------------------------------------- SAD


@jax.jit
def _downsample_normalise(frames, wy, wx):
    small = jnp.einsum("oh,nhw,pw->nop", wy, frames, wx)
    flat = small.reshape(small.shape[0], -1)
    mu = flat.mean(axis=1, keepdims=True)
    sd = flat.std(axis=1, keepdims=True)
    return (flat - mu) / (sd + 1e-8)


def sad_features(frames, *, size=(32, 32), batch: int = 256) -> np.ndarray:
    """(N, h*w) area-downsampled, per-frame standardised frames (``size`` = (h, w))."""
    f = _as_frames(frames, "input")
    h, w = (int(v) for v in size)
    if h <= 0 or w <= 0:
        raise EventGemError(f"SAD size must be positive, got {size}")
    H, W = f.shape[1:]
    if h > H or w > W:
        raise EventGemError(f"SAD size {h}x{w} is larger than the frames {H}x{W}")
    wy, wx = jnp.asarray(area_weights(H, h)), jnp.asarray(area_weights(W, w))
    out = []
    for i in range(0, len(f), batch):
        chunk = f[i:i + batch]
        n = len(chunk)
        if n < batch and len(f) > batch:
            chunk = np.concatenate([chunk, np.zeros((batch - n, H, W), np.float32)])
        out.append(np.asarray(_downsample_normalise(jnp.asarray(chunk), wy, wx))[:n])
    return np.concatenate(out)


# --------------------------------------------------------------------------- sparse-event-vpr


def saliency_probabilities(ref_counts: np.ndarray) -> np.ndarray:
    """(H, W) pixel sampling probabilities from the reference's mean (clipped) count per pixel."""
    m = np.asarray(ref_counts, np.float64).mean(axis=0)
    p = m.copy()
    p[p > m.mean() + 2 * m.std()] = 0.01  # outlier correction, as published
    total = p.sum()
    if not total > 0:
        raise EventGemError("the reference traverse has no events: cannot choose informative pixels")
    return p / total


def select_sparse_pixels(prob: np.ndarray | None, *, shape, num_pixels: int = SPARSE_NUM_PIXELS,
                         radius: float = SPARSE_SUPPRESSION_RADIUS, seed: int = 0,
                         max_rejections: int = 100) -> np.ndarray:
    """(num_pixels, 2) (y, x) pixels drawn with ``prob`` (uniform if None), none within ``radius``."""
    H, W = shape
    rng = np.random.default_rng(seed)
    flat_p = None if prob is None else np.asarray(prob, np.float64).reshape(-1)
    chosen: list[tuple[int, int]] = []
    rejections = 0
    while len(chosen) < num_pixels:
        idx = int(rng.choice(H * W, p=flat_p))
        y, x = divmod(idx, W)
        if not chosen or np.all(np.hypot(*(np.asarray(chosen) - (y, x)).T) > radius):
            chosen.append((y, x))
            rejections = 0
        else:
            rejections += 1
            if rejections > max_rejections:
                raise EventGemError(f"could not place pixel {len(chosen) + 1} of {num_pixels} at least "
                                    f"{radius} px from the others after {max_rejections} tries "
                                    f"(ask for fewer pixels or a smaller radius)")
    return np.asarray(chosen, np.int64)


def choose_sparse_pixels(prob: np.ndarray | None, *, shape, num_pixels: int = SPARSE_NUM_PIXELS,
                         radius: float = SPARSE_SUPPRESSION_RADIUS, seed: int = 0) -> tuple[np.ndarray, float]:
    """:func:`select_sparse_pixels` on any sensor: the radius is capped at ``0.59 sqrt(H W / n)``
    (so 7 px on a DAVIS346 or larger, less on a small sensor) and shrunk by 0.8 after a draw
    that gets stuck. Returns ((num_pixels, 2) (y, x) pixels, the radius used)."""
    H, W = shape
    drawable = H * W if prob is None else int(np.count_nonzero(np.asarray(prob) > 0))
    if num_pixels > drawable:
        raise EventGemError(f"only {drawable} pixels of the {H}x{W} reference fired: cannot choose {num_pixels} "
                            f"(ask for fewer --sparse-pixels)")
    r = min(float(radius), SPARSE_RADIUS_FIT * float(np.sqrt(H * W / num_pixels)))
    while True:
        try:
            return select_sparse_pixels(prob, shape=shape, num_pixels=num_pixels, radius=r, seed=seed), r
        except EventGemError:
            if r < 1.0:
                raise
            r *= 0.8


@functools.partial(jax.jit, static_argnames=("seq_len",))
def sequence_distances(dist, *, seq_len: int):
    """(R - L + 1, Q - L + 1) sequence-matched distances: ``out[i, j] = mean_k dist[i + k, j + k]``,
    k < L, as sparse-event-vpr's ``compute_distance_matrices`` (torch ``conv2d`` of the matrix
    with ``eye(L)``, valid padding, divided by L)."""
    R, Q = dist.shape
    acc = sum(jax.lax.dynamic_slice(dist, (k, k), (R - seq_len + 1, Q - seq_len + 1)) for k in range(seq_len))
    return acc / seq_len


def dilate_rows(gt, rows: int) -> np.ndarray:
    """Event-LAB's ``create_GTtol``: every true cell also marks the ``rows`` cells above and below it
    in its column (clipped at the matrix edge)."""
    g = np.asarray(gt, bool)
    if rows <= 0:
        return g.copy()
    c = np.concatenate([np.zeros((1, g.shape[1]), np.int64), np.cumsum(g, axis=0)])
    i = np.arange(g.shape[0])
    return (c[np.minimum(i + rows + 1, g.shape[0])] - c[np.maximum(i - rows, 0)]) > 0


def eventlab_metric_gt(gt, shape, rows: int) -> np.ndarray:
    """The ground truth Event-LAB's ``run_metrics`` scores a (R', Q') matrix against: the ground
    truth resized nearest-neighbour to (R', Q') when its shape differs (skimage ``resize(order=0)``),
    then dilated by ``rows`` (``create_GTtol(GT, ground_truth_tolerance)``)."""
    g = np.asarray(gt, bool)
    if g.shape != tuple(shape):
        g = resize_nearest(g, shape)
    return dilate_rows(g, rows)
