"""E2VID's event voxel grid (Rebecq et al.), as a pure jit function of padded windows.

Conventions follow rpg_e2vid @ d0a7c00 (``utils/inference_utils.py``,
``events_to_voxel_grid_pytorch`` and ``EventPreprocessor``):

* time is normalised per window with the window's own first and last event,
  ``tn = (B - 1) (t - t_first) / (t_last - t_first)`` (a zero span counts as 1);
* polarity 0 becomes -1; bin ``floor(tn)`` gets ``p (1 - frac)`` and bin ``floor(tn) + 1``
  gets ``p frac`` when it is < B (bilinear in normalised time);
* hot pixels are zeroed after the scatter (their events still set ``t_first`` / ``t_last``,
  as in the reference, where the reader sees every event);
* :func:`normalize` maps the non-zero entries of the whole grid to mean 0 / std 1 and leaves
  zeros exactly 0.

Output is NHWC, (H, W, B) float32. The time split (``bin``, ``frac``) is computed in the jit
function from int32 microseconds with exact integer arithmetic; the Event-LAB compat path
instead computes it on the host in float64 from the text file's seconds
(:func:`split_seconds`) and passes it to :func:`scatter_bins`, so both paths share one scatter.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from eventgem_jax.errors import EventGemError
from eventgem_jax.events import Events
from eventgem_jax.frames.representations import exact_div
from eventgem_jax.frames.windows import PaddedEvents

NUM_BINS = 5
# Per-window integer time split: (B - 1) * dt must fit int32.
_IN_BOUNDS = jax.lax.GatherScatterMode.PROMISE_IN_BOUNDS


def max_window_us(num_bins: int = NUM_BINS) -> int:
    """The longest window (first to last event) the int32 time split handles exactly."""
    return (2**31 - 1) // max(num_bins - 1, 1)


def scatter_bins(x, y, tbin, frac, p, valid, *, height: int, width: int, num_bins: int = NUM_BINS,
                 hot_mask=None):
    """Bilinear scatter of one window into a (H, W, B) voxel grid.

    Args:
        x, y: (N,) int pixel coordinates (inside the sensor where ``valid``).
        tbin: (N,) int32 ``floor(tn)``; frac: (N,) float32 ``tn - floor(tn)``.
        p: (N,) polarity {0, 1}; valid: (N,) bool, False on padding.
        hot_mask: optional (H, W) bool, True on pixels to zero.

    Returns:
        (H, W, num_bins) float32, before normalisation.
    """
    pol = jnp.where(p > 0, 1.0, -1.0).astype(jnp.float32)
    frac = frac.astype(jnp.float32)
    size = height * width * num_bins
    base = (y.astype(jnp.int32) * width + x.astype(jnp.int32)) * num_bins
    tbin = tbin.astype(jnp.int32)
    left_ok = valid & (tbin >= 0) & (tbin < num_bins)
    right_ok = valid & (tbin >= 0) & (tbin + 1 < num_bins)
    ids = jnp.concatenate([jnp.where(left_ok, base + tbin, size), jnp.where(right_ok, base + tbin + 1, size)])
    vals = jnp.concatenate([pol * (1.0 - frac), pol * frac])
    grid = jax.ops.segment_sum(vals, ids, num_segments=size + 1, mode=_IN_BOUNDS)[:size]
    grid = grid.reshape(height, width, num_bins)
    if hot_mask is not None:
        grid = jnp.where(hot_mask[..., None], 0.0, grid)
    return grid


def split_time_us(t, valid, *, num_bins: int = NUM_BINS):
    """(bin, frac) of int32 microsecond times, normalised by the window's first and last event.

    Exact: ``q, r = divmod((B - 1) (t - t_first), span)`` in int32, ``frac = r / span`` in
    float32 (correctly rounded), so the split never flips at a bin edge.
    """
    t = t.astype(jnp.int32)
    big = jnp.iinfo(jnp.int32).max
    t_first = jnp.min(jnp.where(valid, t, big))
    t_last = jnp.max(jnp.where(valid, t, -1))
    span = jnp.maximum(t_last - t_first, 1)  # a zero span counts as 1, as in the reference
    num = (num_bins - 1) * jnp.where(valid, t - t_first, 0)
    q, r = jnp.divmod(num, span)
    frac = exact_div(r.astype(jnp.float32), span.astype(jnp.float32))
    return q, frac


def normalize(grid):
    """EventPreprocessor: mean / std of the non-zero entries (over the whole grid) to 0 / 1.

    ``m (x - mu) / sigma`` with ``sigma = sqrt(sum x^2 / n - mu^2)``; zeros stay 0; an
    all-zero grid is returned unchanged (the reference skips it too).
    """
    m = grid != 0
    n = jnp.sum(m).astype(jnp.float32)
    safe_n = jnp.maximum(n, 1.0)
    mean = jnp.sum(grid) / safe_n
    std = jnp.sqrt(jnp.sum(grid * grid) / safe_n - mean * mean)
    out = exact_div(m.astype(jnp.float32) * (grid - mean), jnp.where(n > 0, std, 1.0))
    return jnp.where(n > 0, out, grid)


def voxel_grid(ev: PaddedEvents, *, height: int, width: int, num_bins: int = NUM_BINS, hot_mask=None,
               normalized: bool = True):
    """One window's voxel grid (H, W, B) from :class:`PaddedEvents` (1-D arrays)."""
    tbin, frac = split_time_us(ev.t, ev.valid, num_bins=num_bins)
    g = scatter_bins(ev.x, ev.y, tbin, frac, ev.p, ev.valid, height=height, width=width, num_bins=num_bins,
                     hot_mask=hot_mask)
    return normalize(g) if normalized else g


