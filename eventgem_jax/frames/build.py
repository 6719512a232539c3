"""From a recording to representation frames: stream, window, pad, batch, jit, collect.

:func:`iter_frames` is the one place that turns an event file into batches of NHWC frames;
``eventgem represent`` writes them, and the model stages consume them batch by batch so a
whole traverse never sits in memory as events.
"""

from __future__ import annotations

import dataclasses
import functools
import os
from collections.abc import Iterator

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from eventgem_jax.errors import EventGemError
from eventgem_jax.frames import representations as R
from eventgem_jax.frames import voxel as V
from eventgem_jax.frames.windows import (
    DEFAULT_MAX_CAPACITY,
    FilterReport,
    PaddedEvents,
    Window,
    bucket_capacity,
    count_windows,
    pad_window,
    time_windows,
)
from eventgem_jax.fsutil import atomic_write_file

KINDS = ("histogram", "ecdpt-input", "mcts", "tencode", "voxel")
COMPAT = ("eventgem-0.1.0",)


@dataclasses.dataclass(frozen=True, kw_only=True)
class RepresentationSpec:
    """What to build from each window (hashable: part of the jit cache key).

    kind: one of :data:`KINDS`.
    order: histogram / ecdpt-input polarity order, "pos_neg" (offline, default) or "neg_pos".
    mcts: the MCTS convention (``R.mcts_preset("eventgem" | "superevent", ...)``).
    history: superevent MCTS only: carry each pixel's latest stamp from window to window
      (the surface at a time, as SuperEvent's events2ts builds it) instead of a fresh
      TsGenerator per window.
    tencode_max_rows: Tencode rows >= this are dropped; None keeps all; ``"sensor"`` (default):
      EventGeM's per-sensor rule (``R.kept_rows``: 240 on a DAVIS346, all rows on NSAVP).
    compat: None (the paper's equation) or "eventgem-0.1.0" (Tencode's float32-epoch defect).
    """

    kind: str
    order: str = "pos_neg"
    mcts: R.MCTSConfig = R.MCTS_PRESETS["eventgem"]
    history: bool = False
    tencode_max_rows: int | str | None = R.SENSOR_ROWS
    compat: str | None = None

    def __post_init__(self):
        if self.kind not in KINDS:
            raise EventGemError(f"unknown representation {self.kind!r}; expected one of {', '.join(KINDS)}")
        if self.order not in R.POLARITY_ORDERS:
            raise EventGemError(f"unknown polarity order {self.order!r}; expected one of {R.POLARITY_ORDERS}")
        if self.compat is not None and self.compat not in COMPAT:
            raise EventGemError(f"unknown compat mode {self.compat!r}; expected one of {', '.join(COMPAT)}")
        if self.compat is not None and self.kind != "tencode":
            raise EventGemError(f"compat={self.compat!r} applies to tencode only, not {self.kind!r}")
        if self.history and not (self.kind == "mcts" and self.mcts.t_ref == "latest"):
            raise EventGemError("history applies to the superevent MCTS preset only")

    def frame_hw(self, height: int, width: int) -> tuple[int, int]:
        if self.kind == "histogram":
            return (height, width)
        if self.kind == "ecdpt-input":
            return R.ECDPT_SIZE
        if self.kind == "voxel":
            return height, width
        if self.kind == "mcts":
            return R.mcts_output_hw(height, width, self.mcts)
        return (R.kept_rows(height, self.tencode_max_rows), width)

    def channels(self) -> int:
        return {"histogram": 2, "ecdpt-input": 2, "mcts": self.mcts.channels, "tencode": 3,
                "voxel": V.NUM_BINS}[self.kind]

    def describe(self) -> str:
        """A one-line record of the settings, stored with the frames as ``kind``."""
        if self.kind in ("histogram", "ecdpt-input"):
            return f"{self.kind} order={self.order}"
        if self.kind == "mcts":
            m = self.mcts
            return (f"mcts decay={m.decay} taus_ms={','.join(f'{t:g}' for t in m.taus_ms)} t_ref={m.t_ref} "
                    f"order={m.order} max_rows={m.max_rows} crop_multiple={m.crop_multiple} history={self.history}")
        if self.kind == "voxel":
            return f"voxel bins={V.NUM_BINS} normalized=True"
        return f"tencode max_rows={self.tencode_max_rows} compat={self.compat or 'none'}"


