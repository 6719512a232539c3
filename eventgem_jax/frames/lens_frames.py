"""LENS input frames from event windows, as the LENS repository's tools build them.

``lens/collect_data.py`` and ``lens/tools/manual_eventframe_generator.py`` turn the events of one
time bin into an 8-bit image of the sensor's region of interest: both polarities counted per
pixel with ``frame[y - 1, x - 1] += 1`` (so row and column 0 wrap to the last ones) and stored
with ``astype(np.uint8)`` (counts wrap modulo 256). The Speck set-up crops an 80 x 80 region
(``dvs_layer.origin`` (23, 0)); on other sensors the region defaults to the centre.

Input here: per-pixel event counts of each window (..., H, W) (both polarities summed, as
:mod:`eventgem_jax.representations`' histogram gives them); output (..., roi, roi) uint8.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from eventgem_jax.errors import EventGemError

__all__ = ["lens_frame", "roi_origin"]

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
