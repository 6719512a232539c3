"""LENS input frames from event windows, as the LENS repository's tools build them.

``lens/collect_data.py`` and ``lens/tools/manual_eventframe_generator.py`` turn the events of one
time bin into an 8-bit image of the sensor's region of interest: both polarities counted per
pixel with ``frame[y - 1, x - 1] += 1`` (so row and column 0 wrap to the last ones) and stored
with ``astype(np.uint8)`` (counts wrap modulo 256). The Speck set-up crops an 80 x 80 region
(``dvs_layer.origin`` (23, 0)); on other sensors the region defaults to the centre.

Event-LAB (``baselines/lens.py``) writes its frames itself: each window's polarity frame summed
over polarity over the full sensor and stored with ``np.clip(0, 255).astype(np.uint8)`` (counts
saturate at 255; no shift): :func:`eventlab_frames`.

Input here: per-pixel event counts of each window (..., H, W) (both polarities summed, as
:mod:`eventgem_jax.representations`' histogram gives them); output (..., roi, roi) uint8.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from eventgem_jax.errors import EventGemError

__all__ = ["eventlab_frames", "frames_as_uint8", "frames_from_counts", "lens_frame", "parse_origin", "roi_origin"]

DEFAULT_ROI = 80  # the authors' roi_dim


def roi_origin(height: int, width: int, roi: int, origin: tuple[int, int] | None = None) -> tuple[int, int]:
    """(x0, y0) of the ``roi`` x ``roi`` region: ``origin`` if given, else centred on the sensor."""
    if roi < 1 or roi > height or roi > width:
        raise EventGemError(f"LENS frame size {roi} does not fit the {height}x{width} sensor")
    x0, y0 = ((width - roi) // 2, (height - roi) // 2) if origin is None else (int(origin[0]), int(origin[1]))
    if x0 < 0 or y0 < 0 or x0 + roi > width or y0 + roi > height:
        raise EventGemError(f"LENS region {roi}x{roi} at origin ({x0}, {y0}) leaves the {height}x{width} sensor")
    return x0, y0


@functools.partial(jax.jit, static_argnames=("roi", "origin", "authors_shift"))
def lens_frame(counts: jax.Array, *, roi: int = DEFAULT_ROI, origin: tuple[int, int] | None = None,
               authors_shift: bool = True) -> jax.Array:
    """LENS frames from per-window event counts.

    Args:
      counts: (..., H, W) event counts per pixel (both polarities), integer-valued.
      roi: side of the square region (the authors' ``roi_dim``).
      origin: (x0, y0) of the region; default: centred.
      authors_shift: place the event at (x, y) in pixel (y - 1, x - 1) modulo roi, as the
        authors' ``frame[event.y-1, event.x-1] += 1`` does; False keeps (y, x).

    Returns:
      (..., roi, roi) uint8, counts modulo 256 (numpy's ``astype(np.uint8)``).
    """
    h, w = counts.shape[-2:]
    x0, y0 = roi_origin(h, w, roi, origin)
    crop = counts[..., y0:y0 + roi, x0:x0 + roi].astype(jnp.int32)
    if authors_shift:
        crop = jnp.roll(crop, (-1, -1), axis=(-2, -1))
    return (crop & 0xFF).astype(jnp.uint8)


def frames_as_uint8(frames, *, what: str = "frames") -> np.ndarray:
    """Ready frames (a frames dataset's PNGs, read as float32) as the uint8 images LENS reads.

    LENS's ``read_image`` gives 8-bit grayscale; anything else (values outside 0..255 or not
    integers, i.e. not an 8-bit image) is refused rather than rounded.
    """
    f = np.asarray(frames)
    if f.ndim != 3 or len(f) == 0:
        raise EventGemError(f"{what}: LENS needs a stack of grayscale frames (n, H, W), got shape {f.shape}")
    if f.dtype != np.uint8:
        if not (np.isfinite(f).all() and (f == np.round(f)).all() and f.min() >= 0 and f.max() <= 255):
            raise EventGemError(f"{what}: LENS reads 8-bit grayscale images; these frames hold values outside "
                                f"the integers 0..255 (RGB or 16-bit PNGs?)")
        f = f.astype(np.uint8)
    if f.shape[1] != f.shape[2]:
        raise EventGemError(f"{what}: LENS needs square frames (the authors' roi_dim x roi_dim), got "
                            f"{f.shape[1]}x{f.shape[2]}")
    return f


def frames_from_counts(batches, *, roi: int = DEFAULT_ROI, origin: tuple[int, int] | None = None,
                       authors_shift: bool = True) -> np.ndarray:
    """(n, roi, roi) uint8 LENS frames of an iterable of (b, H, W) count batches (window order)."""
    out = [np.asarray(lens_frame(jnp.asarray(b), roi=roi, origin=origin, authors_shift=authors_shift))
           for b in batches]
    if not out:
        raise EventGemError("the traverse has no windows: no LENS frames to build")
    return np.concatenate(out)


def eventlab_frames(batches) -> np.ndarray:
    """(n, H, W) uint8 full-sensor LENS frames of (b, H, W) count batches as Event-LAB writes
    them: ``np.clip(counts, 0, 255).astype(np.uint8)``."""
    out = [np.clip(np.asarray(b), 0, 255).astype(np.uint8) for b in batches]
    if not out:
        raise EventGemError("the traverse has no windows: no LENS frames to build")
    return np.concatenate(out)


def parse_origin(text) -> tuple[int, int] | None:
    """``"X,Y"`` -> ``(x0, y0)``, non-negative; None stays None."""
    if text is None:
        return None
    try:
        x, y = (int(v) for v in str(text).split(","))
    except ValueError:
        raise EventGemError(f"--lens-origin must look like X,Y (e.g. 23,0), got {text!r}") from None
    if x < 0 or y < 0:
        raise EventGemError(f"--lens-origin must be non-negative, got {text!r}")
    return x, y
