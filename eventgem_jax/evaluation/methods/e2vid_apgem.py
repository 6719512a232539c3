"""``e2vid-apgem``: the paper's E2VID + AP-GeM baseline. E2VID reconstructions (grayscale, on the
evaluation's window grid) described by ResNet101-AP-GeM; similarity = the dot product of the
whitened descriptors."""

from __future__ import annotations

import jax
import numpy as np

from eventgem_jax.evaluation.context import EvalContext, MethodResult, cached_features, stage_inputs
from eventgem_jax.evaluation.latency_path import LatencyPath, event_inputs, ranked, sensor_hw
from eventgem_jax.evaluation.methods import metric_step
from eventgem_jax.evaluation.methods.options import HotPixelOptions
from eventgem_jax.evaluation.methods.registry import Method
from eventgem_jax.frames import voxel as V
from eventgem_jax.models import apgem, e2vid
from eventgem_jax.pipeline.e2vid_apgem import VOXEL_SPEC, e2vid_apgem_descriptors
from eventgem_jax.pipeline.runners import Timed
from eventgem_jax.stages import e2vid as REC


def features(ctx: EvalContext, side: str):
    """E2VID reconstructions -> AP-GeM descriptors of one side: (n, 2048), :class:`Timed`."""
    td = getattr(ctx, side)
    inputs = stage_inputs(ctx, side, ("e2vid", "apgem"), VOXEL_SPEC, hot_pixels=True)
    (desc, starts), timer = cached_features(
        ctx, side, "e2vid-apgem", inputs, lambda timer, cache, progress: e2vid_apgem_descriptors(
            td.traverse.open_events, ctx.run.weights["e2vid"], ctx.run.weights["apgem"],
            window_kw=td.window_kw(hot_pixels=True), timer=timer, batch_size=min(ctx.config.batch_size, 8),
            cache=cache, progress=progress))
    td.n, td.t_start_us = len(desc), starts
    return desc, timer


def compute(ctx: EvalContext) -> MethodResult:
    query = Timed()
    ref, _ = features(ctx, "reference")
    qry, qt = features(ctx, "query")
    query.merge(qt)
    sim = (ref @ qry.T).astype(np.float32)
    info = {"similarity": "dot product of whitened AP-GeM descriptors of E2VID frames",
            "e2vid_mode": "grayscale on the evaluation's window grid (see pipeline/e2vid_apgem.py)",
            "stages_are": "query side only"}
    feats = {k: ctx.run.feature_report[k] for k in ("reference/e2vid-apgem", "query/e2vid-apgem")}
    return MethodResult(sim, query.totals(), per_window=dict(query.per_window), features=feats, info=info,
                        latency={"reference": ref}, recall_on=metric_step.recall_on(ctx, sim),
                        descriptors={"kind": "e2vid-apgem", "reference": ref, "query": qry})


def latency(ctx: EvalContext, res: MethodResult) -> LatencyPath:
    """The window's voxel grid, one E2VID step (its recurrent state carried from sampled window
    to sampled window, from zeros), the frame's AP-GeM descriptor, the dot with every reference."""
    ref = res.latency["reference"]
    model, _ = e2vid.load(ctx.run.weights["e2vid"])
    net, _ = apgem.load(ctx.run.weights["apgem"])
    h, w = sensor_hw(ctx)
    vox = jax.jit(lambda e: V.voxel_grid(e, height=h, width=w)[None])
    state = [REC.initial_state(model, h, w)]

    def scores(inputs):
        out, state[0] = REC.reconstruct_voxels(model, vox(inputs["events"]), state[0])
        return ref @ apgem.describe(net, REC.frames_from_outputs(out))[0]

    return ranked(event_inputs, scores, reset=lambda: state.__setitem__(0, REC.initial_state(model, h, w)))


METHOD = Method(name="e2vid-apgem", label="E2VID+AP-GeM",
                help="the paper's E2VID + AP-GeM baseline: E2VID reconstructions described by ResNet101-AP-GeM",
                compute=compute, models=("e2vid", "apgem"), options=(metric_step.MetricStepOptions, HotPixelOptions),
                latency=latency)
