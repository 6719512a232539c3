"""``sad``: sum of absolute differences of normalised, downsampled count frames (this project's
definition: neither EventGeM's code nor Event-LAB defines SAD)."""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from eventgem_jax.evaluation import baselines as B
from eventgem_jax.evaluation import datasets as D
from eventgem_jax.evaluation.context import EvalContext, MethodResult
from eventgem_jax.evaluation.latency_path import LatencyPath
from eventgem_jax.evaluation.methods.counts import count_frame_path, representation_seconds, timed_features
from eventgem_jax.evaluation.methods.options import Options, option
from eventgem_jax.evaluation.methods.registry import Method
from eventgem_jax.frames.windows import parse_size


@dataclasses.dataclass(frozen=True)
class SadOptions(Options):
    GROUP, PREFIX, TITLE = "sad", "sad-", "sad"

    size: str = option("32x32", "size after downsampling, WxH")

    def check(self) -> None:
        super().check()
        parse_size(self.size, what="--sad-size")


def compute(ctx: EvalContext) -> MethodResult:
    D.check_count_frames(ctx.reference.traverse, ctx.query.traverse)
    size = parse_size(ctx.options(SadOptions).size, what="--sad-size")
    rf, t_rf = timed_features(ctx.reference, lambda b: B.sad_features(b, size=size))
    qf, t_qf = timed_features(ctx.query, lambda b: B.sad_features(b, size=size))
    t0 = time.perf_counter()
    sim = B.pairwise_neg_l1(rf, qf, mean=True)
    stages = {"representations": representation_seconds(ctx), "features": t_rf + t_qf,
              "matching": time.perf_counter() - t0}
    return MethodResult(sim, stages, info={"size_hw": list(size), "similarity": "-mean |a-b| (SAD / pixels)"})


def latency(ctx: EvalContext, res: MethodResult) -> LatencyPath:
    """The window's count frame, its SAD features, the distances to every reference."""
    size = parse_size(ctx.options(SadOptions).size, what="--sad-size")
    ref = np.concatenate([B.sad_features(b, size=size) for b in ctx.reference.count_batches()])
    return count_frame_path(ctx, lambda c: B.pairwise_neg_l1(ref, B.sad_features(c[None], size=size), mean=True)[:, 0])


METHOD = Method(name="sad", label="SAD",
                help="sum of absolute differences of normalised, downsampled frames (this project's definition: "
                     "neither EventGeM's code nor Event-LAB defines SAD)",
                compute=compute, options=(SadOptions,), latency=latency, inputs="any", demo=True)
