"""The online localiser: a recorded or live event stream in, one place estimate per window out.

:func:`localize` windows the stream as ``eventgem evaluate`` does (Event-LAB time windows),
pads each window to the smallest event capacity of a ladder that holds it (one above the
largest keeps its latest events: :func:`fit_window`), runs the query (:class:`~eventgem_jax.deploy.artefact.Artefact`
or :func:`~eventgem_jax.deploy.query.live_query`'s chain) with the bank's inputs kept on the
device, threads a recurrent depth state from window to window, and emits one JSON-ready
record per window and per stream event (stalls, malformed events, reader errors, Ctrl-C, a
trailing partial window), then returns a latency summary.
"""

from __future__ import annotations

import dataclasses
import time

import jax
import numpy as np

from eventgem_jax.deploy.bank import Bank, bank_inputs
from eventgem_jax.deploy.common import print_json
from eventgem_jax.errors import EventGemError
from eventgem_jax.frames.representations import tencode_compat_times
from eventgem_jax.frames.windows import (
    DEFAULT_MAX_CAPACITY,
    MIN_CAPACITY,
    FilterReport,
    Window,
    bucket_capacity,
    pad_window,
    time_windows,
)
from eventgem_jax.pipeline.runners import latency_stats


class _Stream:
    """The localiser's side of its source: reports stalls, and drops (reporting and counting)
    events whose timestamps go backwards; counts events outside the sensor (the windowing
    drops those, as for any file). Window state lives downstream and is never touched."""

    def __init__(self, source, emit, *, window_us, report, stall_timeout_s, stall_abort_s, chunk_size, clock):
        self.source, self.emit, self.window_us, self.report = source, emit, window_us, report
        self.stall_timeout_s, self.stall_abort_s, self.chunk_size, self.clock = (stall_timeout_s, stall_abort_s,
                                                                                 chunk_size, clock)
        self.live = bool(source.live)
        self.stalls = self.backwards = self.out_of_sensor = 0
        self.last_t = None      # the latest timestamp read (the stream's clock)
        self.arrival = None     # clock() when the latest chunk arrived
        self.stalled = False

    def _window_at(self, t):
        start = self.report.start_us
        return None if start is None or t is None else int((t - start) // self.window_us)

    def on_stall(self, idle_s: float) -> bool:
        if not self.stalled:
            self.stalls += 1
            self.stalled = True
        abort = self.stall_abort_s is not None and idle_s >= self.stall_abort_s
        self.emit({"event": "stall", "idle_s": round(idle_s, 3), "last_t_us": self.last_t,
                   "window": self._window_at(self.last_t), "action": "end" if abort else "waiting"})
        return not abort

    def chunks(self):
        if self.live:
            it = self.source.chunks(self.chunk_size, stall_timeout_s=self.stall_timeout_s, on_stall=self.on_stall)
        else:
            it = self.source.chunks(self.chunk_size)
        for ev in it:
            self.arrival = self.clock()
            if self.stalled:
                self.stalled = False
                self.emit({"event": "resumed", "last_t_us": self.last_t})
            yield self._check(ev)

    def _check(self, ev):
        if not len(ev):
            return ev
        t = ev.t
        prev = np.maximum.accumulate(t)
        prev = np.concatenate([[t[0] if self.last_t is None else self.last_t], prev[:-1]])
        if self.last_t is not None:
            np.maximum(prev, self.last_t, out=prev)
        back = t < prev
        nb = int(np.count_nonzero(back))
        if nb:
            first = int(np.argmax(back))
            self.emit({"event": "malformed", "count": nb, "reason": "timestamps go backwards", "dropped": True,
                       "t_us": int(t[first]), "after_t_us": int(prev[first]), "window": self._window_at(int(prev[first]))})
            self.backwards += nb
            ev = ev[~back]
            if not len(ev):
                return ev
        self.last_t = max(int(ev.t[-1]), self.last_t if self.last_t is not None else int(ev.t[-1]))
        outside = int(len(ev) - np.count_nonzero((ev.x >= 0) & (ev.x < ev.width) & (ev.y >= 0) & (ev.y < ev.height)))
        if outside:
            self.emit({"event": "malformed", "count": outside, "dropped": True,
                       "reason": f"coordinates outside the {ev.width}x{ev.height} sensor",
                       "window": self._window_at(int(ev.t[0]))})
            self.out_of_sensor += outside
        return ev


@dataclasses.dataclass
class _Latencies:
    """Seconds per window of each timed part: read, pad, the query's stages, query, end to end."""

    stage_names: tuple
    seconds: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        self.seconds = {"read": [], "pad": [], **{s: [] for s in self.stage_names}, "query": [], "end_to_end": []}

    def add(self, *, read, pad, stages: dict, query, end_to_end) -> None:
        self.seconds["read"].append(read)
        self.seconds["pad"].append(pad)
        for s in self.stage_names:
            self.seconds[s].extend(stages[s])
        self.seconds["query"].append(query)
        self.seconds["end_to_end"].append(end_to_end)


def bucket_ladder(max_capacity: int) -> tuple[int, ...]:
    """The offline pipeline's capacity buckets (:func:`~eventgem_jax.frames.windows.bucket_capacity`:
    2^k and 1.5 * 2^k from 16,384) up to ``max_capacity``; ``(max_capacity,)`` below the first."""
    caps, c = [], MIN_CAPACITY
    while c <= max_capacity:
        caps.append(c)
        c = bucket_capacity(c + 1, max_capacity=2 * c)
    return tuple(caps) or (int(max_capacity),)


def fit_window(w: Window, ladder: tuple[int, ...]) -> tuple[int, Window, int | None]:
    """The smallest capacity of ``ladder`` that holds window ``w``, as the offline pipeline's
    buckets pick one; returns (capacity, window, None). A window larger than the largest
    capacity C keeps its last C events, the latest in time (a time surface keeps the latest
    stamps too), and returns (C, the shortened window, the window's event count)."""
    n = len(w.events)
    for c in ladder:
        if n <= c:
            return c, w, None
    c = ladder[-1]
    return c, dataclasses.replace(w, events=w.events[n - c:]), n


class _Localiser:
    """The per-window work: fitting a window to a capacity, padding it, running the query on
    it with the bank and the recurrent state, and the window's record; counts the windows
    per capacity and the first call at each."""

    def __init__(self, bank: Bank, query, *, bank_size, window_us, max_capacity, clock):
        self.query, self.window_us, self.clock = query, window_us, clock
        self.ladder = query.capacities or bucket_ladder(max_capacity)
        size = bank.size if bank_size is None else bank_size
        self.bank_in = {k: jax.device_put(v) for k, v in bank_inputs(bank, size).items()}  # on the device once
        self.state = query.initial_state()
        self.positions = bank.arrays.get("positions")
        self.t_ref = bank.arrays["t_start_us"]
        self.windows = {c: 0 for c in self.ladder}
        self.first_call = {}  # capacity -> {"first_call_ms", "compiled"}
        self.truncated = 0

    def warm_up(self) -> float:
        """Compiles before the stream starts, so no window waits for a compile it could have
        had earlier: every capacity of an artefact's ladder; the smallest bucket for
        ``--weights`` (the others compile on first use). Returns the seconds it took. The
        state outputs are discarded: the stream starts from zeros."""
        t0 = self.clock()
        for c in self.query.capacities or self.ladder[:1]:
            empty = {"x": np.zeros(c, np.int16), "y": np.zeros(c, np.int16), "t": np.zeros(c, np.int32),
                     "p": np.zeros(c, np.uint8), "valid": np.zeros(c, bool), "t_len": np.int32(self.window_us)}
            if self.query.needs_t_norm:
                empty["t_norm"] = np.zeros(c, np.float32)
            timings = {}
            self.query(**empty, **self.state, **self.bank_in, timings=timings, clock=self.clock)
            self._first_call(c, timings, "before the stream")
        return self.clock() - t0

    def _first_call(self, capacity, timings, when):
        if capacity not in self.first_call:
            self.first_call[capacity] = {"first_call_ms": timings[self.query.capacity_stage][0] * 1e3,
                                         "compiled": when}

    def pad(self, w) -> tuple[dict, int, int | None]:
        """The window as the query's inputs, its capacity and (when it was cut to the largest
        capacity) its event count; an EventGemError for a window no query can take."""
        cap, w, cut = fit_window(w, self.ladder)
        ev = pad_window(w, cap)
        win = {"x": ev.x, "y": ev.y, "t": ev.t, "p": ev.p, "valid": ev.valid,
               "t_len": np.int32(w.t_end_us - w.t_start_us)}
        if self.query.needs_t_norm:  # Tencode compat eventgem-0.1.0: float32 epoch ns, formed on the host
            win["t_norm"] = np.zeros(cap, np.float32)
            win["t_norm"][:len(w.events)] = tencode_compat_times(w.events.t)
        return win, cap, cut

    def run(self, win: dict, capacity: int, timings: dict) -> dict:
        """The query on one padded window; carries the recurrent state on."""
        out = self.query(**win, **self.state, **self.bank_in, timings=timings, clock=self.clock)
        self.state = {k: out[k] for k in self.state}
        self.windows[capacity] += 1
        self._first_call(capacity, timings, "in the stream")
        return out

    def record(self, w, out: dict, capacity: int, cut: int | None, latency_s: float) -> dict:
        best = int(out["indices"][0])
        rec = {"window": w.index, "t_start_us": int(w.t_start_us), "place": best,
               "place_t_start_us": int(self.t_ref[best]), "score": float(out["scores"][0]),
               "position": None if self.positions is None else [float(v) for v in self.positions[best]],
               "capacity": capacity, "latency_ms": latency_s * 1e3}
        if cut is not None:
            self.truncated += 1
            rec["truncated"] = {"events": cut, "kept": capacity, "rule": "the window's latest events"}
        return rec

    def capacity_summary(self) -> dict:
        """Per capacity used or compiled: windows, and its first call's ms (compile + one run)."""
        return {str(c): {"windows": self.windows[c], **self.first_call.get(c, {})}
                for c in self.ladder if self.windows[c] or c in self.first_call}


def localize(source, bank: Bank, query, *, window_kw: dict, realtime: bool = False,
             emit=None, bank_size: int | None = None, clock=time.perf_counter, sleep=time.sleep,
             stall_timeout_s: float | None = 2.0, stall_abort_s: float | None = None,
             chunk_size: int = 1 << 16) -> dict:
    """Streams ``source`` window by window and emits one place estimate per window.

    Each window runs at the smallest capacity of the ladder that holds it (an artefact's
    exported capacities; for ``--weights`` the offline pipeline's buckets up to
    ``max_capacity``); a window above the largest capacity C is localised on its last C
    events (:func:`fit_window`), flagged ``truncated`` on its line and counted, never dropped.

    Args:
      source: an :class:`~eventgem_jax.events.readers.EventSource`, a file or a live
        :class:`~eventgem_jax.events.live.NetworkSource`.
      bank: the reference :class:`Bank` (any method; the query's).
      query: a :class:`QueryChain` (an :class:`Artefact` or :func:`live_query`'s chain): each
        of its stages is timed; a recurrent depth state is threaded from window to window.
      window_kw: ``window_us``, ``offset_us``, ``max_windows``, ``hot_pixels``, ``max_capacity``
        (``--weights``: the largest bucket, default 2^24; an artefact's ladder is its own).
      realtime: pace windows at the recorded rate (window i is processed no earlier than
        (i + 1) window lengths after the start); recordings only.
      emit: called with each result dict (default: a JSON line on stdout, flushed).
      bank_size: pad the bank to this many rows (the artefact's); None: the bank's size.
      stall_timeout_s: live sources: report a stall (``{"event": "stall", ...}``) when no
        packet arrived for this long, and again after each further period; None: never.
      stall_abort_s: live sources: end the stream after this long without a packet; None:
        keep waiting.
      chunk_size: most events read at a time.

    Returns:
      the latency summary (:func:`latency_summary`): stages ``read``, ``pad``, then the
      query's own stages (``representations``, ``global``, [``keypoints``, [``depth``,]]
      ``rank``; ``query`` alone for a fused function), ``query`` (all of them) and
      ``end_to_end``; plus ``end`` ("end of file", "disconnected", "stall abort", "max
      windows", "error", "interrupted"), ``error`` (the message, or None),
      ``ended_mid_window``, ``partial_window_events``, ``stalls`` and ``malformed_dropped``
      ({"backwards"}; {"out_of_sensor"} counted, dropped by the windowing as for files, also
      in ``filter``); ``capacities`` ({capacity: {"windows", "first_call_ms", "compiled"}}:
      windows run at it, and its first call, compile and one run, "before the stream" or "in
      the stream"), ``largest_capacity``, ``truncated_windows`` and ``max_window_events``.
      Each window's record holds its ``capacity`` (and ``truncated``: {"events", "kept",
      "rule"} when cut); a window no capacity can take for another reason (beyond int16
      coordinates or int32 microseconds) is reported as ``{"window": i, "error": ...}`` and
      skipped (the depth state skips it too); timestamps that go backwards as ``{"event": "malformed", ...}`` and dropped; a reader
      error as ``{"event": "error", "message"}``, ending the stream; a trailing partial window
      (not a window, as in Event-LAB) as ``{"event": "ended_mid_window", ...}``; Ctrl-C as
      ``{"event": "interrupted", "window"}`` (the window in progress, not localised). For a
      live source the read stage runs from when the localiser takes the packet that completes
      the window (the wait for the sender excluded).
    """
    emit = emit or print_json
    window_us = window_kw["window_us"]
    max_windows = window_kw.get("max_windows")
    for name, v in (("stall timeout", stall_timeout_s), ("stall abort", stall_abort_s)):
        if v is not None and not v > 0:
            raise EventGemError(f"{name} must be positive seconds, got {v}")
    report = FilterReport()
    stream = _Stream(source, emit, window_us=window_us, report=report, stall_timeout_s=stall_timeout_s,
                     stall_abort_s=stall_abort_s, chunk_size=chunk_size, clock=clock)
    if realtime and stream.live:
        raise EventGemError("--realtime paces a recording; a live source is paced by its sender")
    windows = time_windows(stream.chunks(), window_us=window_us, offset_us=window_kw.get("offset_us"),
                           max_windows=max_windows, hot_pixels=window_kw.get("hot_pixels"), report=report)
    loc = _Localiser(bank, query, bank_size=bank_size, window_us=window_us,
                     max_capacity=window_kw.get("max_capacity", DEFAULT_MAX_CAPACITY), clock=clock)
    lat = _Latencies(tuple(s for s in query.stage_names if s != "query"))
    warmup_s = loc.warm_up()
    end, error = _stream_windows(windows, loc, lat, stream, report, emit, realtime=realtime, clock=clock, sleep=sleep)
    if end is None:
        end = "max windows" if max_windows is not None and report.windows >= max_windows else \
            getattr(source, "end_reason", None) or "end of file"
    mid = _report_partial_window(stream, report, end, window_us, emit)
    summary = latency_summary(lat.seconds, budget_s=window_us / 1e6)
    summary["filter"] = report.summary()
    summary["warmup_ms"] = warmup_s * 1e3
    summary.update(capacities=loc.capacity_summary(), largest_capacity=loc.ladder[-1],
                   truncated_windows=loc.truncated, max_window_events=report.max_window_events)
    summary.update(end=end, error=error, ended_mid_window=mid, partial_window_events=report.after_last_window if mid else 0,
                   stalls=stream.stalls, malformed_dropped={"backwards": stream.backwards,
                                                            "out_of_sensor": stream.out_of_sensor})
    return summary


def _stream_windows(windows, loc: _Localiser, lat: _Latencies, stream: _Stream, report: FilterReport, emit, *,
                    realtime: bool, clock, sleep):
    """The window loop; returns (end, error): ("error", message) when the reader failed,
    ("interrupted", None) on Ctrl-C, else (None, None)."""
    start_wall = clock()
    it = iter(windows)
    i, busy, w = 0, False, None
    try:
        while True:
            t0 = clock()
            busy = False
            try:
                w = next(it)
                busy = True  # a window taken and not yet reported
            except StopIteration:
                return None, None
            except EventGemError as exc:  # a reader failing mid-stream: keep what was emitted
                emit({"event": "error", "message": str(exc), "windows_done": i})
                return "error", str(exc)
            if stream.live and stream.arrival is not None:
                t0 = max(t0, stream.arrival)  # the wait for the sender is no part of the latency
            read_s = clock() - t0
            if realtime:
                due = start_wall + (i + 1) * loc.window_us / 1e6  # the window is complete only at its end
                if due > clock():
                    sleep(due - clock())
            t0 = clock() - read_s  # end to end = read + pad + query, the pacing wait excluded
            t1 = clock()
            try:
                win, cap, cut = loc.pad(w)
            except EventGemError as exc:
                emit({"window": w.index, "t_start_us": int(w.t_start_us), "error": str(exc)})
                i, busy = i + 1, False
                continue
            t2 = clock()
            timings = {}
            out = loc.run(win, cap, timings)
            t3 = clock()
            emit(loc.record(w, out, cap, cut, t3 - t0))
            busy = False
            lat.add(read=read_s, pad=t2 - t1, stages=timings, query=t3 - t2, end_to_end=t3 - t0)
            i += 1
    except KeyboardInterrupt:  # Ctrl-C ends a live run: report the window it was on, then the summary
        emit({"event": "interrupted", "window": w.index if busy else report.windows})
        return "interrupted", None


def _report_partial_window(stream: _Stream, report: FilterReport, end: str, window_us: int, emit) -> bool:
    """Emits ``ended_mid_window`` when the stream ended inside a window; returns whether it did."""
    if end in ("max windows", "interrupted") or stream.last_t is None or report.start_us is None:
        return False
    part = report.start_us + report.windows * window_us
    if stream.last_t < part:
        return False
    emit({"event": "ended_mid_window", "window": report.windows, "t_start_us": int(part),
          "last_t_us": int(stream.last_t), "events": report.after_last_window, "end": end,
          "note": "a partial window is not a window (Event-LAB): not localised"})
    return True


def latency_summary(seconds: dict, *, budget_s: float) -> dict:
    """Per stage with samples: :func:`~eventgem_jax.pipeline.runners.latency_stats` (samples,
    mean / median / p95 / max in ms); plus windows whose end-to-end time exceeds ``budget_s``
    (the window length) and the rate in Hz."""
    stages = {stage: latency_stats(v) for stage, v in seconds.items() if len(v)}
    e2e = np.asarray(seconds.get("end_to_end", []))
    return {"windows": len(e2e), "window_budget_ms": budget_s * 1e3,
            "over_budget": int((e2e > budget_s).sum()), "hz": float(len(e2e) / e2e.sum()) if e2e.sum() else None,
            "stages": stages}


__all__ = ["bucket_ladder", "fit_window", "latency_summary", "localize"]
