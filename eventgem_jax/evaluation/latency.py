"""Hz as the paper measures it: one query window at a time, end to end, compiled once.

The authors time their stream mode (EventGeM 0.1.0 ``inference.py`` 286-490): a window's
events are read once and shared by the stages, and the clock runs from the events in memory
to the final ranking (the file read excluded). :func:`measure_latency` does the same per
method on a sample of query windows (``--latency-windows`` per query, evenly spaced over the
query, every query of the run): the sampled windows are read into memory first, padded to one
capacity (the largest sample's bucket) so each path compiles once, one untimed warm-up
window, then each window timed from its events to the ranking's top index.

Each method declares its batch-1 path in its own module
(:class:`~eventgem_jax.evaluation.latency_path.LatencyPath`; the ``NAME+rerank`` rows derive
theirs: NAME's path to its similarity column, the window's keypoints, the keypoint re-rank of
its top-k). ``global``, ``eventgem``, ``eventgem-d`` and ``global+depth`` run the deploy query
chain against the reference bank the run computed; the others their own one-window path.

Each path's best reference is compared with the evaluated similarity's on the same windows
(``top1_as_offline``); a recurrent state (depth, E2VID, LENS) started elsewhere, RANSAC keys and
batched-versus-single float rounding can make a few differ. A method without a path reports
``hz`` None and why.
"""

from __future__ import annotations

import time

import numpy as np

from eventgem_jax.evaluation.methods import get
from eventgem_jax.frames.windows import bucket_capacity, time_windows


def sample_indices(n: int, k: int) -> np.ndarray:
    """``min(k, n)`` window indices evenly spaced over ``[0, n)`` (first and last included)."""
    if n <= 0 or k <= 0:
        return np.zeros(0, np.int64)
    return np.unique(np.round(np.linspace(0, n - 1, min(k, n))).astype(np.int64))


def read_windows(td, indices, *, images: bool = False, hot_pixels: bool = True) -> dict:
    """``{index: window}`` of a traverse's windows ``indices``, read into memory (the
    evaluation's windowing; ``hot_pixels``: the list removed, as on its histogram path); for a
    frames traverse, its count frames (``images``: its images as read)."""
    if td.traverse.events_path is None:
        seq = td.traverse.images if images else td.traverse.frames
        return {int(i): seq[i] for i in indices}
    if not len(indices):
        return {}
    kw = td.window_kw(hot_pixels=hot_pixels)
    want, out = set(int(i) for i in indices), {}
    for w in time_windows(td.traverse.open_events().chunks(), window_us=kw["window_us"], offset_us=kw["offset_us"],
                          max_windows=int(max(indices)) + 1, hot_pixels=kw["hot_pixels"]):
        if w.index in want:
            out[w.index] = w
    return out


def _stats(seconds: np.ndarray) -> dict:
    ms = seconds * 1e3
    return {"mean_ms": float(ms.mean()), "median_ms": float(np.median(ms)), "p95_ms": float(np.percentile(ms, 95)),
            "max_ms": float(ms.max())}


def measure_one(name: str, runs: list, cfg, *, clock=time.perf_counter) -> dict:
    """Latency of method ``name`` over its (ctx, MethodResult) per query (see the module docstring)."""
    k = cfg.latency_windows
    if k == 0:
        return {"hz": None, "reason": "--latency-windows 0"}
    method = get(name)
    if method.latency is None:
        return {"hz": None, "reason": "the method declares no batch-1 path"}
    ctx0, res0 = runs[0]
    path = method.latency(ctx0, res0)
    if path is None:  # a +rerank row whose base ranks without a similarity column
        return {"hz": None, "reason": "the base method's batch-1 path gives no similarity column to re-rank"}
    hist, off = path.history, path.describes
    samples, offline = [], []  # ([the held windows before], the timed window), the window it ranks
    for ctx, res in runs:
        idx = sample_indices((ctx.query.n or 0) - hist, k) + hist
        need = sorted({int(j) for i in idx for j in range(i - hist, i + 1)})
        got = read_windows(ctx.query, need, images=path.reads == "images", hot_pixels=path.hot_pixels)
        sim = np.asarray(res.similarity)
        for i in idx:
            if all(j in got for j in range(i - hist, i + 1)):
                samples.append(([got[j] for j in range(i - hist, i)], got[i]))
                offline.append(int(np.argmax(sim[:, i + off])))
    if not samples:
        return {"hz": None, "reason": "no query windows" + (f" with {hist} before them" if hist else "")}
    events = hasattr(samples[0][1], "events")
    cap = bucket_capacity(max(len(w.events) for prev, cur in samples for w in (*prev, cur))) if events else None

    def hold(prev):  # the windows a stream holds from their own arrival: untimed
        if hist:
            path.hold([path.prepare(w, cap) for w in prev])

    hold(samples[0][0])
    path.rank(path.prepare(samples[0][1], cap))  # compile once, untimed
    if path.reset is not None:
        path.reset()
    e2e, top1 = [], []
    for prev, w in samples:
        hold(prev)
        t0 = clock()
        top1.append(path.rank(path.prepare(w, cap)))
        e2e.append(clock() - t0)
    e2e = np.asarray(e2e)
    return {"hz": float(len(e2e) / e2e.sum()), "windows": len(e2e),
            "sample": f"{k} per query, evenly spaced, over {len(runs)} queries; batch 1, one compile"
                      + ("" if cap is None else f" at capacity {cap} events"),
            "end_to_end": _stats(e2e),
            # a check of the path: its best reference against the evaluated similarity's (RANSAC
            # keys and a recurrent state started elsewhere can make a few differ)
            "top1_as_offline": path.not_comparable
            or f"{sum(a == b for a, b in zip(top1, offline))} of {len(top1)}"}


def measure_latency(cfg, contexts: dict) -> dict:
    """``{method: measure_one(...)}`` for every method of the run; ``contexts``: per method the
    ``(EvalContext, MethodResult)`` of each query."""
    return {name: measure_one(name, runs, cfg) for name, runs in contexts.items()}
