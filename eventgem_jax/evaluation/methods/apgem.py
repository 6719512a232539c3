"""``apgem``: ResNet101-AP-GeM on a ``--dataset frames`` traverse's images (e.g. reconstructions
made elsewhere), each at its own size; similarity = the dot product of the whitened
descriptors. No ``+rerank`` row: the keypoint re-rank needs events (SuperEvent), which a frames
dataset lacks."""

from __future__ import annotations

import numpy as np

from eventgem_jax.errors import EventGemError
from eventgem_jax.evaluation.context import EvalContext, MethodResult
from eventgem_jax.evaluation.latency_path import LatencyPath
from eventgem_jax.evaluation.methods.registry import Method
from eventgem_jax.models import apgem
from eventgem_jax.pipeline.e2vid_apgem import apgem_image_descriptors, rgb8
from eventgem_jax.pipeline.runners import Timed


def compute(ctx: EvalContext) -> MethodResult:
    for td in (ctx.reference, ctx.query):
        if td.traverse.events_path is not None:
            raise EventGemError("--method apgem describes images: it needs --dataset frames (image folders); "
                                "on event traverses use --method e2vid-apgem")
    query = Timed()
    descs = []
    for td in (ctx.reference, ctx.query):
        images = td.traverse.images[:td.max_windows]
        files = td.traverse.frame_files[:td.max_windows]
        timer = Timed()
        descs.append(apgem_image_descriptors(images, ctx.run.weights["apgem"], timer=timer,
                                             batch_size=min(ctx.config.batch_size, 16), files=files))
        td.n, td.t_start_us = len(images), None
        if td is ctx.query:
            query.merge(timer)
    sim = (descs[0] @ descs[1].T).astype(np.float32)
    info = {"similarity": "dot product of whitened AP-GeM descriptors of the images",
            "images": "each at its own size (no resize), gray replicated to RGB, alpha dropped",
            "stages_are": "query side only"}
    return MethodResult(sim, query.totals(), per_window=dict(query.per_window), info=info,
                        latency={"reference": descs[0]},
                        descriptors={"kind": "apgem", "reference": descs[0], "query": descs[1]})


def latency(ctx: EvalContext, res: MethodResult) -> LatencyPath:
    """A frames traverse's image (at its own size, as offline), its AP-GeM descriptor, the dot
    with every reference."""
    ref = res.latency["reference"]
    net, _ = apgem.load(ctx.run.weights["apgem"])

    def rank(image):
        return int(np.argmax(ref @ apgem.describe(net, image[None])[0]))

    return LatencyPath(prepare=lambda image, cap: rgb8(np.asarray(image), "a query image"), rank=rank,
                       reads="images")


METHOD = Method(name="apgem", label="AP-GeM",
                help="ResNet101-AP-GeM on --dataset frames images (e.g. reconstructions made elsewhere), any size",
                compute=compute, models=("apgem",), latency=latency, inputs="images", rerank=False)
