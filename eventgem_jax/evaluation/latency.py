"""Hz as the paper measures it: one query window at a time, end to end, compiled once.

The authors time their stream mode (EventGeM 0.1.0 ``inference.py`` 286-490): a window's
events are read once and shared by the stages, and the clock runs from the events in memory
to the final ranking (the file read excluded). :func:`measure_latency` does the same per
method on a sample of query windows (``--latency-windows`` per query, evenly spaced over the
query, every query of the run): the sampled windows are read into memory first, padded to one
capacity (the largest sample's bucket) so each path compiles once, one untimed warm-up
window, then each window timed from its events to the ranking's top index.

The batch-1 paths (:mod:`eventgem_jax.evaluation.latency_paths`, one per method):

* ``global``, ``eventgem``, ``eventgem-d``, ``global+depth``: the deploy query chain
  (:func:`eventgem_jax.deploy.query.query_spec`: representations -> ECDPT + GeM [-> SuperEvent
  keypoints] [-> Depth AnyEvent] -> rank and re-ranks) against the reference bank this run
  computed, with the run's top-k, RANSAC hypotheses, re-rank alpha and Tencode setting; the
  recurrent depth state is carried from window to window, starting from zeros.
* ``sad``, ``sparse-event-vpr``: the window's count frame (the same histogram, jit-compiled),
  its features, the distances to every reference and the best one, on the host as the offline
  method computes them (sparse-event-vpr: the single-frame match; its sequence matching over the
  last windows, O(R L) additions, is not timed).
* ``superevent``, ``superevent-inliers``: the window's MCTS -> SuperEvent keypoints (the offline
  stage's extractor, batch 1), then cross-checked brute-force distances to every reference's
  keypoints (``superevent``) or the homography re-rank of every reference (``-inliers``).
* ``eventvlad``: the arriving window's polarity frame, the triplet it completes (the two
  windows before it held from their own arrival, untimed here) through the denoiser, VGG16 and
  NetVLAD, the dot with every reference. The triplet describes its centre, so the window ranked
  is the one before the arriving one.
* ``e2vid-apgem``: the window's voxel grid, one E2VID step (state carried from sampled window
  to sampled window, from zeros), AP-GeM, the dot with every reference; ``apgem``: a frames
  traverse's image through AP-GeM.
* ``lens``: the window's LENS frame through the spiking network (membranes carried from sampled
  window to sampled window, from zeros), its output spike counts; the sequence matching is not
  timed.
* ``NAME+rerank``: the base's path to its similarity column, the window's keypoints, the
  keypoint re-rank of its top-k, the best.

Each path's best reference is compared with the evaluated similarity's on the same windows
(``top1_as_offline``); a recurrent state (depth, E2VID, LENS) started elsewhere, RANSAC keys and
batched-versus-single float rounding can make a few differ. A method without a path reports
``hz`` None and why.
"""

from __future__ import annotations

import time

import numpy as np

from eventgem_jax.evaluation.latency_paths import LATENCY
from eventgem_jax.frames.windows import bucket_capacity, time_windows


def sample_indices(n: int, k: int) -> np.ndarray:
    """``min(k, n)`` window indices evenly spaced over ``[0, n)`` (first and last included)."""
    if n <= 0 or k <= 0:
        return np.zeros(0, np.int64)
    return np.unique(np.round(np.linspace(0, n - 1, min(k, n))).astype(np.int64))


def read_windows(td, indices, *, images: bool = False) -> dict:
    """``{index: window}`` of a traverse's windows ``indices``, read into memory (the
    evaluation's windowing, hot pixels removed as on its histogram path); for a frames traverse,
    its count frames (``images``: its images as read)."""
    if td.traverse.events_path is None:
        seq = td.traverse.images if images else td.traverse.frames
        return {int(i): seq[i] for i in indices}
    if not len(indices):
        return {}
    kw = td.window_kw(hot_pixels=True)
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
    if name not in LATENCY:
        return {"hz": None, "reason": "no batch-1 path for this method yet"}
    ctx0, res0 = runs[0]
    try:
        prepare, run = LATENCY[name](ctx0, res0, cfg)
    except KeyError as exc:  # a method whose definition no longer records what its path needs
        return {"hz": None, "reason": f"the batch-1 path does not fit this method's output ({exc})"}
    hist, off = getattr(run, "history", 0), getattr(run, "describes", 0)
    samples, offline = [], []  # ([the held windows before], the timed window), the window it ranks
    for ctx, res in runs:
        idx = sample_indices((ctx.query.n or 0) - hist, k) + hist
        need = sorted({int(j) for i in idx for j in range(i - hist, i + 1)})
        got = read_windows(ctx.query, need, images=getattr(run, "reads", None) == "images")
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
            run.hold([prepare(w, cap) for w in prev])

    hold(samples[0][0])
    run(prepare(samples[0][1], cap))  # compile once, untimed
    if hasattr(run, "reset"):
        run.reset()
    e2e, top1 = [], []
    for prev, w in samples:
        hold(prev)
        t0 = clock()
        top1.append(run(prepare(w, cap)))
        e2e.append(clock() - t0)
    e2e = np.asarray(e2e)
    return {"hz": float(len(e2e) / e2e.sum()), "windows": len(e2e),
            "sample": f"{k} per query, evenly spaced, over {len(runs)} queries; batch 1, one compile"
                      + ("" if cap is None else f" at capacity {cap} events"),
            "end_to_end": _stats(e2e),
            # a check of the path: its best reference against the evaluated similarity's (RANSAC
            # keys and a recurrent state started elsewhere can make a few differ)
            "top1_as_offline": getattr(run, "not_comparable", None)
            or f"{sum(a == b for a, b in zip(top1, offline))} of {len(top1)}"}


def measure_latency(cfg, contexts: dict) -> dict:
    """``{method: measure_one(...)}`` for every method of the run; ``contexts``: per method the
    ``(EvalContext, MethodResult)`` of each query."""
    return {name: measure_one(name, runs, cfg) for name, runs in contexts.items()}