@functools.lru_cache(maxsize=32)
def _compiled(spec: RepresentationSpec, height: int, width: int):
    """The batched, jit-compiled function of ``spec`` for one sensor size."""

    def one(ev, t_len, t_origin_us, t_norm, stamps):
        x, y, t, p, valid = ev
        if spec.kind == "voxel":  # E2VID's normalised voxel grid (per-window first/last event times)
            return V.voxel_grid(PaddedEvents(x, y, t, p, valid), height=height, width=width), stamps
        if spec.kind == "tencode":
            return R.tencode(x, y, t, p, valid, height=height, width=width, max_rows=spec.tencode_max_rows,
                             t_norm=t_norm if spec.compat else None, time_ordered=True), stamps
        if spec.mcts.t_ref == "window_end":
            return R.mcts(x, y, t, p, valid, t_end=t_len, height=height, width=width, cfg=spec.mcts), stamps
        return R.superevent_mcts(stamps if spec.history else jnp.zeros_like(stamps), x, y, t, p, valid,
                                 t_origin_us=t_origin_us, cfg=spec.mcts)

    if spec.history:
        def batched(ev, t_len, t_origin_us, t_norm, stamps):
            def step(carry, xs):
                e, tl, to, tn = xs
                frame, carry = one(e, tl, to, tn, carry)
                return carry, frame
            stamps, frames = jax.lax.scan(step, stamps, (ev, t_len, t_origin_us, t_norm))
            return frames, stamps
    elif spec.kind in ("histogram", "ecdpt-input"):
        def batched(ev, t_len, t_origin_us, t_norm, stamps):
            x, y, t, p, valid = ev  # the histogram batches natively (one flat scatter)
            h = R.histogram(x, y, p, valid, height=height, width=width, order=spec.order)
            return (h if spec.kind == "histogram" else jax.vmap(R.ecdpt_input)(h)), stamps
    else:
        def batched(ev, t_len, t_origin_us, t_norm, stamps):
            frames, _ = jax.vmap(lambda e, tl, to, tn: one(e, tl, to, tn, stamps))(ev, t_len, t_origin_us, t_norm)
            return frames, stamps

    return jax.jit(batched)


@dataclasses.dataclass
class FrameBatch:
    frames: np.ndarray | jax.Array  # (n, H, W, C) float32 (a jax.Array from iter_frames(device=True))
    t_start_us: np.ndarray  # (n,) int64
    t_end_us: np.ndarray


