"""Windowing a streamed recording, and packing windows for jit code.

Time windows follow Event-LAB: non-overlapping, half-open ``[start + i*dt, start + (i+1)*dt)``
from ``start`` = the given offset or else the file's first event (taken before any
filtering); the trailing partial window is dropped, so a recording yields
``floor((t_last - start) / dt)`` windows. (Event-LAB's frame builder also loses the events at
exactly the first start tick through a swapped binary search; this project keeps them.)

A window is emitted as soon as an event at or after its end has been read, so only the
current window and one read chunk are ever held: a multi-GB file streams in bounded memory.

For jit code, windows become :class:`PaddedEvents`: fixed-capacity arrays with a validity
mask, timestamps as int32 microseconds since the window start. Capacities are bucketed
(2^k and 1.5 * 2^k from ``MIN_CAPACITY``) so one compiled function serves a whole traverse; a
window that needs more than ``max_capacity`` is an error, never truncated.
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Iterable, Iterator
from typing import NamedTuple

import numpy as np

from eventgem_jax.errors import EventGemError
from eventgem_jax.events.container import Events

MIN_CAPACITY = 1 << 14
DEFAULT_MAX_CAPACITY = 1 << 24


@dataclasses.dataclass
class FilterReport:
    """What the windowing removed, so nothing disappears silently."""

    events_read: int = 0
    out_of_sensor: int = 0
    hot_pixel: int = 0
    before_start: int = 0
    after_last_window: int = 0
    windows: int = 0
    max_window_events: int = 0
    start_us: int | None = None  # time windows: window 0's start, once known

    def summary(self) -> str:
        return (f"{self.windows} windows from {self.events_read:,} events; dropped: "
                f"{self.out_of_sensor:,} outside the sensor, {self.hot_pixel:,} on hot pixels, "
                f"{self.before_start:,} before the first window, "
                f"{self.after_last_window:,} in the trailing partial window")


@dataclasses.dataclass(frozen=True, eq=False)
class Window:
    index: int
    t_start_us: int
    t_end_us: int
    events: Events


def load_hot_pixels(path) -> np.ndarray:
    """Reads a Brisbane-Event-VPR hot-pixel list: one ``x, y`` (or ``x y``) pair per line,
    ``#`` lines and empty lines skipped. Returns an (n, 2) int array of (x, y)."""
    pairs = []
    try:
        with open(path, "r", encoding="utf-8") as f:
            for lineno, line in enumerate(f, 1):
                s = line.strip()
                if not s or s.startswith("#"):
                    continue
                parts = s.replace(",", " ").split()
                if len(parts) != 2:
                    raise EventGemError(f"{path}: line {lineno}: expected 'x, y', got {s!r}")
                try:
                    pairs.append((int(float(parts[0])), int(float(parts[1]))))
                except ValueError:
                    raise EventGemError(f"{path}: line {lineno}: non-numeric hot pixel {s!r}") from None
    except OSError as exc:
        raise EventGemError(f"{path}: cannot read hot-pixel list ({exc.strerror})") from None
    return np.asarray(pairs, dtype=np.int64).reshape(-1, 2)


class _Filter:
    """Drops out-of-sensor and hot-pixel events from chunks, counting both, and checks
    that timestamps never decrease (an unsorted stream is rejected, not reordered)."""

    def __init__(self, height, width, hot_pixels, report):
        self.h, self.w, self.report = height, width, report
        self.hot = None
        if hot_pixels is not None and len(hot_pixels):
            hp = np.asarray(hot_pixels, dtype=np.int64).reshape(-1, 2)
            inside = (hp[:, 0] >= 0) & (hp[:, 0] < width) & (hp[:, 1] >= 0) & (hp[:, 1] < height)
            self.hot = np.unique(hp[inside, 1] * width + hp[inside, 0])
        self.last_t = None
        self.seen = 0

    def __call__(self, ev: Events) -> Events:
        if len(ev):
            d = np.diff(ev.t)
            if self.last_t is not None and ev.t[0] < self.last_t:
                bad = self.seen
            elif (d < 0).any():
                bad = self.seen + 1 + int(np.argmax(d < 0))
            else:
                bad = None
            if bad is not None:
                raise EventGemError(
                    f"timestamps decrease at event {bad:,}: the stream must be time-ordered "
                    f"(sort the file by t first; eventgem never reorders a stream silently)")
            self.last_t = int(ev.t[-1])
        self.seen += len(ev)
        self.report.events_read += len(ev)
        inside = (ev.x >= 0) & (ev.x < self.w) & (ev.y >= 0) & (ev.y < self.h)
        keep = inside
        self.report.out_of_sensor += int(len(ev) - np.count_nonzero(inside))
        if self.hot is not None:
            lin = ev.y.astype(np.int64) * self.w + ev.x
            hot = np.isin(lin, self.hot) & inside
            self.report.hot_pixel += int(np.count_nonzero(hot))
            keep = inside & ~hot
        return ev if keep.all() else ev[keep]


