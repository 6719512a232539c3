"""``superevent-inliers``: this project's variant of SuperEvent alone. Every query against every
reference by homography inliers of the ratio-tested SuperEvent matches (the keypoint re-rank of
a shortlist that holds every reference, from a zero similarity)."""

from __future__ import annotations

import dataclasses

import numpy as np

from eventgem_jax.evaluation.context import EvalContext, MethodResult
from eventgem_jax.evaluation.latency_path import LatencyPath, device_keypoints, event_inputs, keypoints_fn, rerank_top1
from eventgem_jax.evaluation.methods.network import QueryTimer, RerankOptions, keypoint_features, rank_config
from eventgem_jax.evaluation.methods.registry import Method
from eventgem_jax.pipeline.runners import eventgem_rank


def compute(ctx: EvalContext) -> MethodResult:
    q = QueryTimer(ctx)
    kr, _ = keypoint_features(ctx, "reference")
    kq, qt = keypoint_features(ctx, "query")
    q.add(qt, "keypoints")
    sim0 = np.zeros((len(kr.valid), len(kq.valid)), np.float32)
    cfg = dataclasses.replace(rank_config(ctx), top_k=len(kr.valid))
    out = eventgem_rank(sim0, kr, kq, config=cfg, timer=q.timer, cluster=ctx.run.cluster)
    return q.result(out["keypoints"], info={"similarity": "alpha * homography inliers (all pairs)",
                                            "alpha": cfg.alpha, "ransac_hypotheses": cfg.hypotheses},
                    examples={"keypoints": dict(sim=sim0, kp_ref=kr, kp_qry=kq, config=cfg)})


def latency(ctx: EvalContext, res: MethodResult) -> LatencyPath:
    """The window's keypoints, then the homography re-rank of every reference."""
    refs, keypoints = device_keypoints(keypoint_features(ctx, "reference")[0]), keypoints_fn(ctx)
    n_ref = int(refs.valid.shape[0])
    rank = dataclasses.replace(rank_config(ctx), top_k=n_ref)

    def rank_one(inputs):
        return rerank_top1(rank, np.zeros(n_ref, np.float32), keypoints(inputs), refs)

    return LatencyPath(prepare=event_inputs, rank=rank_one, hot_pixels=False)


METHOD = Method(name="superevent-inliers", label="SuperEvent (inliers)",
                help="SuperEvent keypoints matched query x every reference by homography inliers (this project's)",
                compute=compute, models=("superevent",), options=(RerankOptions,), latency=latency, rerank=False)