def iter_frames(source, spec: RepresentationSpec, *, window_us: int | None = 50_000, offset_us: int | None = None,
                events_per_window: int | None = None, max_windows: int | None = None, hot_pixels=None,
                batch_size: int = 8, max_capacity: int = DEFAULT_MAX_CAPACITY,
                report: FilterReport | None = None, chunk_size: int = 1_000_000,
                progress: bool = False, skip_windows: int = 0, device: bool = False) -> Iterator[FrameBatch]:
    """Streams ``source`` (an :class:`~eventgem_jax.events.readers.EventSource`) into frame batches.

    Windows are time windows of ``window_us`` (Event-LAB convention) or, with
    ``events_per_window``, fixed event counts. Each batch of ``batch_size`` windows is
    padded to one bucketed capacity (the last batch with empty windows, whose frames are
    dropped) and computed by one compiled call.

    ``skip_windows``: the first N windows are left out (same starts, same filtering,
    ``max_windows`` still counts them): no representation is built for them and they are not
    yielded, so the first batch starts at window N (resuming a cache, or a process's share of
    a distributed run). A seekable source (HDF5, npy, a bag) with time windows starts reading at
    window N's start time (:meth:`~eventgem_jax.events.readers.EventSource.seek_time`), so
    the skipped windows' events are not even read; other sources cut them from the stream.
    Refused for the ``history`` MCTS, whose frames depend on every earlier window.

    ``device``: keep each batch's frames on the device as a ``jax.Array`` (computed, not
    copied to the host), for a network stage that consumes them there; default numpy.
    """
    if batch_size <= 0:
        raise EventGemError(f"batch_size must be positive, got {batch_size}")
    if skip_windows < 0:
        raise EventGemError(f"skip_windows must be >= 0, got {skip_windows}")
    if skip_windows and spec.history:
        raise EventGemError("skip_windows cannot be used with the history MCTS: each frame carries the "
                            "stamps of every earlier window")
    report = report if report is not None else FilterReport()
    height, width = source.height, source.width
    first_t, start_index, first_window = [], 0, 0
    bar_kw = dict(initial=skip_windows, total_max=max_windows, offset_us=offset_us)
    seek = bool(skip_windows) and events_per_window is None and getattr(source, "seekable", False) \
        and source.time_range() is not None  # an empty file has none (a bag's num_events is unknown)
    if seek:  # read from the first kept window's start: window 0 starts at offset_us or the first event
        first_t.append(source.time_range()[0])
        offset_us = first_t[0] if offset_us is None else int(offset_us)
        start_index = source.seek_time(offset_us + skip_windows * int(window_us))
        first_window, skip_windows = skip_windows, 0
        if max_windows is not None:
            max_windows -= first_window
            if max_windows <= 0:
                return

    def chunks():
        for c in source.chunks(chunk_size, start=start_index) if start_index else source.chunks(chunk_size):
            if not first_t and len(c):
                first_t.append(int(c.t[0]))
            yield c

    if events_per_window is not None:
        windows = count_windows(chunks(), events_per_window=events_per_window, max_windows=max_windows,
                                hot_pixels=hot_pixels, report=report)
    else:
        windows = time_windows(chunks(), window_us=window_us, offset_us=offset_us, max_windows=max_windows,
                               hot_pixels=hot_pixels, report=report, first_window=first_window)
    fn = _compiled(spec, height, width)
    stamps = jnp.zeros((R.mcts_rows(height, spec.mcts), width, 2), jnp.float32)
    bar = None
    if progress:

        bar = tqdm(total=expected_windows(source, window_us=window_us, offset_us=bar_kw["offset_us"],
                                          events_per_window=events_per_window, max_windows=bar_kw["total_max"]),
                   initial=bar_kw["initial"], unit="win", desc=f"{spec.kind}", leave=False, dynamic_ncols=True)
    try:
        batch: list[Window] = []
        skipped = 0
        for w in windows:
            if skipped < skip_windows:  # windowed as always, but not built
                skipped += 1
                continue
            batch.append(w)
            if len(batch) == batch_size:
                out, stamps = _run(fn, batch, batch_size, first_t[0], spec, stamps, max_capacity, device)
                if bar is not None:
                    bar.update(len(batch))
                yield out
                batch = []
        if batch:
            out, stamps = _run(fn, batch, batch_size, first_t[0], spec, stamps, max_capacity, device)
            if bar is not None:
                bar.update(len(batch))
            yield out
    finally:
        if bar is not None:
            bar.close()


