"""Resizes that reproduce ``torch.nn.functional.interpolate`` on CPU (float32, NHWC), and
OpenCV's ``INTER_AREA`` shrink (on (..., H, W) maps).

jax.image.resize computes its weights in a different (exact) arithmetic and always
antialiases on downsampling; neither dm-pix nor OpenCV offers torch's float32 source-index
rule. So the interpolation taps and weights are computed here once per static shape, in
numpy float32 with torch's exact operation order, and applied as two separable gathers
(first along width, then along height, as torch's kernel nests them). The area shrink is
two matmuls with OpenCV's per-axis area table (:func:`area_weights`), shared by the depth
re-rank and the SAD baseline.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from eventgem_jax.errors import EventGemError


@functools.lru_cache(maxsize=64)
def bilinear_taps(in_size: int, out_size: int, align_corners: bool = False):
    """(i0, i1, w0, w1) for one axis, as torch's upsample_bilinear2d computes them in float32."""
    if in_size <= 0 or out_size <= 0:
        raise EventGemError(f"resize sizes must be positive, got {in_size} -> {out_size}")
    dst = np.arange(out_size, dtype=np.float32)
    if align_corners:
        scale = np.float32((in_size - 1) / (out_size - 1)) if out_size > 1 else np.float32(0)
        src = (scale * dst).astype(np.float32)
    else:
        scale = np.float32(np.float32(in_size) / np.float32(out_size))
        # One rounding: torch evaluates scale * (dst + 0.5) - 0.5 as a fused multiply-add.
        src = (np.float64(scale) * (dst.astype(np.float64) + 0.5) - 0.5).astype(np.float32)
        src = np.maximum(src, np.float32(0))
    i0 = np.floor(src).astype(np.int32)
    i0 = np.minimum(i0, in_size - 1)
    i1 = np.minimum(i0 + 1, in_size - 1)
    w1 = (src - i0.astype(np.float32)).astype(np.float32)
    w0 = (np.float32(1) - w1).astype(np.float32)
    return i0, i1, w0, w1


TORCH_LAYOUTS = ("channels_last", "contiguous")


def resize_bilinear(x: jnp.ndarray, out_hw: tuple[int, int], *, align_corners: bool = False,
                    torch_layout: str = "channels_last") -> jnp.ndarray:
    """torch ``interpolate(mode='bilinear', antialias=False)`` on an (..., H, W, C) array.

    torch's CPU kernel depends on the input's memory layout, and so does the last bit:
    ``"channels_last"`` (what a permuted HWC array gives torch, e.g. the ECDPT input)
    interpolates along width, then height; ``"contiguous"`` (an NCHW tensor with C > 1, e.g.
    the DPT head's maps) weights the four neighbours with products h_w * w_w and accumulates
    them in one fused multiply-add chain. Both are bit-exact with torch under ``jax.jit``
    (XLA fuses ``a * b + c`` like torch's compiled kernel does).
    """
    if x.ndim < 3:
        raise EventGemError(f"resize_bilinear expects (..., H, W, C), got shape {x.shape}")
    if torch_layout not in TORCH_LAYOUTS:
        raise EventGemError(f"torch_layout must be one of {TORCH_LAYOUTS}, got {torch_layout!r}")
    h, w = x.shape[-3], x.shape[-2]
    oh, ow = int(out_hw[0]), int(out_hw[1])
    hi0, hi1, hw0, hw1 = bilinear_taps(h, oh, align_corners)
    wi0, wi1, ww0, ww1 = bilinear_taps(w, ow, align_corners)
    if torch_layout == "contiguous":
        r0, r1 = jnp.take(x, hi0, axis=-3), jnp.take(x, hi1, axis=-3)
        x00, x01 = jnp.take(r0, wi0, axis=-2), jnp.take(r0, wi1, axis=-2)
        x10, x11 = jnp.take(r1, wi0, axis=-2), jnp.take(r1, wi1, axis=-2)
        w00, w01, w10, w11 = (jnp.asarray(np.outer(a, b).astype(np.float32))[:, :, None]
                              for a, b in ((hw0, ww0), (hw0, ww1), (hw1, ww0), (hw1, ww1)))
        return ((x00 * w00 + x01 * w01) + x10 * w10) + x11 * w11
    ww0 = jnp.asarray(ww0)[:, None]
    ww1 = jnp.asarray(ww1)[:, None]
    rows = jnp.take(x, wi0, axis=-2) * ww0 + jnp.take(x, wi1, axis=-2) * ww1
    hw0 = jnp.asarray(hw0)[:, None, None]
    hw1 = jnp.asarray(hw1)[:, None, None]
    return hw0 * jnp.take(rows, hi0, axis=-3) + hw1 * jnp.take(rows, hi1, axis=-3)


