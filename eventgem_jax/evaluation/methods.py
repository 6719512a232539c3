"""The method registry of ``eventgem evaluate``.

A method is a callable ``fn(ctx: EvalContext) -> MethodResult`` returning a refs x queries
**similarity** (higher = more similar) and per-stage seconds, registered with
:func:`register_method` under a name together with the converted models it needs.

Shipped: the weight-free baselines ``sad`` (this project's definition: neither EventGeM's code
nor Event-LAB defines one) and ``sparse-event-vpr``, and the network methods ``global``,
``superevent``, ``eventgem``, ``eventgem-d`` and the E2VID + AP-GeM baseline ``e2vid-apgem``, whose
per-traverse features go through
:func:`~eventgem_jax.evaluation.context.cached_features`; and ``apgem``, AP-GeM alone on a
``--dataset frames`` traverse's images (any size; e.g. reconstructions made elsewhere; not
kept in the on-disk feature cache: the images are in memory already).

**"+rerank" rows.** The paper re-ranks every baseline's top-k with SuperEvent keypoints and
RANSAC, as EventGeM re-ranks its global shortlist. ``register_method(NAME, fn, ...)`` also
registers ``NAME+rerank`` (unless ``rerank=False``): it runs NAME (once per run: a method's
result is kept in the run's memo, ``RunContext.features[("method", NAME)]``, so ``NAME`` and
``NAME+rerank`` in one run share it), takes distance = 1 - similarity, and applies
:func:`~eventgem_jax.evaluation.pipeline.eventgem_rank`'s keypoint re-rank to each query's
``--top-k`` shortlist (``distance - --rerank-alpha * inliers``; the SuperEvent keypoint sets
are the ones ``eventgem`` uses, shared through the same memo). Its stages are NAME's plus the
query side's keypoints and re-rank; it saves NAME's similarity as ``before_rerank``. A new
method needs nothing else for its +rerank row, only event traverses (keypoints are built
from events) and a similarity of the traverses' window counts. The network methods that
already re-rank (``eventgem``, ``eventgem-d``, ``superevent*``) and ``global`` (whose
re-rank is ``eventgem``) are registered with ``rerank=False``.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Callable

import numpy as np

from eventgem_jax.checkpoint import sha256_tree
from eventgem_jax.errors import EventGemError
from eventgem_jax.evaluation import baselines as B
from eventgem_jax.evaluation import datasets as D
from eventgem_jax.evaluation.context import EvalContext, TraverseData, cached_features, stage_inputs
from eventgem_jax.evaluation.pipeline import (
    RankConfig,
    Timed,
    depth_maps,
    eventgem_rank,
    global_descriptors,
    keypoint_sets,
)
from eventgem_jax.evaluation.reconstruction import VOXEL_SPEC, apgem_image_descriptors, e2vid_apgem_descriptors
from eventgem_jax.frames.build import GLOBAL_SPEC, KEYPOINT_SPEC, depth_spec
from eventgem_jax.frames.windows import parse_size


@dataclasses.dataclass
class MethodResult:
    """A method's output.

    similarity: (R, Q) float32 refs x queries, higher = more similar.
    stages: seconds per stage (e.g. {"representations": ..., "features": ..., "matching": ...}).
    query_stages: the stages whose time scales with the queries (used for Hz); default all.
    matrices: extra (R, Q) matrices to save, e.g. {"before_rerank": ...}.
    info: JSON-serialisable details recorded in results.json.
    examples: what the example figures need, not saved (``keypoints`` / ``depth``, see
      :func:`eventgem_jax.evaluation.plots.write_example_figures`); empty: no example figures.
    per_window: optional ``{stage: per-query-window seconds}`` samples for the stage
      statistics (:class:`~eventgem_jax.evaluation.pipeline.Timed`); stages without them report totals only.
    features: where each traverse's features came from (the feature cache's report).
    """

    similarity: np.ndarray
    stages: dict
    query_stages: tuple | None = None
    matrices: dict = dataclasses.field(default_factory=dict)
    info: dict = dataclasses.field(default_factory=dict)
    examples: dict = dataclasses.field(default_factory=dict)
    per_window: dict = dataclasses.field(default_factory=dict)
    features: dict = dataclasses.field(default_factory=dict)


@dataclasses.dataclass(frozen=True)
class Method:
    """A registered method: its function, ``--help`` line and the converted models it needs."""

    name: str
    fn: Callable[[EvalContext], MethodResult]
    help: str
    models: tuple[str, ...] = ()
    base: str | None = None  # NAME+rerank rows: NAME


METHODS: dict[str, Method] = {}
RERANK_SUFFIX = "+rerank"


def register_method(name: str, fn, *, help: str = "", models: tuple[str, ...] = (), rerank: bool = True) -> None:
    """Adds (or replaces) a method in :data:`METHODS`; with ``rerank``, also ``NAME+rerank``
    (module docstring). ``fn``'s result is computed at most once per run and shared."""
    if name.endswith(RERANK_SUFFIX):
        raise EventGemError(f"method names may not end in {RERANK_SUFFIX!r} (that row is made by register_method)")
    METHODS[name] = Method(name=name, fn=_shared(name, fn), help=help, models=tuple(models))
    row = name + RERANK_SUFFIX
    METHODS.pop(row, None)
    if rerank:
        METHODS[row] = Method(name=row, fn=rerank_row(name),
                              help=f"{name}, its top --top-k re-ranked with SuperEvent keypoint inliers",
                              models=tuple(dict.fromkeys((*models, "superevent"))), base=name)