def time_windows(
    chunks: Iterable[Events],
    *,
    window_us: int = 50_000,
    offset_us: int | None = None,
    max_windows: int | None = None,
    hot_pixels=None,
    report: FilterReport | None = None,
    first_window: int = 0,
) -> Iterator[Window]:
    """Non-overlapping time windows over a stream of event chunks (Event-LAB convention).

    Args:
      chunks: time-ordered :class:`Events` chunks, e.g. ``open_events(path).chunks()``.
      window_us: the window length dt in microseconds (> 0).
      offset_us: absolute start of window 0; default the first event's timestamp.
      max_windows: stop after this many windows.
      hot_pixels: (n, 2) (x, y) pixels whose events are removed (reported).
      report: a :class:`FilterReport` to fill in.
      first_window: the chunks start at window ``first_window``'s start time (a seeking
        reader's, ``offset_us`` given): windows are numbered from it, ``max_windows`` counts
        from it.
    """
    window_us = int(window_us)
    if window_us <= 0:
        raise EventGemError(f"window length must be positive, got {window_us} us")
    if max_windows is not None and max_windows <= 0:
        raise EventGemError(f"max_windows must be positive, got {max_windows}")
    if first_window and offset_us is None:
        raise EventGemError("first_window needs offset_us (the start of window 0)")
    report = report if report is not None else FilterReport()
    windows = _time_windows(chunks, window_us, offset_us, hot_pixels, report, int(first_window))
    return windows if max_windows is None else itertools.islice(windows, max_windows)


def _time_windows(chunks, window_us, start, hot_pixels, report, first=0):
    filt, hw, cur, buf = None, None, first, []
    report.start_us = start
    try:
        for raw in chunks:
            if filt is None:
                filt, hw = _Filter(raw.height, raw.width, hot_pixels, report), (raw.height, raw.width)
            if not len(raw):
                continue
            if start is None:
                start = report.start_us = int(raw.t[0])  # the first event, before any filtering (Event-LAB)
            ev = filt(raw)
            early = ev.t < start
            if early.any():
                report.before_start += int(np.count_nonzero(early))
                ev = ev[~early]
            while len(ev):  # place the kept events; a gap yields empty windows
                k = int(np.searchsorted(ev.t, start + (cur + 1) * window_us, side="left"))
                if k == len(ev):
                    buf.append(ev)
                    break
                buf.append(ev[:k])
                yield _emit(cur, start, window_us, buf, hw, report)
                cur, buf, ev = cur + 1, [], ev[k:]
            # Every event read (dropped ones too) proves time reached raw.t[-1]: the windows
            # that end by then are complete.
            while start + (cur + 1) * window_us <= int(raw.t[-1]):
                yield _emit(cur, start, window_us, buf, hw, report)
                cur, buf = cur + 1, []
    except Exception:
        # A reader that fails mid-stream (truncated file) leaves a partial window too.
        report.after_last_window += sum(len(b) for b in buf)
        raise
    report.after_last_window += sum(len(b) for b in buf)


def _emit(i, start, window_us, buf, hw, report) -> Window:
    ev = Events.concatenate([b for b in buf if len(b)], *hw)
    report.windows += 1
    report.max_window_events = max(report.max_window_events, len(ev))
    return Window(i, start + i * window_us, start + (i + 1) * window_us, ev)


