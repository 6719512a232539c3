"""``superevent``: the paper's SuperEvent alone. Every query against every reference by OpenCV
brute-force cross-checked matching of the SuperEvent descriptors, distance = the mean L2 of the
matches (EventGeM's ``stream.py``); similarity = -distance."""

from __future__ import annotations

import numpy as np

from eventgem_jax.evaluation.context import EvalContext, MethodResult
from eventgem_jax.evaluation.latency_path import LatencyPath, device_keypoints, event_inputs, keypoints_fn
from eventgem_jax.evaluation.methods.network import QueryTimer, bf_distance_matrix, keypoint_features
from eventgem_jax.evaluation.methods.registry import Method
from eventgem_jax.rerank.matching import crosscheck_distances


def compute(ctx: EvalContext) -> MethodResult:
    q = QueryTimer(ctx)
    kr, _ = keypoint_features(ctx, "reference")
    kq, qt = keypoint_features(ctx, "query")
    q.add(qt, "keypoints")
    dist = bf_distance_matrix(kr, kq, timer=q.timer)
    return q.result(-dist, info={"similarity": "-(mean L2 distance of the cross-checked descriptor matches; "
                                               "1 without any), cv2.BFMatcher(NORM_L2, crossCheck=True)"})


def latency(ctx: EvalContext, res: MethodResult) -> LatencyPath:
    """The window's MCTS -> SuperEvent keypoints (the offline stage's extractor, batch 1), then
    cross-checked brute-force distances to every reference's keypoints."""
    refs, keypoints = device_keypoints(keypoint_features(ctx, "reference")[0]), keypoints_fn(ctx)

    def rank(inputs):
        kq = keypoints(inputs)
        d, _ = crosscheck_distances(kq.descriptors[0], kq.valid[0], refs.descriptors, refs.valid, empty=1.0)
        return int(np.argmax(-np.asarray(d)))

    return LatencyPath(prepare=event_inputs, rank=rank, hot_pixels=False)


METHOD = Method(name="superevent", label="SuperEvent",
                help="the paper's SuperEvent alone: every query x every reference, OpenCV brute-force "
                     "cross-checked L2 matches, distance = their mean L2 (EventGeM's stream.py)",
                compute=compute, models=("superevent",), latency=latency, rerank=False)