def unregister_method(name: str) -> None:
    """Removes a method and its +rerank row."""
    METHODS.pop(name, None)
    METHODS.pop(name + RERANK_SUFFIX, None)


def _shared(name, fn):
    """``fn`` computed at most once per run: its result (and the window counts it set) kept
    in the run's memo, so ``NAME`` and ``NAME+rerank`` share it."""

    def run(ctx: EvalContext) -> MethodResult:
        key = ("method", name)
        sides = (ctx.reference, ctx.query)
        if key not in ctx.run.features:
            res = fn(ctx)
            ctx.run.features[key] = (res, tuple((td.n, td.t_start_us) for td in sides))
        res, counts = ctx.run.features[key]
        for td, (n, starts) in zip(sides, counts):
            td.n, td.t_start_us = n, starts
        return res

    return run


def method_models(name: str) -> tuple[str, ...]:
    """The converted models method ``name`` needs (the folders under ``--weights``)."""
    if name not in METHODS:
        raise EventGemError(f"unknown method {name!r}; expected one of {', '.join(METHODS)}")
    return METHODS[name].models


# --------------------------------------------------------------------------- the baselines


def _timed_features(td: TraverseData, fn):
    """Applies ``fn`` to every count batch; returns (concatenated output, feature seconds)."""
    out, feat = [], 0.0
    for batch in td.count_batches():
        t0 = time.perf_counter()
        out.append(fn(batch))
        feat += time.perf_counter() - t0
    if not out:
        raise EventGemError(f"traverse {td.traverse.name!r} has no windows: the traverse is empty")
    return np.concatenate(out), feat


def _representation_seconds(ctx: EvalContext) -> float:
    return (ctx.reference.stage_seconds.get("representations", 0.0)
            + ctx.query.stage_seconds.get("representations", 0.0))


def method_sad(ctx: EvalContext) -> MethodResult:
    D.check_count_frames(ctx.reference.traverse, ctx.query.traverse)
    size = parse_size(ctx.config.sad_size, what="--sad-size")
    rf, t_rf = _timed_features(ctx.reference, lambda b: B.sad_features(b, size=size))
    qf, t_qf = _timed_features(ctx.query, lambda b: B.sad_features(b, size=size))
    t0 = time.perf_counter()
    sim = B.pairwise_neg_l1(rf, qf, mean=True)
    stages = {"representations": _representation_seconds(ctx), "features": t_rf + t_qf,
              "matching": time.perf_counter() - t0}
    return MethodResult(sim, stages, info={"size_hw": list(size), "similarity": "-mean |a-b| (SAD / pixels)"})


