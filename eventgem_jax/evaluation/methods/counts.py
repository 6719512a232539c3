"""What the count-frame baselines (sad, sparse-event-vpr) share: each traverse's (n, H, W) event
count frames streamed in batches, features timed per batch, and their batch-1 path (one window's
count frame, its features, the distances to every reference)."""

from __future__ import annotations

import time

import numpy as np

from eventgem_jax.errors import EventGemError
from eventgem_jax.evaluation.context import EvalContext, TraverseData
from eventgem_jax.evaluation.latency_path import LatencyPath, counts_fn, event_inputs, ranked, sensor_hw


def timed_features(td: TraverseData, fn):
    """Applies ``fn`` to every count batch; returns (concatenated output, feature seconds)."""
    out, feat = [], 0.0
    for batch in td.count_batches():
        t0 = time.perf_counter()
        out.append(fn(batch))
        feat += time.perf_counter() - t0
    if not out:
        raise EventGemError(f"traverse {td.traverse.name!r} has no windows: the traverse is empty")
    return np.concatenate(out), feat


def representation_seconds(ctx: EvalContext) -> float:
    return (ctx.reference.stage_seconds.get("representations", 0.0)
            + ctx.query.stage_seconds.get("representations", 0.0))


def count_frame_path(ctx: EvalContext, score, **kw) -> LatencyPath:
    """A path over one window's count frame: ``score((H, W) counts) -> (R,)`` similarity column.
    On a frames traverse the frame is the traverse's own count frame; on events, the window's
    histogram summed over polarity (jit-compiled)."""
    if ctx.query.traverse.frames is not None:
        return ranked(lambda w, cap: np.asarray(w, np.float32), score, reads="frames", **kw)
    counts = counts_fn(*sensor_hw(ctx))

    def scores(win):
        ev = win["events"]
        return score(np.asarray(counts(ev.x, ev.y, ev.p, ev.valid)))

    return ranked(event_inputs, scores, **kw)
