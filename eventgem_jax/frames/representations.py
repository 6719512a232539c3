"""Event representations EventGeM feeds its three networks, as pure jit-able functions.

Each function is written for one window of :class:`~eventgem_jax.frames.windows.PaddedEvents`
(1-D arrays of a static capacity with a validity mask, t in int32 us since the window
start) and returns NHWC float32; ``jax.vmap`` maps it over windows. Scatters are
``jax.ops.segment_sum`` / ``segment_max`` with a static segment count plus one overflow
bin that collects padding and out-of-range events, so nothing depends on data shapes.

The conventions are EventGeM 0.1.0's (see ``shared/docs/reference-facts.md``):

* :func:`histogram` - Event-LAB polarity counts, (H, W, 2), [pos, neg] by default.
* :func:`ecdpt_input` - torch-exact bilinear resize to 224x224, 98th-percentile robust max
  (torch ``kthvalue``), clamp, divide, map to [-1, 1].
* :func:`mcts` - multi-channel time surfaces, presets ``eventgem`` (EventGeM 0.1.0) and
  ``superevent`` (SuperEvent's training convention, with its carried timestamp state).
* :func:`tencode` - last event per pixel (ties: last in stream order), R = pos,
  G = 1 - normalised time, B = neg; ``compat="eventgem-0.1.0"`` reproduces 0.1.0's
  float32-epoch-timestamp defect.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from eventgem_jax.errors import EventGemError
from eventgem_jax.frames.resize import resize_bilinear

_INT_MIN = np.iinfo(np.int32).min
# Every segment id is clamped into [0, num_segments) by construction (the last segment is
# the overflow bin), so XLA may skip its per-element bounds handling.
_IN_BOUNDS = jax.lax.GatherScatterMode.PROMISE_IN_BOUNDS


def exact_div(a, b):
    """``a / b`` correctly rounded, as torch and numpy divide.

    XLA rewrites a division by a broadcast operand into a multiplication by its reciprocal
    (off by one ulp in ~3 % of float32 elements), which the 1 ms time-surface channels
    amplify 1000-fold. Here the divisor is materialised at the dividend's full shape, made
    to depend on the dividend's values (so ``vmap`` batches it instead of broadcasting it
    afterwards), and both pass an optimization barrier: a true division remains.
    """
    a = jnp.asarray(a)
    shape = jnp.broadcast_shapes(a.shape, jnp.shape(b))
    a = jnp.broadcast_to(a, shape)
    b = jnp.broadcast_to(jnp.asarray(b, a.dtype), shape)
    # A select on a's values: XLA cannot fold it, and vmap must batch it (a zeros_like
    # would not do: it carries no data dependence). NaN dividends give NaN either way.
    b = jnp.where(a <= jnp.inf, b, jnp.nan)
    a, b = jax.lax.optimization_barrier((a, b))
    return a / b


# --------------------------------------------------------------------------- histogram

POLARITY_ORDERS = ("pos_neg", "neg_pos")


def _as_int32(*arrays):
    """Padded windows travel compact (int16 x/y, uint8 p: fewer bytes to the device);
    index arithmetic is done in int32."""
    return tuple(jnp.asarray(a).astype(jnp.int32) for a in arrays)


def histogram(x, y, p, valid, *, height: int, width: int, order: str = "pos_neg") -> jax.Array:
    """Per-pixel event counts (..., H, W, 2) float32.

    ``order="pos_neg"`` is the offline Event-LAB order (channel 0 = positive) that the
    paper's pipeline uses; ``"neg_pos"`` is EventGeM's stream-mode order.

    Leading (window) axes are handled natively: all windows go through one flat scatter
    with per-window segment offsets, which XLA:CPU runs faster than ``vmap``'s batched
    scatter (``vmap`` still works: it is the same function of one window; figures in
    ``experiments/results/design_measurements.md``).
    """
    if order not in POLARITY_ORDERS:
        raise EventGemError(f"unknown polarity order {order!r}; expected one of {POLARITY_ORDERS}")
    x, y, p = _as_int32(x, y, p)
    lead = x.shape[:-1]
    n_win = int(np.prod(lead, dtype=np.int64))
    n = height * width * 2
    if n_win * n >= 2**31:
        raise EventGemError(f"{n_win} windows of {height}x{width} exceed int32 segment ids; use smaller batches")
    neg_channel = 1 if order == "pos_neg" else 0
    ch = jnp.where(p > 0, 1 - neg_channel, neg_channel)
    inside = valid & (x >= 0) & (x < width) & (y >= 0) & (y < height)
    offset = (jnp.arange(n_win, dtype=jnp.int32) * n).reshape(lead + (1,))
    seg = jnp.where(inside, offset + (y * width + x) * 2 + ch, n_win * n)  # past the end: dropped
    counts = jnp.zeros(n_win * n, jnp.float32).at[seg.reshape(-1)].add(1.0, mode="drop")
    return counts.reshape(lead + (height, width, 2))


# --------------------------------------------------------------------------- ECDPT input

ECDPT_SIZE = (224, 224)
ECDPT_PERCENTILE = 0.98


def robust_max(x: jax.Array, *, q: float = ECDPT_PERCENTILE) -> jax.Array:
    """torch ``kthvalue(x.view(-1), int(q * x.size)).values``, replaced by 1 if < 1e-6.

    The k-th smallest (1-based) is the (n - k + 1)-th largest, which ``lax.top_k`` finds
    without a full sort.
    """
    flat = x.reshape(-1)
    k = int(q * flat.shape[0])
    if not 1 <= k <= flat.shape[0]:
        raise EventGemError(f"percentile {q} selects no element of {flat.shape[0]}")
    v = jax.lax.top_k(flat, flat.shape[0] - k + 1)[0][-1]
    return jnp.where(v < 1e-6, jnp.float32(1.0), v)


def ecdpt_input(hist: jax.Array, *, size: tuple[int, int] = ECDPT_SIZE) -> jax.Array:
    """The ECDPT network input (224, 224, 2) in [-1, 1] from a histogram (H, W, 2)."""
    if hist.ndim != 3 or hist.shape[-1] != 2:
        raise EventGemError(f"ecdpt_input expects a histogram (H, W, 2), got shape {hist.shape}")
    r = resize_bilinear(hist.astype(jnp.float32), size)
    m = robust_max(r)
    return exact_div(jnp.minimum(r, m), m) * 2.0 - 1.0


# --------------------------------------------------------------------------- sensor rows

SENSOR_ROWS = "sensor"
DAVIS346_ROWS = 260  # DAVIS346: 346x260 (Brisbane-Event-VPR, Fast-and-Slow)
DAVIS346_KEPT_ROWS = 240


def kept_rows(height: int, max_rows: int | str | None) -> int:
    """The rows an MCTS / Tencode keeps of a ``height``-row sensor (rows y >= the result drop).

    ``None``: all; an int: ``min(height, max_rows)``; ``"sensor"``: EventGeM's rule, which is
    per sensor: 240 of a DAVIS346's 260 rows (``H, W = 240, 346`` for Brisbane-Event-VPR and
    Fast-and-Slow), every row elsewhere (NSAVP's DVXplorer at the full 480x640:
    ``generate_mcts.py`` and ``feature_extraction.py`` of EventGeM 0.1.0).
    """
    if max_rows is None:
        return height
    if max_rows == SENSOR_ROWS:
        return DAVIS346_KEPT_ROWS if height == DAVIS346_ROWS else height
    return min(height, int(max_rows))


def _check_max_rows(max_rows) -> None:
    if isinstance(max_rows, str):
        if max_rows != SENSOR_ROWS:
            raise EventGemError(f"max_rows must be a row count, None or {SENSOR_ROWS!r}, got {max_rows!r}")
    elif max_rows is not None and max_rows <= 0:
        raise EventGemError(f"max_rows must be positive, got {max_rows}")


# --------------------------------------------------------------------------- MCTS


@dataclasses.dataclass(frozen=True, kw_only=True)
class MCTSConfig:
    """Multi-channel time surface settings (hashable: a static jit argument).

    decay: "exp" (EventGeM: exp(-age/tau) if age <= tau, else 0) or "linear" (SuperEvent:
      max(0, 1 - age/tau)).
    taus_ms: the time constants, one channel per tau and polarity.
    t_ref: "window_end" (EventGeM) or "latest" (SuperEvent: the latest stamp held).
    order: "pos_neg" (EventGeM: [pos x taus, neg x taus]) or "neg_pos" (SuperEvent).
    max_rows: rows y >= max_rows are dropped; None keeps the sensor's height; ``"sensor"``
      (the eventgem default) follows EventGeM's per-sensor rule (:func:`kept_rows`: 240 of a
      DAVIS346's 260 rows, every row of NSAVP's 480x640).
    crop_multiple: centre-crop H and W down to multiples of this (EventGeM: 40, what
      SuperEvent's backbone needs; ceil(excess/2) comes off the top/left); None: no crop.
    """

    decay: str = "exp"
    taus_ms: tuple[float, ...] = (10.0, 20.0, 30.0, 40.0, 50.0)
    t_ref: str = "window_end"
    order: str = "pos_neg"
    max_rows: int | str | None = "sensor"
    crop_multiple: int | None = 40

    def __post_init__(self):
        if self.decay not in ("exp", "linear"):
            raise EventGemError(f"MCTS decay must be 'exp' or 'linear', got {self.decay!r}")
        if self.t_ref not in ("window_end", "latest"):
            raise EventGemError(f"MCTS t_ref must be 'window_end' or 'latest', got {self.t_ref!r}")
        if self.order not in POLARITY_ORDERS:
            raise EventGemError(f"MCTS order must be one of {POLARITY_ORDERS}, got {self.order!r}")
        if not self.taus_ms or any(not (t > 0) for t in self.taus_ms):
            raise EventGemError(f"MCTS taus must be positive, got {self.taus_ms}")
        _check_max_rows(self.max_rows)
        if self.crop_multiple is not None and self.crop_multiple <= 0:
            raise EventGemError(f"crop_multiple must be positive, got {self.crop_multiple}")

    @property
    def channels(self) -> int:
        return 2 * len(self.taus_ms)


MCTS_PRESETS = {
    "eventgem": MCTSConfig(),
    "superevent": MCTSConfig(decay="linear", taus_ms=(1.0, 3.0, 10.0, 30.0, 100.0), t_ref="latest",
                             order="neg_pos", max_rows=None, crop_multiple=None),
}


def mcts_preset(name: str, **overrides) -> MCTSConfig:
    if name not in MCTS_PRESETS:
        raise EventGemError(f"unknown MCTS preset {name!r}; expected one of {', '.join(MCTS_PRESETS)}")
    return dataclasses.replace(MCTS_PRESETS[name], **overrides)


def mcts_rows(height: int, cfg: MCTSConfig) -> int:
    return kept_rows(height, cfg.max_rows)


def crop_offsets(h: int, w: int, multiple: int | None) -> tuple[int, int, int, int]:
    """(top, left, bottom, right) removed to bring (h, w) down to multiples of ``multiple``,
    ceil(excess / 2) off the top/left as EventGeM's ``EventGeMMCTS`` does."""
    if multiple is None:
        return (0, 0, 0, 0)
    eh, ew = h % multiple, w % multiple
    if h - eh <= 0 or w - ew <= 0:
        raise EventGemError(f"a {h}x{w} frame is smaller than one {multiple}x{multiple} crop unit")
    return (math.ceil(eh / 2), math.ceil(ew / 2), eh // 2, ew // 2)


def mcts_output_hw(height: int, width: int, cfg: MCTSConfig) -> tuple[int, int]:
    h = mcts_rows(height, cfg)
    t, l, b, r = crop_offsets(h, width, cfg.crop_multiple)
    return (h - t - b, width - l - r)


def _per_pixel_latest(x, y, t, p, valid, height, width, order):
    """Latest int32 t per (pixel, polarity) as (H, W, 2) in ``order``; never fired -> INT_MIN."""
    x, y, t, p = _as_int32(x, y, t, p)
    neg_channel = 1 if order == "pos_neg" else 0
    ch = jnp.where(p > 0, 1 - neg_channel, neg_channel)
    inside = valid & (x >= 0) & (x < width) & (y >= 0) & (y < height)
    n = height * width * 2
    seg = jnp.where(inside, (y * width + x) * 2 + ch, n)
    latest = jax.ops.segment_max(jnp.where(inside, t, _INT_MIN), seg, num_segments=n + 1, mode=_IN_BOUNDS)
    return latest[:n].reshape(height, width, 2)


def _crop(frame, cfg):
    h, w = frame.shape[0], frame.shape[1]
    t, l, b, r = crop_offsets(h, w, cfg.crop_multiple)
    return frame[t:h - b, l:w - r]


def mcts(x, y, t, p, valid, *, t_end, height: int, width: int, cfg: MCTSConfig = MCTS_PRESETS["eventgem"],
         stamps=None, t_origin_us=0.0) -> jax.Array:
    """The multi-channel time surface of one window, (H', W', 2 * len(taus)) float32.

    Args:
      x, y, t, p, valid: one padded window (t: int32 us since the window start).
      t_end: the window length in us (the exclusive end tick, relative to the start).
      height, width: the sensor size; rows >= cfg.max_rows are dropped, then the centre
        crop applies.
      cfg: the convention; see :data:`MCTS_PRESETS`.
      stamps, t_origin_us: ``superevent`` only: the carried per-pixel timestamp state
        (see :func:`superevent_stamps`) and the window start in microseconds since the
        recording's first event. With ``stamps=None`` a fresh state (all zeros = the
        recording start) is used, as SuperEvent's TsGenerator starts.

    EventGeM (``eventgem``): t_ref = window end; the age of a pixel's latest event is
    computed in float32 seconds as the reference does (from nanoseconds), and the value is
    exp(-age/tau) if age <= tau, else 0; only the window's own events count.
    """
    rows = mcts_rows(height, cfg)
    if cfg.t_ref == "window_end":
        latest = _per_pixel_latest(x, y, t, p, valid, rows, width, cfg.order)
        fired = latest != _INT_MIN
        # torch: t_rel = float32(t_ns - t_ref_ns) * 1e-9; age = -t_rel (all float32).
        age_ns = (jnp.asarray(t_end, jnp.int32) - jnp.where(fired, latest, 0)).astype(jnp.float32) * np.float32(1000.0)
        age = age_ns * np.float32(1e-9)  # a product, as in torch: no division here
        taus = (np.asarray(cfg.taus_ms, np.float32) * np.float32(1e-3)).astype(np.float32)
        a = age[..., None]
        if cfg.decay == "exp":
            val = jnp.where(fired[..., None] & (a <= taus), jnp.exp(exact_div(-a, taus)), 0.0)
        else:
            val = jnp.where(fired[..., None], jnp.maximum(0.0, 1.0 - exact_div(a, taus)), 0.0)
    else:
        if stamps is None:
            stamps = jnp.zeros((rows, width, 2), jnp.float32)
        return superevent_mcts(stamps, x, y, t, p, valid, t_origin_us=t_origin_us, cfg=cfg)[0]
    val = val.astype(jnp.float32)  # (H, W, 2, T): channel = polarity-major
    frame = val.reshape(val.shape[0], val.shape[1], -1)
    return _crop(frame, cfg)


def superevent_mcts(stamps, x, y, t, p, valid, *, t_origin_us, cfg: MCTSConfig):
    """One window of SuperEvent's TsGenerator: ``update`` with the window's events, then
    ``get_ts``. Returns (frame (H', W', 2T), new stamps); pass the stamps back in for the
    next window to carry history, or zeros for a fresh generator."""
    stamps = superevent_stamps(stamps, x, y, t, p, valid, t_origin_us=t_origin_us, cfg=cfg)
    val = surface_from_stamps(stamps, cfg=cfg).astype(jnp.float32)
    return _crop(val.reshape(val.shape[0], val.shape[1], -1), cfg), stamps


def superevent_stamps(stamps, x, y, t, p, valid, *, t_origin_us, cfg: MCTSConfig):
    """SuperEvent ``TsGenerator.update``: per (pixel, polarity), the latest event time in
    float32 seconds since the recording's first event. State in, state out."""
    height, width = stamps.shape[0], stamps.shape[1]
    latest = _per_pixel_latest(x, y, t, p, valid, height, width, cfg.order)
    fired = latest != _INT_MIN
    # float32 seconds since the recording start, as TsGenerator stores them. Summing in
    # float32 microseconds and dividing once is exact while the sum stays below 2**24 us
    # (16.7 s) and within one float32 ulp of seconds after that.
    t_us = jnp.asarray(t_origin_us, jnp.float32) + jnp.where(fired, latest, 0).astype(jnp.float32)
    t_s = exact_div(t_us, np.float32(1e6))
    return jnp.where(fired, t_s, stamps)


def surface_from_stamps(stamps, *, cfg: MCTSConfig):
    """SuperEvent ``get_ts``: clamp(stamps - max(stamps) + tau, 0) / tau, (H, W, 2, T)."""
    taus = (np.asarray(cfg.taus_ms, np.float64) * 1e-3).astype(np.float32)
    t_max = jnp.max(stamps)
    s = stamps[..., None]
    if cfg.decay == "linear":
        return exact_div(jnp.maximum(s - t_max + taus, 0.0), taus)
    age = t_max - s
    return jnp.where(age <= taus, jnp.exp(exact_div(-age, taus)), 0.0)


# --------------------------------------------------------------------------- Tencode

# The Tencode settings of the command line (``--tencode``) and the compat mode of each.
TENCODE_MODES = {"eventgem-0.1.0": "eventgem-0.1.0", "paper": None}


def tencode_compat(mode: str) -> str | None:
    """The representation's compat mode of a ``--tencode`` setting: ``eventgem-0.1.0``
    (EventGeM 0.1.0's float32 epoch-ns defect, the default) or ``paper`` (the paper's
    equation, None)."""
    if mode not in TENCODE_MODES:
        raise EventGemError(f"--tencode must be one of {', '.join(TENCODE_MODES)}, got {mode!r}")
    return TENCODE_MODES[mode]


def tencode(x, y, t, p, valid, *, height: int, width: int, max_rows: int | str | None = SENSOR_ROWS,
            t_norm=None, time_ordered: bool = False) -> jax.Array:
    """Tencode (H', W', 3) float32 in [0, 1]: R = positive, G = 1 - normalised time of the
    pixel's last event, B = negative; background 0.

    The last event per pixel is the one with the latest timestamp; among equal timestamps
    the last in stream order wins (EventGeM's torch branch). Time is normalised by the
    min/max over the window's kept events; if they are equal, G = 1.

    Args:
      t: int32 us since the window start (decides the last event).
      max_rows: rows y >= max_rows are dropped; ``"sensor"`` (default): EventGeM's per-sensor
        rule (:func:`kept_rows`: 240 on a DAVIS346, all 480 rows on NSAVP).
      t_norm: optional float32 per-event times used for the normalisation instead of
        ``t``. ``compat="eventgem-0.1.0"`` passes float32(absolute epoch ns), which needs
        64-bit integers to form and so is computed on the host: see
        :func:`tencode_compat_times`.
      time_ordered: promise that valid events are in non-decreasing time order (what
        :mod:`eventgem_jax.frames.windows` guarantees); then one scatter finds the winners.
    """
    _check_max_rows(max_rows)
    rows = kept_rows(height, max_rows)
    x, y, t, p = _as_int32(x, y, t, p)
    inside = valid & (x >= 0) & (x < width) & (y >= 0) & (y < rows)
    n = rows * width
    seg = jnp.where(inside, y * width + x, n)
    idx = jnp.arange(x.shape[0], dtype=jnp.int32)
    if time_ordered:
        # In a time-ordered stream the last event in stream order has the latest stamp.
        winner = jax.ops.segment_max(jnp.where(inside, idx, -1), seg, num_segments=n + 1, mode=_IN_BOUNDS)[:n]
    else:
        t_last = jax.ops.segment_max(jnp.where(inside, t, _INT_MIN), seg, num_segments=n + 1, mode=_IN_BOUNDS)
        is_last = inside & (t == t_last[seg])
        winner = jax.ops.segment_max(jnp.where(is_last, idx, -1), seg, num_segments=n + 1, mode=_IN_BOUNDS)[:n]
    fired = winner >= 0
    w = jnp.maximum(winner, 0)
    tf = t.astype(jnp.float32) if t_norm is None else t_norm.astype(jnp.float32)
    big = jnp.float32(np.inf)
    t_min = jnp.min(jnp.where(inside, tf, big))
    t_max = jnp.max(jnp.where(inside, tf, -big))
    denom = t_max - t_min
    g = jnp.where(denom > 0, 1.0 - exact_div(tf[w] - t_min, jnp.where(denom > 0, denom, 1.0)), 1.0)
    pos = p[w] > 0
    r = jnp.where(fired & pos, 1.0, 0.0)
    b = jnp.where(fired & ~pos, 1.0, 0.0)
    g = jnp.where(fired, g, 0.0)
    return jnp.stack([r, g, b], axis=-1).astype(jnp.float32).reshape(rows, width, 3)


def tencode_compat_times(t_abs_us: np.ndarray) -> np.ndarray:
    """float32 of absolute epoch nanoseconds, as EventGeM 0.1.0 casts them (host side)."""
    return (np.asarray(t_abs_us, np.int64) * 1000).astype(np.float32)


def tencode_to_uint8(frame) -> jax.Array:
    """EventGeM's PNG: ``clip(x * 255, 0, 255).astype(uint8)`` (truncating), on the device."""
    return jnp.clip(jnp.asarray(frame, jnp.float32) * jnp.float32(255), 0, 255).astype(jnp.uint8)


def tencode_depth_input(frame) -> jax.Array:
    """What EventGeM-D's depth model receives: the truncated PNG reloaded as /255, on the
    device (the one implementation of the round trip: the offline pipeline and the exported
    query both call it; :func:`exact_div` keeps numpy's true division)."""
    return exact_div(tencode_to_uint8(frame).astype(jnp.float32), jnp.float32(255))