def method_sparse(ctx: EvalContext) -> MethodResult:
    D.check_count_frames(ctx.reference.traverse, ctx.query.traverse)
    clip = B.SPARSE_BURST_CLIP
    # Pass 1: the reference's mean clipped count per pixel (saliency), streamed.
    t_feat = 0.0
    total, n = None, 0
    for batch in ctx.reference.count_batches():
        t0 = time.perf_counter()
        c = np.minimum(batch, clip).astype(np.float64)
        total = c.sum(0) if total is None else total + c.sum(0)
        n += len(c)
        t_feat += time.perf_counter() - t0
    if not n:
        raise EventGemError(f"traverse {ctx.reference.traverse.name!r} has no windows: the traverse is empty")
    t0 = time.perf_counter()
    prob = B.saliency_probabilities((total / n)[None])
    pix = B.select_sparse_pixels(prob, shape=prob.shape, num_pixels=ctx.config.sparse_pixels,
                                 radius=B.SPARSE_SUPPRESSION_RADIUS, seed=ctx.config.seed)
    t_feat += time.perf_counter() - t0
    # Pass 2: read the chosen pixels in both traverses.
    ctx.reference.stage_seconds.pop("representations", None)  # Hz counts one reference pass

    def gather(b):
        return np.minimum(b, clip)[:, pix[:, 0], pix[:, 1]]

    rv, t_r = _timed_features(ctx.reference, gather)
    qv, t_q = _timed_features(ctx.query, gather)
    t0 = time.perf_counter()
    sim = B.pairwise_neg_l1(rv, qv)
    stages = {"representations": _representation_seconds(ctx), "features": t_feat + t_r + t_q,
              "matching": time.perf_counter() - t0}
    return MethodResult(sim, stages, info={"num_pixels": ctx.config.sparse_pixels, "seed": ctx.config.seed,
                                           "radius": B.SPARSE_SUPPRESSION_RADIUS, "clip": clip,
                                           "pixels_yx": pix.tolist(), "similarity": "-sum |a-b| over the pixels"})


# --------------------------------------------------------------------------- the network methods


def _needs_events(ctx, name):
    if ctx.reference.traverse.events_path is None or ctx.query.traverse.events_path is None:
        raise EventGemError(f"--method {name} needs event traverses: a frames dataset holds images, not the "
                            f"events its representations are built from (on image folders use --method apgem, "
                            f"sad or sparse-event-vpr)")


def global_features(ctx: EvalContext, side: str):
    """ECDPT + GeM descriptors of one side: ((n, 384), window starts), :class:`Timed`."""
    td = getattr(ctx, side)
    w = ctx.run.weights["ecdpt"]
    gem = ctx.config.gem
    inputs = stage_inputs(ctx, side, ("ecdpt",), GLOBAL_SPEC, hot_pixels=True,
                          gem_run_sha256=None if gem is None else sha256_tree(gem))
    (desc, starts), timer = cached_features(ctx, side, "global", inputs, lambda timer, cache, progress: global_descriptors(
        td.traverse.open_events, w, window_kw=td.window_kw(hot_pixels=True), timer=timer,
        batch_size=ctx.config.batch_size, gem_dir=gem, mesh=ctx.run.mesh, cache=cache, progress=progress))
    td.n, td.t_start_us = len(desc), starts
    return desc, timer