# --------------------------------------------------------------------------- bicubic

CUBIC_A = -0.75  # torch's (and OpenCV's) cubic convolution constant


def interpolate_output_size(in_size: int, scale_factor: float) -> int:
    """The output length torch's ``interpolate(scale_factor=...)`` picks: floor(in * s) in float64."""

    return int(math.floor(float(in_size) * float(scale_factor)))


def _source_scale(in_size: int, out_size: int, align_corners: bool, scale_factor: float | None) -> np.float32:
    # torch's area_pixel_compute_scale: align_corners ignores a given scale factor; otherwise
    # a given scale factor s maps coordinates with 1/s (computed in float64, then float32),
    # and only without one is in/out used. The two differ for the pos-embed resize.
    if align_corners:
        return np.float32(np.float32(in_size - 1) / np.float32(out_size - 1)) if out_size > 1 else np.float32(0)
    if scale_factor is not None and scale_factor > 0:
        return np.float32(1.0 / float(scale_factor))
    return np.float32(np.float32(in_size) / np.float32(out_size))


def _fma32(a, b, c):
    """float32 a * b + c with one rounding (torch's CPU kernels are built with FMA contraction)."""
    return (np.asarray(a, np.float64) * np.asarray(b, np.float64) + np.asarray(c, np.float64)).astype(np.float32)


@functools.lru_cache(maxsize=64)
def bicubic_taps(in_size: int, out_size: int, align_corners: bool = False, scale_factor: float | None = None):
    """(idx (out, 4) int32, w (out, 4) float32) for one axis, as torch's upsample_bicubic2d (CPU).

    Source index scale * (dst + 0.5) - 0.5, not clamped (cubic); base index floor(src) capped
    at in - 1; t = clamp(src - base, 0, 1); taps base - 1 .. base + 2 clamped to the border;
    weights from the A = -0.75 cubic convolution, all in float32.
    """
    if in_size <= 0 or out_size <= 0:
        raise EventGemError(f"resize sizes must be positive, got {in_size} -> {out_size}")
    scale = _source_scale(in_size, out_size, align_corners, scale_factor)
    dst = np.arange(out_size, dtype=np.float32)
    if align_corners:
        src = (scale * dst).astype(np.float32)
    else:
        src = _fma32(scale, dst + np.float32(0.5), np.float32(-0.5))
    base = np.minimum(np.floor(src).astype(np.int64), in_size - 1)
    t = np.clip((src - base.astype(np.float32)).astype(np.float32), np.float32(0), np.float32(1))
    a = np.float32(CUBIC_A)

    # Which products torch's compiled kernel fuses into FMAs was found by matching its
    # weights bit for bit (tests/test_resize.py): the index computation and the first two
    # steps of the outer polynomial are fused, the rest is not.
    def conv1(x):  # |x| <= 1: ((A + 2) x - (A + 3)) x x + 1
        p = ((a + np.float32(2)) * x - (a + np.float32(3))).astype(np.float32)
        return ((p * x).astype(np.float32) * x + np.float32(1)).astype(np.float32)

    def conv2(x):  # 1 < |x| < 2: ((A x - 5A) x + 8A) x - 4A
        p = _fma32(_fma32(a, x, np.float32(-5) * a), x, np.float32(8) * a)
        return ((p * x).astype(np.float32) - np.float32(4) * a).astype(np.float32)

    one = np.float32(1)
    t2 = (one - t).astype(np.float32)
    w = np.stack([conv2((t + one).astype(np.float32)), conv1(t), conv1(t2), conv2((t2 + one).astype(np.float32))], -1)
    idx = np.clip(base[:, None] + np.arange(-1, 3)[None, :], 0, in_size - 1).astype(np.int32)
    return idx, w.astype(np.float32)


def _apply_taps(x, idx, w, axis):
    # Sequential multiply-accumulate over the 4 taps, in torch's order.
    shape = [1] * x.ndim
    shape[axis] = idx.shape[0]
    out = jnp.take(x, idx[:, 0], axis=axis) * jnp.asarray(w[:, 0]).reshape(shape)
    for j in range(1, idx.shape[1]):
        out = out + jnp.take(x, idx[:, j], axis=axis) * jnp.asarray(w[:, j]).reshape(shape)
    return out