def count_windows(
    chunks: Iterable[Events],
    *,
    events_per_window: int,
    max_windows: int | None = None,
    hot_pixels=None,
    report: FilterReport | None = None,
) -> Iterator[Window]:
    """Non-overlapping windows of a fixed number of (kept) events; the trailing partial
    window is dropped and counted. A window spans ``[t_first, t_last + 1)`` of its events."""
    if events_per_window <= 0:
        raise EventGemError(f"events_per_window must be positive, got {events_per_window}")
    report = report if report is not None else FilterReport()
    filt, buf, n, i = None, [], 0, 0
    for raw in chunks:
        if filt is None:
            filt = _Filter(raw.height, raw.width, hot_pixels, report)
            hw = (raw.height, raw.width)
        ev = filt(raw)
        while len(ev):
            take = min(events_per_window - n, len(ev))
            buf.append(ev[:take])
            n += take
            ev = ev[take:]
            if n == events_per_window:
                w = Events.concatenate(buf, *hw)
                report.windows += 1
                report.max_window_events = max(report.max_window_events, len(w))
                yield Window(i, int(w.t[0]), int(w.t[-1]) + 1, w)
                i, buf, n = i + 1, [], 0
                if max_windows is not None and i >= max_windows:
                    return
    report.after_last_window += n


# --------------------------------------------------------------------------- padding


class PaddedEvents(NamedTuple):
    """Fixed-capacity events for jit code; leading axes (windows) are allowed.

    x, y: int16 pixels; t: int32 microseconds since the window start; p: uint8 {0, 1};
    valid: bool, False on padding. Padding entries are zero and must be ignored via valid.
    The compact dtypes halve what travels to the device; the representations compute
    indices in int32.
    """

    x: np.ndarray
    y: np.ndarray
    t: np.ndarray
    p: np.ndarray
    valid: np.ndarray


def bucket_capacity(n: int, *, max_capacity: int = DEFAULT_MAX_CAPACITY) -> int:
    """The smallest bucket >= max(n, MIN_CAPACITY), an error past max_capacity.

    Buckets are 2^k and 1.5 * 2^k: two compiles per octave of window size, at most a third
    of a window's scatter spent on padding.
    """
    cap = MIN_CAPACITY
    while cap < n:
        cap = cap * 3 // 2 if cap & (cap - 1) == 0 else cap * 4 // 3
    if cap > max_capacity:
        raise EventGemError(
            f"a window holds {n:,} events, more than the capacity limit of {max_capacity:,}; "
            f"use shorter windows or raise max_capacity (--max-capacity)")
    return cap


def pad_window(window: Window, capacity: int) -> PaddedEvents:
    ev = window.events
    n = len(ev)
    if n > capacity:
        raise EventGemError(f"window {window.index} holds {n:,} events, more than the capacity {capacity:,}")
    rel = ev.t - window.t_start_us
    if n and (rel.min() < 0 or rel.max() >= 2**31):
        raise EventGemError(f"window {window.index} spans more than int32 microseconds allow (~35 min)")
    if n and (min(ev.x.min(), ev.y.min()) < -(2**15) or max(ev.x.max(), ev.y.max()) >= 2**15):
        raise EventGemError(f"window {window.index} has coordinates beyond int16; filter to the sensor first")

    def pad(a, dtype):
        out = np.zeros(capacity, dtype)
        out[:n] = a
        return out

    valid = np.zeros(capacity, bool)
    valid[:n] = True
    return PaddedEvents(pad(ev.x, np.int16), pad(ev.y, np.int16), pad(rel, np.int32), pad(ev.p, np.uint8), valid)


def pad_windows(windows: list[Window], *, capacity: int | None = None,
                max_capacity: int = DEFAULT_MAX_CAPACITY) -> PaddedEvents:
    """Stacks windows into (n, capacity) arrays; capacity defaults to the bucket of the largest."""
    if not windows:
        raise EventGemError("no windows to pad")
    need = max(len(w.events) for w in windows)
    cap = capacity if capacity is not None else bucket_capacity(need, max_capacity=max_capacity)
    parts = [pad_window(w, cap) for w in windows]
    return PaddedEvents(*(np.stack(f) for f in zip(*parts)))


def parse_size(text, *, what: str = "--sensor") -> tuple[int, int] | None:
    """``"WxH"`` (e.g. ``346x260``) -> ``(height, width)``; None stays None. ``what`` names the
    option in the error."""
    if text is None:
        return None
    try:
        w, h = (int(v) for v in str(text).lower().split("x"))
    except ValueError:
        raise EventGemError(f"{what} must look like WxH (width x height, e.g. 346x260), got {text!r}") from None
    if w <= 0 or h <= 0:
        raise EventGemError(f"{what} must be positive, got {text!r}")
    return (h, w)