def keypoint_features(ctx: EvalContext, side: str):
    """SuperEvent keypoint sets of one side: :class:`~eventgem_jax.rerank.fusion.KeypointSet`, :class:`Timed`."""
    td = getattr(ctx, side)
    w = ctx.run.weights["superevent"]
    src = td.traverse.open_events()
    inputs = stage_inputs(ctx, side, ("superevent",), KEYPOINT_SPEC, hot_pixels=False,
                          source_hw=[src.height, src.width])
    (kps, starts), timer = cached_features(ctx, side, "keypoints", inputs, lambda timer, cache, progress: keypoint_sets(
        td.traverse.open_events, w, height=src.height, width=src.width,
        window_kw=td.window_kw(hot_pixels=False), timer=timer, mesh=ctx.run.mesh, cache=cache,
        progress=progress))
    td.n, td.t_start_us = len(kps.valid), starts
    return kps, timer


def depth_features(ctx: EvalContext, side: str):
    """Depth AnyEvent depth maps of one side: (n, H, W) metres, :class:`Timed`."""
    td = getattr(ctx, side)
    w = ctx.run.weights["depthanyevent"]
    compat = None if ctx.config.tencode == "paper" else "eventgem-0.1.0"
    inputs = stage_inputs(ctx, side, ("depthanyevent",), depth_spec(compat), hot_pixels=False)
    return cached_features(ctx, side, "depth", inputs, lambda timer, cache, progress: depth_maps(
        td.traverse.open_events, w, window_kw=td.window_kw(hot_pixels=False), timer=timer, compat=compat,
        mesh=ctx.run.mesh, cache=cache, progress=progress))


def rank_config(ctx: EvalContext) -> RankConfig:
    """The keypoint / depth re-rank settings of the run's options."""
    c = ctx.config
    return RankConfig(top_k=c.top_k, hypotheses=c.ransac_hypotheses, seed=c.seed, alpha=c.rerank_alpha)


def _check_same_count(name, a, b, what):
    if len(a) != len(b):
        raise EventGemError(f"--method {name}: {len(a)} {what} windows but {len(b)} global windows; "
                            f"the representations disagree on the window count")


def _model_method(name):
    def run(ctx: EvalContext) -> MethodResult:
        _needs_events(ctx, name)
        query = Timed()  # the query side: what Hz and the stage statistics measure
        used = []

        def add(timer, stage):
            query.merge(timer)
            used.append(stage)

        def result(sim, **kw):
            feats = {k: ctx.run.feature_report[k] for s in dict.fromkeys(used)
                     for k in (f"reference/{s}", f"query/{s}")}
            return MethodResult(sim, query.totals(), per_window=dict(query.per_window), features=feats, **kw)

        cfg = rank_config(ctx)
        if name == "superevent":
            # The paper's SuperEvent baseline: every query matched against every reference.
            kr, _ = keypoint_features(ctx, "reference")
            kq, qt = keypoint_features(ctx, "query")
            add(qt, "keypoints")
            sim0 = np.zeros((len(kr.valid), len(kq.valid)), np.float32)
            cfg = dataclasses.replace(cfg, top_k=len(kr.valid))
            out = eventgem_rank(sim0, kr, kq, config=cfg, timer=query)
            return result(out["keypoints"], info={"similarity": "0.05 * homography inliers (all pairs)",
                                                  "ransac_hypotheses": cfg.hypotheses},
                          examples={"keypoints": dict(sim=sim0, kp_ref=kr, kp_qry=kq, config=cfg)})
        ref, _ = global_features(ctx, "reference")
        qry, qt = global_features(ctx, "query")
        add(qt, "global")
        sim = (ref @ qry.T).astype(np.float32)
        kp = dict(kp_ref=None, kp_qry=None)
        if name in ("eventgem", "eventgem-d"):
            kr, _ = keypoint_features(ctx, "reference")
            kq, qt = keypoint_features(ctx, "query")
            _check_same_count(name, kr.valid, ref, "keypoint")
            _check_same_count(name, kq.valid, qry, "keypoint")
            add(qt, "keypoints")
            kp = dict(kp_ref=kr, kp_qry=kq)
        dp = dict(depth_ref=None, depth_qry=None)
        if name == "eventgem-d":
            dr, _ = depth_features(ctx, "reference")
            dq, qt = depth_features(ctx, "query")
            _check_same_count(name, dr, ref, "depth")
            _check_same_count(name, dq, qry, "depth")
            add(qt, "depth")
            dp = dict(depth_ref=dr, depth_qry=dq)
        out = eventgem_rank(sim, **kp, **dp, config=cfg, timer=query)
        final = out.get("depth", out.get("keypoints", out["global"]))
        extra = {k: v for k, v in (("before_rerank", out["global"]),
                                   ("after_keypoint_rerank", out.get("keypoints"))) if v is not None and v is not final}
        info = {"top_k": cfg.top_k, "alpha": cfg.alpha, "ransac_hypotheses": cfg.hypotheses,
                "similarity": "cosine of GeM descriptors; shortlist entries 1 - fused distance",
                "stages_are": "query side only (the reference bank is built once, offline)"}
        if name == "eventgem-d":
            info["tencode"] = ctx.config.tencode
        examples = {"depth": dp} if name == "eventgem-d" else \
            {"keypoints": dict(sim=sim, kp_ref=kr, kp_qry=kq, config=cfg)} if name == "eventgem" else {}
        return result(final, matrices=extra, info=info, examples=examples)

    return run