def resize_bicubic(x: jnp.ndarray, out_hw: tuple[int, int] | None = None, *, scale_factor=None,
                   align_corners: bool = False) -> jnp.ndarray:
    """torch ``interpolate(mode='bicubic', antialias=False)`` on an (..., H, W, C) array.

    Give either ``out_hw`` (torch's ``size``) or ``scale_factor`` (a float or (sh, sw), torch's
    ``scale_factor`` with ``recompute_scale_factor=None``): with a scale factor the output is
    floor(in * s) and coordinates map with 1/s, which is not the same as giving that size.
    """
    if x.ndim < 3:
        raise EventGemError(f"resize_bicubic expects (..., H, W, C), got shape {x.shape}")
    if (out_hw is None) == (scale_factor is None):
        raise EventGemError("resize_bicubic: give exactly one of out_hw and scale_factor")
    h, w = x.shape[-3], x.shape[-2]
    if scale_factor is not None:
        sh, sw = (scale_factor, scale_factor) if np.isscalar(scale_factor) else scale_factor
        sh, sw = float(sh), float(sw)
        oh, ow = interpolate_output_size(h, sh), interpolate_output_size(w, sw)
    else:
        sh = sw = None
        oh, ow = int(out_hw[0]), int(out_hw[1])
    if oh <= 0 or ow <= 0:
        raise EventGemError(f"resize_bicubic: output size {(oh, ow)} from input {(h, w)} is empty")
    wi, ww = bicubic_taps(w, ow, align_corners, sw)
    hi, hw = bicubic_taps(h, oh, align_corners, sh)
    rows = _apply_taps(x, wi, ww, x.ndim - 2)
    return _apply_taps(rows, hi, hw, x.ndim - 3)


# --------------------------------------------------------------------------- area (OpenCV INTER_AREA)


@functools.lru_cache(maxsize=64)
def area_weights(in_size: int, out_size: int) -> np.ndarray:
    """(out, in) float32 weights of ``cv2.resize(..., INTER_AREA)`` along one axis (downscaling).

    Each output cell covers [i * s, (i + 1) * s) of the input, s = in / out, computed in
    float64; every input pixel weighs its overlap with that cell divided by the cell's
    width, and slivers of 1e-3 px or less are ignored, as OpenCV's area table does. For an
    integer s this is the plain s-pixel mean. Upscaling (out > in) is bilinear in OpenCV
    and is not supported here.
    """
    if in_size <= 0 or out_size <= 0:
        raise EventGemError(f"area resize sizes must be positive, got {in_size} -> {out_size}")
    if out_size > in_size:
        raise EventGemError(f"area resize only shrinks; got {in_size} -> {out_size}")
    s = in_size / out_size
    w = np.zeros((out_size, in_size), np.float64)
    for i in range(out_size):
        f1 = i * s
        f2 = f1 + s
        cell = min(s, in_size - f1)
        s1 = min(int(np.ceil(f1)), in_size - 1)
        s2 = min(int(np.floor(f2)), in_size - 1)
        s1 = min(s1, s2)
        if s1 - f1 > 1e-3:
            w[i, s1 - 1] = (s1 - f1) / cell
        w[i, s1:s2] = 1.0 / cell
        if f2 - s2 > 1e-3:
            w[i, s2] = min(min(f2 - s2, 1.0), cell) / cell
    return w.astype(np.float32)


def area_resize(x: jax.Array, out_hw: tuple[int, int]) -> jax.Array:
    """``cv2.resize(x, (ow, oh), interpolation=cv2.INTER_AREA)`` on (..., H, W) float32.

    Separable: two matmuls with the tables of :func:`area_weights` (static per shape), so
    it runs inside jit on any device; agreement with OpenCV is to float32 rounding (the
    summation order differs), measured in tests/test_rerank.py. Used by the depth re-rank's
    thumbnails and the SAD baseline.
    """
    h, w = x.shape[-2], x.shape[-1]
    wy = jnp.asarray(area_weights(h, int(out_hw[0])))
    wx = jnp.asarray(area_weights(w, int(out_hw[1])))
    hp = jax.lax.Precision.HIGHEST
    rows = jnp.einsum("...hw,ow->...ho", x.astype(jnp.float32), wx, precision=hp)
    return jnp.einsum("...ho,ph->...po", rows, wy, precision=hp)
