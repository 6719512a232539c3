"""EventVLAD's denoiser input: polarity frames -> normalised event images -> sliding triplets.

What Event-LAB's ``utils/eventvlad_denoiser.py`` (EventLAB-Team/Event-LAB @ 7426cd6) does to
the ``frame_%06d.npy`` polarity frames it is given, as pure jit-able functions:

* The frames are Event-LAB's polarity frames: per-pixel counts (H, W, 2), channel 0 =
  positive, one per non-overlapping time window, i.e. this package's
  :func:`eventgem_jax.frames.representations.histogram` with the ``pos_neg`` order.
* Per frame (:func:`denoiser_image`): ``g = pos + neg`` (``npy_mode="sum"``); ``to_float01``:
  a frame already in [0, 1] is only clipped, otherwise it is divided by its 99th percentile
  (numpy's linear percentile over every pixel, zeros included; the frame's max, at least
  1, when that percentile is 0) and clipped to [0, 1]; crop from the top-left to multiples
  of 2**dep_u = 32 (260x346 -> 256x320); ``cv2.resize(INTER_AREA)`` to 256x256, a
  non-uniform squeeze.
* Frames i, i+1, i+2 form triplet i (:func:`sliding_triplets`), the denoiser's (256, 256, 3)
  input, bins as channels in time order. Its output is named after the centre frame, so
  n frames give n - 2 places: window i + 1 for triplet i (:func:`triplet_centres`); the
  first and last window of a traverse have no descriptor.

Shapes are NHWC-style (..., H, W); float32 throughout.

Known difference: numpy interpolates the percentile between its two neighbours in float64
and rounds once to float32; this interpolates in float32. The two agree exactly when the
neighbours are equal (the usual case for count frames: p99 sits on a plateau of equal
counts) and otherwise to about one float32 ulp of the divisor.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from eventgem_jax.errors import EventGemError
from eventgem_jax.frames.representations import exact_div
from eventgem_jax.frames.resize import area_weights

__all__ = ["GRAY_MODES", "DenoiserInputSpec", "denoiser_image", "gray_from_polarity", "percentile_linear",
           "sliding_triplets", "to_float01", "triplet_centres"]

GRAY_MODES = ("sum", "pos", "neg", "diff")
# to_float01's "already normalised" test (max <= 1 + 1e-6 and min >= -1e-6, in float64) on
# float32 values: the float32 bounds that give the same answer.
def _f32_bound(x: float, *, upper: bool) -> np.float32:
    f = np.float32(x)
    outside = np.float64(f) > x if upper else np.float64(f) < x
    return np.nextafter(f, np.float32(0)) if outside else f


_MAX_OK = _f32_bound(1.0 + 1e-6, upper=True)
_MIN_OK = _f32_bound(-1e-6, upper=False)


@dataclasses.dataclass(frozen=True, kw_only=True)
class DenoiserInputSpec:
    """The denoiser script's input options (Event-LAB's defaults; hashable: a static jit argument).

    gray: how (H, W, 2) polarity counts become one image (``--npy_mode``).
    percentile: the normaliser (``--npy_percentile``).
    crop_multiple: 2**dep_u (``--dep_u 5``): crop H and W from the top-left to multiples of it.
    size: the square side the cropped image is area-resized to (``--size``).
    """

    gray: str = "sum"
    percentile: float = 99.0
    crop_multiple: int = 32
    size: int = 256

    def __post_init__(self):
        if self.gray not in GRAY_MODES:
            raise EventGemError(f"unknown gray mode {self.gray!r}; expected one of {', '.join(GRAY_MODES)}")
        if not 0.0 <= self.percentile <= 100.0:
            raise EventGemError(f"percentile must be in [0, 100], got {self.percentile}")
        if self.crop_multiple < 1 or self.size < 1:
            raise EventGemError(f"crop_multiple and size must be positive, got {self.crop_multiple}, {self.size}")

    def cropped_hw(self, height: int, width: int) -> tuple[int, int]:
        m = self.crop_multiple
        h, w = height - height % m, width - width % m
        if h < self.size or w < self.size:
            raise EventGemError(f"a {height}x{width} frame crops to {h}x{w}, smaller than the denoiser's "
                                f"{self.size}x{self.size} input (INTER_AREA only shrinks here)")
        return h, w


def gray_from_polarity(frame: jax.Array, mode: str = "sum") -> jax.Array:
    """(..., H, W, 2) [pos, neg] counts -> (..., H, W) float32, as the script's ``npy_mode``."""
    if frame.shape[-1] != 2:
        raise EventGemError(f"polarity frames must be (..., H, W, 2), got shape {tuple(frame.shape)}")
    f = frame.astype(jnp.float32)
    if mode == "sum":
        return f[..., 0] + f[..., 1]
    if mode == "pos":
        return f[..., 0]
    if mode == "neg":
        return f[..., 1]
    if mode == "diff":
        return jnp.abs(f[..., 0] - f[..., 1])
    raise EventGemError(f"unknown gray mode {mode!r}; expected one of {', '.join(GRAY_MODES)}")