# --------------------------------------------------------------------------- NAME+rerank rows


def _add_stages(res: MethodResult, timer: Timed) -> tuple[dict, dict]:
    """``res``'s stages plus ``timer``'s (summed per stage), and the per-window samples of
    both; a stage that ``res`` times as a whole keeps totals only (no partial samples)."""
    stages = dict(res.stages)
    for k, v in timer.totals().items():
        stages[k] = stages.get(k, 0.0) + v
    per_window = {k: list(v) for k, v in res.per_window.items()}
    for k, row in timer.per_window.items():
        if k in res.stages and k not in res.per_window:
            continue
        old = per_window.get(k, [])
        n = max(len(old), len(row))
        per_window[k] = [(old[i] if i < len(old) else 0.0) + (row[i] if i < len(row) else 0.0) for i in range(n)]
    return stages, per_window


def rerank_row(base: str):
    """The ``BASE+rerank`` method: BASE's similarity, each query's top-k re-ranked by SuperEvent
    keypoint inliers exactly as ``eventgem`` re-ranks ``global`` (module docstring)."""
    name = base + RERANK_SUFFIX

    def run(ctx: EvalContext) -> MethodResult:
        _needs_events(ctx, name)
        res = METHODS[base].fn(ctx)
        sim = np.asarray(res.similarity, np.float32)
        kr, _ = keypoint_features(ctx, "reference")
        kq, qt = keypoint_features(ctx, "query")
        if sim.shape != (len(kr.valid), len(kq.valid)):
            raise EventGemError(f"--method {name}: {base} gave a {sim.shape} similarity but the traverses have "
                                f"{len(kr.valid)} x {len(kq.valid)} keypoint windows")
        cfg = rank_config(ctx)
        timer = Timed()
        timer.merge(qt)
        out = eventgem_rank(sim, kr, kq, config=cfg, timer=timer)
        stages, per_window = _add_stages(res, timer)
        feats = {**res.features, **{k: ctx.run.feature_report[k] for k in ("reference/keypoints", "query/keypoints")}}
        query_stages = None if res.query_stages is None else tuple(dict.fromkeys((*res.query_stages, *timer.seconds)))
        info = {"base": base, "base_info": res.info, "top_k": cfg.top_k, "alpha": cfg.alpha,
                "ransac_hypotheses": cfg.hypotheses,
                "similarity": f"{base}'s similarity; shortlist entries 1 - (1 - similarity - alpha * inliers)"}
        return MethodResult(out["keypoints"], stages, query_stages=query_stages, matrices={"before_rerank": sim},
                            info=info, per_window=per_window, features=feats,
                            examples={"keypoints": dict(sim=sim, kp_ref=kr, kp_qry=kq, config=cfg)})

    return run


