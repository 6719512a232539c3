"""``eventvlad``: Event-LAB's EventVLAD baseline. Polarity-frame triplets -> denoiser -> VGG16
fc8 -> NetVLAD; similarity q . r (Event-LAB's distance D = 1 - q . r) on the raw descriptors.

Window j is described by the triplet (j - 1, j, j + 1), so each traverse's first and last
window have no descriptor: as references they can never be retrieved (a similarity below every
real one), as queries they are excluded from Recall@K and counted."""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from eventgem_jax.errors import EventGemError
from eventgem_jax.evaluation.context import EvalContext, MethodResult, cached_features, stage_inputs
from eventgem_jax.evaluation.latency_path import LatencyPath, event_inputs, ranked, sensor_hw
from eventgem_jax.evaluation.methods import metric_step
from eventgem_jax.evaluation.methods.options import HotPixelOptions
from eventgem_jax.evaluation.methods.registry import Method
from eventgem_jax.frames import representations as R
from eventgem_jax.frames.build import EVENTVLAD_SPEC
from eventgem_jax.frames.triplets import DenoiserInputSpec
from eventgem_jax.models import eventvlad, eventvlad_denoiser
from eventgem_jax.pipeline.runners import EVENTVLAD_MODELS, Timed, eventvlad_descriptors
from eventgem_jax.stages.eventvlad import EventVLAD


def features(ctx: EvalContext, side: str):
    """EventVLAD descriptors of one side: ({descriptors (n, D), valid (n,), t_start_us}, :class:`Timed`)."""
    td = getattr(ctx, side)
    w = ctx.run.weights
    inputs = stage_inputs(ctx, side, EVENTVLAD_MODELS, EVENTVLAD_SPEC, hot_pixels=True,
                          denoiser_input=dataclasses.asdict(DenoiserInputSpec()))
    out, timer = cached_features(ctx, side, "eventvlad", inputs, lambda timer, cache, progress: eventvlad_descriptors(
        td.traverse.open_events, w["eventvlad-denoiser"], w["eventvlad-netvlad"],
        window_kw=td.window_kw(hot_pixels=True), timer=timer, batch_size=ctx.config.batch_size, cache=cache,
        progress=progress))
    td.n, td.t_start_us = len(out["valid"]), out["t_start_us"]
    return out, timer


def compute(ctx: EvalContext) -> MethodResult:
    ref, _ = features(ctx, "reference")
    qry, qt = features(ctx, "query")
    timer = Timed()  # the query side: what Hz and the stage statistics measure
    timer.merge(qt)
    for side, f in (("reference", ref), ("query", qry)):
        if not f["valid"].any():
            raise EventGemError(f"--method eventvlad: the {side} traverse has {len(f['valid'])} windows; EventVLAD "
                                f"needs at least 3 (one triplet)")
    t0 = time.perf_counter()
    sim = (ref["descriptors"] @ qry["descriptors"].T).astype(np.float32)
    real = sim[np.ix_(ref["valid"], qry["valid"])]
    sim[~ref["valid"], :] = real.min() - 1.0
    sim[:, ~qry["valid"]] = real.min() - 1.0
    timer.add("matching", time.perf_counter() - t0, (0, len(qry["valid"])))
    excluded = tuple(int(i) for i in np.flatnonzero(~qry["valid"]))
    info = {"similarity": "q . r of the raw (not unit) descriptors; Event-LAB's distance is 1 - q . r",
            "window_ms": ctx.config.window_ms, "denoiser_input": dataclasses.asdict(DenoiserInputSpec()),
            "reference_windows_without_descriptor": [int(i) for i in np.flatnonzero(~ref["valid"])],
            "query_windows_excluded": list(excluded),
            "stages_are": "query side only (the reference bank is built once, offline)"}
    feats = {k: ctx.run.feature_report[k] for k in ("reference/eventvlad", "query/eventvlad")}
    return MethodResult(sim, timer.totals(), per_window=dict(timer.per_window), features=feats, info=info,
                        excluded_queries=excluded, recall_on=metric_step.recall_on(ctx, sim),
                        latency={"reference": ref["descriptors"], "reference_valid": ref["valid"]},
                        descriptors={"kind": "eventvlad", "reference": ref["descriptors"], "query": qry["descriptors"],
                                     "reference_valid": ref["valid"], "query_valid": qry["valid"]})


def latency(ctx: EvalContext, res: MethodResult) -> LatencyPath:
    """The arriving window's polarity frame and denoiser input, the triplet it completes (the
    two before it held from their own arrival) through the denoiser, VGG16 and NetVLAD, the dot
    with every reference (those without a descriptor below every real one, as offline), the best.
    The triplet describes its centre, the window before the arriving one."""
    ref, ref_valid = res.latency["reference"], res.latency["reference_valid"]
    weights = ctx.run.weights
    ev = EventVLAD(eventvlad_denoiser.load(weights["eventvlad-denoiser"])[0],
                   eventvlad.load(weights["eventvlad-netvlad"])[0], batch_size=1)
    h, w = sensor_hw(ctx)
    hist = jax.jit(lambda x, y, p, valid: R.histogram(x[None], y[None], p[None], valid[None], height=h, width=w,
                                                       order=EVENTVLAD_SPEC.order))
    held = [None]

    def image(inputs):
        e = inputs["events"]
        return ev.images(hist(e.x, e.y, e.p, e.valid))

    def hold(prev):
        held[0] = jnp.concatenate([image(p) for p in prev])

    def scores(inputs):
        col = ref @ ev.describe_images(jnp.concatenate([held[0], image(inputs)]))[0]
        col[~ref_valid] = col[ref_valid].min() - 1.0
        return col

    return ranked(event_inputs, scores, hold=hold, history=2, describes=-1)


METHOD = Method(name="eventvlad", label="EventVLAD",
                help="Event-LAB's EventVLAD baseline: polarity-frame triplets -> denoiser -> VGG16 fc8 -> NetVLAD, "
                     "1 - dot distance (windows of --window-ms: Event-LAB's config.yaml default is 100 ms, the "
                     "paper's places 50 ms)",
                compute=compute, options=(metric_step.MetricStepOptions, HotPixelOptions), models=EVENTVLAD_MODELS, latency=latency)