def _percentile_taps(n: int, q: float) -> tuple[int, int, float]:
    """numpy's linear percentile of n values: (lower rank, upper rank, weight of the upper)."""
    qf = np.float64(q) / 100.0  # np.percentile divides q by 100 first
    virtual = n * qf + (1.0 + qf * (1.0 - 1.0 - 1.0)) - 1.0  # numpy's alpha = beta = 1 form
    if virtual >= n - 1:
        return n - 1, n - 1, 0.0
    if virtual < 0:
        return 0, 0, 0.0
    lo = int(math.floor(virtual))
    return lo, lo + 1, float(virtual - lo)


def percentile_linear(x: jax.Array, q: float) -> jax.Array:
    """``np.percentile(x, q)`` (method 'linear') over all elements, float32 (see module note).

    The two order statistics come from one ``lax.top_k`` of the largest values, not a sort.
    """
    flat = x.reshape(-1).astype(jnp.float32)
    n = flat.shape[0]
    lo, hi, t = _percentile_taps(n, q)
    top = jax.lax.top_k(flat, n - lo)[0]  # descending: rank r is top[n - 1 - r]
    a, b = top[n - 1 - lo], top[n - 1 - hi]
    d = b - a
    # numpy's _lerp: a + d t below t = 0.5, b - d (1 - t) from there.
    return a + d * np.float32(t) if t < 0.5 else b - d * np.float32(1.0 - t)


def to_float01(g: jax.Array, percentile: float = 99.0) -> jax.Array:
    """The script's ``to_float01`` on one float image (H, W): [0, 1] float32."""
    g = g.astype(jnp.float32)
    already = (jnp.max(g) <= _MAX_OK) & (jnp.min(g) >= _MIN_OK)
    v = percentile_linear(g, percentile)
    v = jnp.where(jnp.isfinite(v) & (v > 0), v, jnp.maximum(jnp.max(g), 1.0))
    scaled = exact_div(g, v)
    return jnp.clip(jnp.where(already, g, scaled), 0.0, 1.0)


def denoiser_image(frame: jax.Array, spec: DenoiserInputSpec = DenoiserInputSpec()) -> jax.Array:
    """One polarity frame (H, W, 2) -> the denoiser's (size, size) float32 image in [0, 1]."""
    if frame.ndim != 3:
        raise EventGemError(f"denoiser_image expects one frame (H, W, 2), got shape {tuple(frame.shape)}")
    img = to_float01(gray_from_polarity(frame, spec.gray), spec.percentile)
    h, w = spec.cropped_hw(frame.shape[0], frame.shape[1])
    img = img[:h, :w]  # make_divisible: top-left crop
    wy = jnp.asarray(area_weights(h, spec.size))
    wx = jnp.asarray(area_weights(w, spec.size))
    hp = jax.lax.Precision.HIGHEST
    return jnp.einsum("ph,hw,ow->po", wy, img, wx, precision=hp) if h != spec.size else \
        jnp.einsum("hw,ow->ho", img, wx, precision=hp)


def sliding_triplets(images: jax.Array) -> jax.Array:
    """(n, H, W) event images -> (n - 2, H, W, 3): triplet i holds images i, i+1, i+2."""
    if images.ndim != 3:
        raise EventGemError(f"sliding_triplets expects (n, H, W) images, got shape {tuple(images.shape)}")
    if images.shape[0] < 3:
        raise EventGemError(f"EventVLAD needs at least 3 windows (one triplet), got {images.shape[0]}")
    return jnp.stack([images[:-2], images[1:-1], images[2:]], axis=-1)


def triplet_centres(n_windows: int) -> np.ndarray:
    """The window index each triplet's descriptor belongs to: 1 .. n - 2 (the centre frame)."""
    if n_windows < 3:
        raise EventGemError(f"EventVLAD needs at least 3 windows (one triplet), got {n_windows}")
    return np.arange(1, n_windows - 1, dtype=np.int64)