@functools.partial(jax.jit, static_argnames=("height", "width", "num_bins", "normalized"))
def voxel_grids(ev: PaddedEvents, hot_mask=None, *, height: int, width: int, num_bins: int = NUM_BINS,
                normalized: bool = True):
    """:func:`voxel_grid` vmapped over windows: (n, capacity) padded events -> (n, H, W, B)."""
    fn = functools.partial(voxel_grid, height=height, width=width, num_bins=num_bins, hot_mask=hot_mask,
                           normalized=normalized)
    return jax.vmap(fn)(ev)


@functools.partial(jax.jit, static_argnames=("height", "width", "num_bins", "normalized"))
def voxel_grids_from_bins(x, y, tbin, frac, p, valid, hot_mask=None, *, height: int, width: int,
                          num_bins: int = NUM_BINS, normalized: bool = True):
    """:func:`scatter_bins` (+ :func:`normalize`) vmapped over (n, capacity) windows."""

    def one(x, y, b, f, p, v):
        g = scatter_bins(x, y, b, f, p, v, height=height, width=width, num_bins=num_bins, hot_mask=hot_mask)
        return normalize(g) if normalized else g

    return jax.vmap(one)(x, y, tbin, frac, p, valid)


def split_seconds(t_s: np.ndarray, *, num_bins: int = NUM_BINS) -> tuple[np.ndarray, np.ndarray]:
    """Host float64 time split of one window, exactly as the reference computes it.

    ``t_s``: the window's event times in seconds (float64, as parsed from the text file).
    Returns (bin int32, frac float32): ``floor(tn)`` and ``float32(tn - floor(tn))``.
    """
    t_s = np.asarray(t_s, np.float64)
    if t_s.size == 0:
        raise EventGemError("an empty window has no voxel grid (E2VID needs at least one event a window)")
    dt = t_s[-1] - t_s[0]
    if dt == 0:
        dt = 1.0
    tn = (num_bins - 1) * (t_s - t_s[0]) / dt
    tb = np.floor(tn)
    return tb.astype(np.int32), (tn - tb).astype(np.float32)


def hot_pixel_mask(hot_pixels, height: int, width: int) -> np.ndarray:
    """(H, W) bool mask of (x, y) hot pixels; a pixel outside the sensor is an error."""
    mask = np.zeros((height, width), bool)
    if hot_pixels is None:
        return mask
    hp = np.asarray(hot_pixels, np.int64).reshape(-1, 2)
    bad = (hp[:, 0] < 0) | (hp[:, 0] >= width) | (hp[:, 1] < 0) | (hp[:, 1] >= height)
    if bad.any():
        raise EventGemError(f"hot pixel {tuple(hp[bad][0])} (x, y) lies outside the {width}x{height} sensor")
    mask[hp[:, 1], hp[:, 0]] = True
    return mask


# --------------------------------------------------------------------------- Event-LAB's reader


def txt_seconds(t_us: np.ndarray, t0_us: int) -> np.ndarray:
    """The times Event-LAB writes to E2VID's text file, as E2VID parses them back (float64 s).

    ``f"{t * 1e-6 - t0 * 1e-6:.9f}"`` then ``float()``: the subtraction happens after scaling
    to seconds, so epoch-sized ticks lose bits (0.24 us steps at 1.6e9 s). The decimal
    rounding is ``rint(a * 1e9)`` except where ``a * 1e9`` lies within float64 rounding of a
    half, which are formatted exactly.
    """
    a = np.asarray(t_us, np.int64) * 1e-6 - np.float64(t0_us) * 1e-6
    p = a * 1e9
    k = np.rint(p)
    amb = np.abs(np.abs(p - k) - 0.5) <= 4 * np.spacing(np.abs(p) + 1.0)
    out = k / 1e9
    if amb.any():
        out[amb] = np.array([float(f"{v:.9f}") for v in a[amb].tolist()])
    return out


def eventlab_windows(chunks, *, window_ms: float):
    """rpg_e2vid ``FixedDurationEventReader`` over Event-LAB's exported times.

    A window opens at its first event with ``last`` the previous window's closing time (the
    first event's at the start); events are appended until the first with ``t > last + T``,
    which closes the window, belongs to it, and becomes the next ``last``. So edges drift by
    the inter-event gap, and the trailing partial window is dropped.

    Yields:
        (events, t_s): the window's :class:`~eventgem_jax.events.Events` and their float64
        text-file seconds (for :func:`split_seconds`).
    """
    if not window_ms > 0:
        raise EventGemError(f"window length must be positive, got {window_ms} ms")
    dur = float(window_ms) / 1000.0
    t0, last, buf, buf_t, hw = None, None, None, None, None
    for ev in chunks:
        if hw is None:
            hw = (ev.height, ev.width)
        if not len(ev):
            continue
        if t0 is None:
            t0 = int(ev.t[0])
        ts = txt_seconds(ev.t, t0)
        if buf is None:
            buf, buf_t = ev, ts
        else:
            buf, buf_t = Events.concatenate([buf, ev], *hw), np.concatenate([buf_t, ts])
        while len(buf):
            if last is None:
                last = buf_t[0]
            j = int(np.searchsorted(buf_t, last + dur, side="right"))
            if j >= len(buf):
                break
            yield buf[: j + 1], buf_t[: j + 1]
            last = buf_t[j]
            buf, buf_t = buf[j + 1:], buf_t[j + 1:]