# --------------------------------------------------------------------------- the registry's contents

register_method("sad", method_sad,
                help="sum of absolute differences of normalised, downsampled frames (this project's definition: "
                     "neither EventGeM's code nor Event-LAB defines SAD)")
register_method("sparse-event-vpr", method_sparse,
                help="Fischer & Milford 2022: SAD over ~100 informative pixels chosen on the reference")
register_method("global", _model_method("global"), help="ECDPT ViT-S/16 + GeM, cosine similarity",
                models=("ecdpt",), rerank=False)
register_method("superevent", _model_method("superevent"),
                help="SuperEvent keypoints matched query x every reference (homography inliers)",
                models=("superevent",), rerank=False)
register_method("eventgem", _model_method("eventgem"), help="global + keypoint re-rank of the top-k",
                models=("ecdpt", "superevent"), rerank=False)
register_method("eventgem-d", _model_method("eventgem-d"), help="eventgem + depth SSIM re-rank",
                models=("ecdpt", "superevent", "depthanyevent"), rerank=False)


# --------------------------------------------------------------------------- E2VID + AP-GeM


def e2vid_apgem_features(ctx: EvalContext, side: str):
    """E2VID reconstructions -> AP-GeM descriptors of one side: ((n, 2048), window starts), :class:`Timed`."""
    td = getattr(ctx, side)
    inputs = stage_inputs(ctx, side, ("e2vid", "apgem"), VOXEL_SPEC, hot_pixels=True)
    (desc, starts), timer = cached_features(
        ctx, side, "e2vid-apgem", inputs, lambda timer, cache, progress: e2vid_apgem_descriptors(
            td.traverse.open_events, ctx.run.weights["e2vid"], ctx.run.weights["apgem"],
            window_kw=td.window_kw(hot_pixels=True), timer=timer, batch_size=min(ctx.config.batch_size, 8),
            cache=cache, progress=progress))
    td.n, td.t_start_us = len(desc), starts
    return desc, timer


def method_e2vid_apgem(ctx: EvalContext) -> MethodResult:
    _needs_events(ctx, "e2vid-apgem")
    query = Timed()
    ref, _ = e2vid_apgem_features(ctx, "reference")
    qry, qt = e2vid_apgem_features(ctx, "query")
    query.merge(qt)
    sim = (ref @ qry.T).astype(np.float32)
    info = {"similarity": "dot product of whitened AP-GeM descriptors of E2VID frames",
            "e2vid_mode": "grayscale on the evaluation's window grid (see evaluation/reconstruction.py)",
            "stages_are": "query side only"}
    feats = {k: ctx.run.feature_report[k] for k in ("reference/e2vid-apgem", "query/e2vid-apgem")}
    return MethodResult(sim, query.totals(), per_window=dict(query.per_window), features=feats, info=info)


def method_apgem(ctx: EvalContext) -> MethodResult:
    """AP-GeM on a frames dataset's images (e.g. reconstructions made elsewhere)."""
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
    return MethodResult(sim, query.totals(), per_window=dict(query.per_window), info=info)


# e2vid-apgem+rerank comes from register_method's generic NAME+rerank row.
register_method("e2vid-apgem", method_e2vid_apgem,
                help="the paper's E2VID + AP-GeM baseline: E2VID reconstructions described by ResNet101-AP-GeM",
                models=("e2vid", "apgem"))
# No apgem+rerank row: the keypoint re-rank needs events (SuperEvent), which a frames dataset lacks.
register_method("apgem", method_apgem,
                help="ResNet101-AP-GeM on --dataset frames images (e.g. reconstructions made elsewhere), any size",
                models=("apgem",), rerank=False)
