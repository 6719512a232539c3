"""``superevent``: the paper's SuperEvent alone. Every query against every reference by OpenCV
brute-force cross-checked matching of the SuperEvent descriptors, distance = the mean L2 of the
matches (EventGeM's ``stream.py``); similarity = -distance.

Keypoints (``--superevent-keypoints``): ``offline``, EventGeM's offline ones (rows >= 240 of a
DAVIS346 dropped, the top max(H, W) // 2 = 160); ``stream``, as the authors' stream mode (the
only implementation of this row): the MCTS cropped from the data's height (rows 10-249 of a
DAVIS346; NSAVP's 480 x 640 whole) and the top 170. Stream mode also starts its windows at the
first event; here the windows stay on the run's grid (one grid for every method of a run: on
Fast-and-Slow and NSAVP that is the first event too, on Brisbane the dataset's offsets)."""

from __future__ import annotations

import dataclasses

import numpy as np

from eventgem_jax.evaluation.context import EvalContext, MethodResult
from eventgem_jax.evaluation.latency_path import LatencyPath, device_keypoints, event_inputs, keypoints_fn
from eventgem_jax.evaluation.methods.network import QueryTimer, bf_distance_matrix, keypoint_features
from eventgem_jax.evaluation.methods.options import Options, option
from eventgem_jax.evaluation.methods.registry import Method
from eventgem_jax.frames.build import KEYPOINT_STREAM_SPEC, STREAM_KEYPOINTS
from eventgem_jax.rerank.matching import crosscheck_distances


@dataclasses.dataclass(frozen=True)
class SuperEventOptions(Options):
    GROUP, PREFIX, TITLE = "superevent", "superevent-", "superevent (SuperEvent alone)"

    keypoints: str = option("offline", "offline: EventGeM's offline keypoints (rows < 240, top 160); stream: the "
                                       "authors' stream mode (the crop from the data's height, top 170)",
                            choices=("offline", "stream"))


def _settings(ctx: EvalContext) -> dict:
    """keypoint_features' spec and k of the method's --superevent-keypoints."""
    if ctx.options(SuperEventOptions).keypoints == "stream":
        return {"spec": KEYPOINT_STREAM_SPEC, "k": STREAM_KEYPOINTS}
    return {}


def compute(ctx: EvalContext) -> MethodResult:
    q = QueryTimer(ctx)
    kw = _settings(ctx)
    kr, _ = keypoint_features(ctx, "reference", **kw)
    kq, qt = keypoint_features(ctx, "query", **kw)
    q.add(qt, "keypoints")
    dist = bf_distance_matrix(kr, kq, timer=q.timer)
    return q.result(-dist, info={"similarity": "-(mean L2 distance of the cross-checked descriptor matches; "
                                               "1 without any), cv2.BFMatcher(NORM_L2, crossCheck=True)",
                                 "keypoints": ctx.options(SuperEventOptions).keypoints,
                                 "keypoints_per_window": int(kr.valid.shape[1])})


def latency(ctx: EvalContext, res: MethodResult) -> LatencyPath:
    """The window's MCTS -> SuperEvent keypoints (the offline stage's extractor, batch 1), then
    cross-checked brute-force distances to every reference's keypoints."""
    kw = _settings(ctx)
    refs, keypoints = device_keypoints(keypoint_features(ctx, "reference", **kw)[0]), keypoints_fn(ctx, **kw)

    def rank(inputs):
        kq = keypoints(inputs)
        d, _ = crosscheck_distances(kq.descriptors[0], kq.valid[0], refs.descriptors, refs.valid, empty=1.0)
        return int(np.argmax(-np.asarray(d)))

    return LatencyPath(prepare=event_inputs, rank=rank, hot_pixels=False)


METHOD = Method(name="superevent", label="SuperEvent",
                help="the paper's SuperEvent alone: every query x every reference, OpenCV brute-force "
                     "cross-checked L2 matches, distance = their mean L2 (EventGeM's stream.py)",
                compute=compute, models=("superevent",), options=(SuperEventOptions,), latency=latency, rerank=False)