def expected_windows(source, *, window_us, offset_us=None, events_per_window=None, max_windows=None):
    """How many windows a recording will give, where that is cheap to know (else None)."""
    total = None
    if events_per_window is not None:
        if source.num_events is not None:
            total = source.num_events // events_per_window  # an upper bound: filtering removes some
    else:
        rng = source.time_range()
        if rng is not None:
            start = rng[0] if offset_us is None else offset_us
            total = max(0, (rng[1] - start) // window_us)
    if max_windows is not None:
        total = max_windows if total is None else min(total, max_windows)
    return total


def _run(fn, batch, batch_size, t_first, spec, stamps, max_capacity, device=False):
    n = len(batch)
    cap = bucket_capacity(max(len(w.events) for w in batch), max_capacity=max_capacity)
    padded = [pad_window(w, cap) for w in batch]
    empty = tuple(np.zeros_like(a) for a in padded[0])
    padded += [type(padded[0])(*empty)] * (batch_size - n)
    ev = tuple(np.stack(f) for f in zip(*padded))
    t_len = np.array([w.t_end_us - w.t_start_us for w in batch] + [1] * (batch_size - n), np.int32)
    t_origin = np.array([w.t_start_us - t_first for w in batch] + [0] * (batch_size - n), np.float32)
    if spec.compat:
        t_norm = np.zeros((batch_size, cap), np.float32)
        for i, w in enumerate(batch):
            t_norm[i, :len(w.events)] = R.tencode_compat_times(w.events.t)
    else:
        t_norm = np.zeros((batch_size, 1), np.float32)
    if spec.history and n < batch_size:
        # Padding windows must not advance the carried state: run the real ones only.
        ev = tuple(a[:n] for a in ev)
        t_len, t_origin, t_norm = t_len[:n], t_origin[:n], t_norm[:n]
    if spec.kind in ("histogram", "ecdpt-input"):  # counts need no timestamps: do not transfer them
        ev = (ev[0], ev[1], np.zeros((len(ev[0]), 1), np.int32), ev[3], ev[4])
    frames, stamps = fn(ev, t_len, t_origin, t_norm if spec.compat else t_norm[:, :1], stamps)
    # On the device: computed (so its time is the representation's) but not copied back.
    frames = frames[:n].block_until_ready() if device else np.asarray(frames)[:n]
    return FrameBatch(frames, np.array([w.t_start_us for w in batch], np.int64),
                      np.array([w.t_end_us for w in batch], np.int64)), stamps


def build_frames(source, spec: RepresentationSpec, **kw) -> FrameBatch:
    """All frames of a recording at once (see :func:`iter_frames` for the options)."""
    parts = list(iter_frames(source, spec, **kw))
    h, w = spec.frame_hw(source.height, source.width)
    if not parts:
        return FrameBatch(np.zeros((0, h, w, spec.channels()), np.float32), np.zeros(0, np.int64), np.zeros(0, np.int64))
    return FrameBatch(np.concatenate([p.frames for p in parts]), np.concatenate([p.t_start_us for p in parts]),
                      np.concatenate([p.t_end_us for p in parts]))


def frames_at(source, spec: RepresentationSpec, indices, *, max_windows: int | None = None, batch_size: int = 8,
              progress: bool = False, **window_kw) -> FrameBatch:
    """The frames of the windows ``indices`` of a recording, windowed exactly as :func:`iter_frames`.

    Streams ``source`` once, up to the last requested window (the windows before it are
    built too, since a carried state, ``spec.history``, depends on them), and keeps only
    the requested frames.

    Args:
      source: an :class:`~eventgem_jax.events.readers.EventSource`.
      spec: the representation.
      indices: window indices (0-based, in the order wanted; repeats allowed).
      max_windows, batch_size, progress, window_kw: as :func:`iter_frames`.

    Returns:
      :class:`FrameBatch` with the frames in the order of ``indices``.
    """
    want = np.asarray(indices, np.int64).reshape(-1)
    h, w = spec.frame_hw(source.height, source.width)
    if not len(want):
        return FrameBatch(np.zeros((0, h, w, spec.channels()), np.float32), np.zeros(0, np.int64), np.zeros(0, np.int64))
    if want.min() < 0:
        raise EventGemError(f"window indices must be non-negative, got {int(want.min())}")
    last = int(want.max())
    if max_windows is not None and last >= max_windows:
        raise EventGemError(f"window {last} requested but only {max_windows} windows are built (max_windows)")
    keep = set(want.tolist())
    got, n = {}, 0
    for b in iter_frames(source, spec, max_windows=last + 1, batch_size=batch_size, progress=progress, **window_kw):
        for i in range(len(b.frames)):
            if n + i in keep:
                got[n + i] = (b.frames[i], b.t_start_us[i], b.t_end_us[i])
        n += len(b.frames)
    if n <= last:
        raise EventGemError(f"window {last} requested but the recording gives {n} windows")
    frames, starts, ends = zip(*(got[int(i)] for i in want))
    return FrameBatch(np.stack(frames), np.asarray(starts, np.int64), np.asarray(ends, np.int64))


# --------------------------------------------------------------------------- files


def save_npz_atomic(path, **arrays) -> None:
    """Writes an .npz so that a failure never leaves a partial file at ``path``."""
    path = os.fspath(path)
    if not path.endswith(".npz"):
        raise EventGemError(f"{path}: output file must end in .npz")
    parent = os.path.dirname(os.path.abspath(path))
    try:
        os.makedirs(parent, exist_ok=True)
    except OSError as exc:
        raise EventGemError(f"{path}: cannot create the output folder ({exc.strerror})") from None
    atomic_write_file(path, lambda tmp: np.savez(tmp, **arrays), suffix=".npz")


def frame_offset(spec: RepresentationSpec, height: int, width: int) -> tuple[int, int] | None:
    """(top, left) of a frame inside the sensor (MCTS centre crop), None for the resized
    ECDPT input, which has no such offset."""
    if spec.kind == "ecdpt-input":
        return None
    if spec.kind == "mcts":
        t, l, _, _ = R.crop_offsets(R.mcts_rows(height, spec.mcts), width, spec.mcts.crop_multiple)
        return (t, l)
    return (0, 0)


def save_frames(path, batch: FrameBatch, spec: RepresentationSpec, *, sensor_hw=None) -> None:
    """Writes a frames file; with ``sensor_hw`` it also records the sensor size and the
    frames' (top, left) offset in it (``crop_offset``), so later stages can report
    coordinates in the full sensor frame."""
    extra = {}
    if sensor_hw is not None:
        extra["sensor_hw"] = np.asarray(sensor_hw, np.int64)
        off = frame_offset(spec, *sensor_hw)
        if off is not None:
            extra["crop_offset"] = np.asarray(off, np.int64)
    save_npz_atomic(path, frames=batch.frames.astype(np.float32), t_start_us=batch.t_start_us,
                    t_end_us=batch.t_end_us, kind=np.array(spec.describe()), **extra)


def load_frames(path, *, kinds: tuple[str, ...] | None = None) -> tuple[FrameBatch, str]:
    """Reads a ``frames`` file written by ``eventgem represent``; returns (batch, kind line).

    ``kinds``: the representation kinds the caller accepts (first word of ``kind``).
    """
    path = os.fspath(path)
    try:
        with np.load(path, allow_pickle=False) as d:
            missing = [k for k in ("frames", "t_start_us", "t_end_us", "kind") if k not in d.files]
            if missing:
                raise EventGemError(f"{path}: not a frames file (missing {', '.join(missing)})")
            batch = FrameBatch(d["frames"], d["t_start_us"], d["t_end_us"])
            kind = str(d["kind"])
    except (OSError, ValueError) as exc:
        raise EventGemError(f"{path}: unreadable frames file ({exc})") from None
    if batch.frames.ndim != 4:
        raise EventGemError(f"{path}: frames must be (n, H, W, C), got shape {batch.frames.shape}")
    if kinds is not None and kind.split()[0] not in kinds:
        raise EventGemError(f"{path}: holds {kind.split()[0]!r} frames; this needs {' or '.join(kinds)}")
    return batch, kind


# The representation each EventGeM stage uses, as EventGeM 0.1.0 builds it.
GLOBAL_SPEC = RepresentationSpec(kind="ecdpt-input")
EVENTVLAD_SPEC = RepresentationSpec(kind="histogram")  # Event-LAB's polarity frames, [pos, neg]
KEYPOINT_SPEC = RepresentationSpec(kind="mcts", mcts=R.MCTS_PRESETS["eventgem"])
# SuperEvent alone as the authors' stream mode runs it (EventGeM 0.1.0 stream.py, its only
# implementation): the MCTS cropped from the data's height (no row cut: rows 10-249 of a DAVIS346).
KEYPOINT_STREAM_SPEC = RepresentationSpec(kind="mcts", mcts=dataclasses.replace(R.MCTS_PRESETS["eventgem"],
                                                                                max_rows=None))
STREAM_KEYPOINTS = 170  # stream mode's --se-topk


def depth_spec(compat: str | None) -> RepresentationSpec:
    """The depth stage's Tencode (``compat``: ``"eventgem-0.1.0"`` or None for the paper's equation)."""
    return RepresentationSpec(kind="tencode", compat=compat)
