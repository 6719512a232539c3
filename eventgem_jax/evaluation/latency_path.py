"""A method's batch-1 path (:class:`LatencyPath`), what :mod:`eventgem_jax.evaluation.latency`
times, and the pieces several paths share (one window's count frame, its SuperEvent keypoints,
the keypoint re-rank of one similarity column).

Each method module declares ``latency=make`` with ``make(ctx, res) -> LatencyPath``; the
derived ``NAME+rerank`` rows build theirs from NAME's ``scores``.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import numpy as np

from eventgem_jax.frames import representations as R
from eventgem_jax.frames.build import KEYPOINT_SPEC
from eventgem_jax.frames.windows import pad_window
from eventgem_jax.models import superevent
from eventgem_jax.rerank import fusion as RR
from eventgem_jax.rerank.pairs import KeypointSet
from eventgem_jax.stages.keypoints import KeypointExtractor
from eventgem_jax.stages.superevent_global import SuperEventGlobal


class NoBatchPath(Exception):
    """Raised by a latency factory that finds, once it sees the run, that the method has no
    batch-1 path (a derived +rerank row whose base ranks without a similarity column): the
    latency table records ``hz`` None with this reason. Any other error is reported as it is."""


@dataclasses.dataclass
class LatencyPath:
    """One method's batch-1 path.

    prepare: ``(window, capacity) -> inputs``: one query window (its events, or a frames
      traverse's frame / image) to the path's inputs; untimed (the events are in memory).
    rank: ``inputs -> index of the best reference``; timed.
    scores: ``inputs -> (R,) similarity column``, for the method's ``+rerank`` row (None: the
      row has no path).
    reset: puts a recurrent state back to its start, after the warm-up.
    history: windows before the timed one the path holds, as a stream holds them from their
      own arrival; ``hold(prepared windows)`` is given them untimed first.
    describes: the offset of the window the path ranks from the arriving one (EventVLAD's
      triplet describes its centre: -1).
    reads: "events", "frames" (a frames traverse's count frames) or "images" (its images as read).
    not_comparable: why the top-1 cannot be compared with the evaluated similarity's (None: it can).
    hot_pixels: the window's events with the hot-pixel list removed, as the offline histogram
      path (global descriptors, the count-frame baselines) reads them; False: as the offline
      keypoint and depth stages read them (the SuperEvent-alone paths). A chain of both stages
      (eventgem, eventgem-d, global+depth) reads one event set, shared by its stages as the
      authors' stream mode does: hot pixels removed, so its keypoint and depth stages see a few
      events fewer than offline (``top1_as_offline`` counts any difference this makes).
    keypoints: ``inputs -> KeypointSet`` of the window ``scores`` last ran on, from the same
      network forward (superevent-gem: its GeM and the keypoints are one SuperEvent pass), for
      the ``+rerank`` row; None: the row runs :func:`keypoints_fn`.
    """

    prepare: Callable
    rank: Callable
    scores: Callable | None = None
    reset: Callable | None = None
    history: int = 0
    hold: Callable | None = None
    describes: int = 0
    reads: str = "events"
    not_comparable: str | None = None
    hot_pixels: bool = True
    keypoints: Callable | None = None


def ranked(prepare, scores, **kw) -> LatencyPath:
    """A path that ranks by a similarity column: the best reference of ``scores(inputs)``."""
    return LatencyPath(prepare=prepare, rank=lambda inputs: int(np.argmax(scores(inputs))), scores=scores, **kw)


def sensor_hw(ctx) -> tuple[int, int]:
    src = ctx.query.traverse.open_events()
    return src.height, src.width


def counts_fn(height: int, width: int):
    """One window's (H, W) event counts, both polarities summed, as the baselines' frames."""

    @jax.jit
    def counts(x, y, p, valid):
        return R.histogram(x[None], y[None], p[None], valid[None], height=height, width=width)[0].sum(-1)

    return counts


def event_inputs(w, cap) -> dict:
    """One window's padded events and its length: what the event-based paths read."""
    ev = pad_window(w, cap)
    return {"events": ev, "t_len": np.int32(w.t_end_us - w.t_start_us)}


def superevent_fn(ctx, *, gem: bool = False, spec=KEYPOINT_SPEC, k: int | None = None):
    """``fn(inputs) -> dict``: one window's SuperEvent forward as the offline stage runs it
    (``spec``'s MCTS, cropped, -> SuperEvent -> top-k keypoints; default KEYPOINT_SPEC and
    EventGeM's k; ``gem``: also the GeM of the FPN map,
    :class:`~eventgem_jax.stages.superevent_global.SuperEventGlobal`), (1, ...) arrays."""
    (h, w), cfg = sensor_hw(ctx), spec.mcts
    top, left, _, _ = R.crop_offsets(R.mcts_rows(h, cfg), w, cfg.crop_multiple)
    model = superevent.load(ctx.run.weights["superevent"])[0]
    extractor = SuperEventGlobal if gem else KeypointExtractor
    ex = extractor(model, k=k, offset=(top, left))
    mcts = jax.jit(lambda x, y, t, p, valid, t_len: R.mcts(x, y, t, p, valid, t_end=t_len, height=h, width=w,
                                                            cfg=cfg)[None])

    def forward(inputs):
        ev = inputs["events"]
        return ex(mcts(ev.x, ev.y, ev.t, ev.p, ev.valid, inputs["t_len"]))

    return forward


def keypoints_fn(ctx, *, spec=KEYPOINT_SPEC, k: int | None = None):
    """``fn(inputs) -> KeypointSet`` of (1, k, ...) arrays: one window's SuperEvent keypoints as
    the offline stage computes them (:func:`superevent_fn`, same ``spec`` / ``k``)."""
    forward = superevent_fn(ctx, spec=spec, k=k)

    def keypoints(inputs):
        out = forward(inputs)
        return KeypointSet(out["keypoints"], out["descriptors"], out["valid"])

    return keypoints


def device_keypoints(kps) -> KeypointSet:
    """A traverse's keypoint sets on the device, once."""
    return KeypointSet(*(jax.device_put(a) for a in kps))


def rerank_top1(rank, sim_col, q, refs) -> int:
    """The offline keypoint re-rank (``rank``: a :class:`~eventgem_jax.pipeline.runners.RankConfig`)
    of one query's column: shortlist, inliers, write-back, best. The key is the one the offline
    re-rank gives a query batch starting at 0."""
    k = min(rank.top_k, len(sim_col))
    idx, d = RR.shortlist(1.0 - sim_col[None], k)
    i2, d2 = RR.rerank_keypoints(rank.batch_key(0), idx, d, q, refs, config=rank.keypoint_config(k))
    col = np.array(sim_col, np.float32)
    col[np.asarray(i2)[0]] = 1.0 - np.asarray(d2)[0]
    return int(np.argmax(col))
