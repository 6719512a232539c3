"""The method registry of ``eventgem evaluate``.

A method is a callable ``fn(ctx: EvalContext) -> MethodResult`` returning a refs x queries
**similarity** (higher = more similar) and per-stage seconds, registered with
:func:`register_method` under a name together with the converted models it needs.

Registered here: EventGeM's network methods ``global``, ``superevent`` (the paper's:
brute-force cross-checked matching), ``superevent-inliers``, ``eventgem``, ``eventgem-d`` and
``global+depth``, whose per-traverse features go through
:func:`~eventgem_jax.evaluation.context.cached_features`. The paper's other baselines (``sad``,
``sparse-event-vpr``, ``eventvlad``, ``e2vid-apgem``, ``apgem`` (AP-GeM alone on a
``--dataset frames`` traverse's images), ``lens``) are written in
:mod:`eventgem_jax.evaluation.baseline_methods` and registered here, at the end, with the rest.

**"+rerank" rows.** The paper re-ranks every baseline's top-k with SuperEvent keypoints and
RANSAC, as EventGeM re-ranks its global shortlist. ``register_method(NAME, fn, ...)`` also
registers ``NAME+rerank`` (unless ``rerank=False``): it runs NAME (once per run: a method's
result is kept in the run's memo, ``RunContext.features[("method", NAME, reference, query)]``, so ``NAME`` and
``NAME+rerank`` in one run share it), takes distance = 1 - similarity, and applies
:func:`~eventgem_jax.evaluation.pipeline.eventgem_rank`'s keypoint re-rank to each query's
``--top-k`` shortlist (``distance - --rerank-alpha * inliers``; the SuperEvent keypoint sets
are the ones ``eventgem`` uses, shared through the same memo). Its stages are NAME's plus the
query side's keypoints and re-rank; it saves NAME's similarity as ``before_rerank``. A new
method needs nothing else for its +rerank row, only event traverses (keypoints are built
from events) and a similarity of the traverses' window counts. The network methods that
already re-rank (``eventgem``, ``eventgem-d``, ``superevent*``) and ``global`` (whose
re-rank is ``eventgem``) are registered with ``rerank=False``; ``global+depth`` is the
authors' depth-only re-rank (``--rerank_mode depth``) of the global shortlist. ``lens+rerank``
re-ranks LENS's spike-count similarity (R, Q) and, LENS's ``recall_on`` being on another matrix,
is scored on the window ground truth (no sequence matching, no dilation).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Callable

import jax
import numpy as np

from eventgem_jax.checkpoint import sha256_tree
from eventgem_jax.errors import EventGemError
from eventgem_jax.evaluation.baseline_methods import (
    method_apgem,
    method_e2vid_apgem,
    method_eventvlad,
    method_lens,
    method_sad,
    method_sparse,
)
from eventgem_jax.evaluation.context import EvalContext, MethodResult, cached_features, needs_events, stage_inputs
from eventgem_jax.evaluation.feature_cache import cache_key
from eventgem_jax.evaluation.pipeline import (
    EVENTVLAD_MODELS,
    RankConfig,
    Timed,
    depth_is_recurrent,
    depth_maps,
    eventgem_rank,
    global_descriptors,
    keypoint_sets,
)
from eventgem_jax.frames.build import GLOBAL_SPEC, KEYPOINT_SPEC, depth_spec
from eventgem_jax.rerank.matching import crosscheck_distances


@dataclasses.dataclass(frozen=True)
class Method:
    """A registered method: its function, ``--help`` line, the converted models it needs, and
    whether it keeps something in the feature cache without needing a converted model."""

    name: str
    fn: Callable[[EvalContext], MethodResult]
    help: str
    models: tuple[str, ...] = ()
    base: str | None = None  # NAME+rerank rows: NAME
    uses_cache: bool = False


METHODS: dict[str, Method] = {}
RERANK_SUFFIX = "+rerank"


def register_method(name: str, fn, *, help: str = "", models: tuple[str, ...] = (), rerank: bool = True,
                    uses_cache: bool = False) -> None:
    """Adds (or replaces) a method in :data:`METHODS`; with ``rerank``, also ``NAME+rerank``
    (module docstring). ``fn``'s result is computed at most once per run and shared.
    ``uses_cache``: the method keeps something in the feature cache without a converted model."""
    if name.endswith(RERANK_SUFFIX):
        raise EventGemError(f"method names may not end in {RERANK_SUFFIX!r} (that row is made by register_method)")
    METHODS[name] = Method(name=name, fn=_shared(name, fn), help=help, models=tuple(models), uses_cache=uses_cache)
    row = name + RERANK_SUFFIX
    METHODS.pop(row, None)
    if rerank:
        METHODS[row] = Method(name=row, fn=rerank_row(name),
                              help=f"{name}, its top --top-k re-ranked with SuperEvent keypoint inliers",
                              models=tuple(dict.fromkeys((*models, "superevent"))), base=name,
                              uses_cache=uses_cache)


def unregister_method(name: str) -> None:
    """Removes a method and its +rerank row."""
    METHODS.pop(name, None)
    METHODS.pop(name + RERANK_SUFFIX, None)


def _traverse_key(t) -> tuple:
    return (t.dataset, t.name, None if t.events_path is None else str(t.events_path))


def _shared(name, fn):
    """``fn`` computed at most once per run: its result (and the window counts it set) kept
    in the run's memo, so ``NAME`` and ``NAME+rerank`` share it."""

    def run(ctx: EvalContext) -> MethodResult:
        # One result per (method, reference, query): a run evaluates several queries.
        key = ("method", name, *(_traverse_key(td.traverse) for td in (ctx.reference, ctx.query)))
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


# --------------------------------------------------------------------------- the network methods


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
    """Depth AnyEvent depth maps of one side: (n, H, W) metres, :class:`Timed`.

    A recurrent model (RecDAv2) runs each traverse as one stream. With ``--depth-state
    reference`` (the default, the authors' ``prev_states``, set once) a query starts from the
    reference traverse's final state, so its cache entry is keyed by the reference's too;
    ``fresh`` starts every traverse from zeros."""
    maps, timer = _depth_stream(ctx, side)
    return maps[0], timer


def _depth_stream(ctx: EvalContext, side: str):
    """((depth maps, final state leaves or None), Timed) of one side."""
    td = getattr(ctx, side)
    w = ctx.run.weights["depthanyevent"]
    compat = None if ctx.config.tencode == "paper" else "eventgem-0.1.0"
    initial, extra = None, {}
    if side == "query" and ctx.config.depth_state == "reference" and depth_is_recurrent(w):
        (_, initial), _ = _depth_stream(ctx, "reference")
        extra = {"initial_state": "the reference's final state",
                 "reference_depth": cache_key({"stage": "depth", **_depth_inputs(ctx, "reference", compat, {})})}
    inputs = _depth_inputs(ctx, side, compat, extra)

    def compute(timer, cache, progress):
        final = []
        maps = depth_maps(td.traverse.open_events, w, window_kw=td.window_kw(hot_pixels=False), timer=timer,
                          compat=compat, mesh=ctx.run.mesh, cache=cache, progress=progress, initial_state=initial,
                          state_out=final)
        return maps, final[0]

    return cached_features(ctx, side, "depth", inputs, compute)


def _depth_inputs(ctx, side, compat, extra) -> dict:
    return stage_inputs(ctx, side, ("depthanyevent",), depth_spec(compat), hot_pixels=False, **extra)


def rank_config(ctx: EvalContext) -> RankConfig:
    """The keypoint / depth re-rank settings of the run's options."""
    c = ctx.config
    return RankConfig(top_k=c.top_k, hypotheses=c.ransac_hypotheses, seed=c.seed, alpha=c.rerank_alpha)


def bf_distance_matrix(kp_ref, kp_qry, *, timer: Timed | None = None, empty: float = 1.0) -> np.ndarray:
    """(R, Q) SuperEvent-alone distances: :func:`~eventgem_jax.rerank.matching.crosscheck_distances`
    of every query against every reference (the references on the device once); each query's
    seconds go to ``timer``'s ``matching`` stage."""
    t0 = time.perf_counter()
    dr, vr = jax.device_put(kp_ref.descriptors), jax.device_put(kp_ref.valid)
    jax.block_until_ready((dr, vr))
    n_q = len(kp_qry.valid)
    if timer is not None:
        timer.add("matching", time.perf_counter() - t0, (0, n_q))
    out = np.empty((len(kp_ref.valid), n_q), np.float32)
    for j in range(n_q):
        t0 = time.perf_counter()
        out[:, j] = np.asarray(crosscheck_distances(kp_qry.descriptors[j], kp_qry.valid[j], dr, vr, empty=empty)[0])
        if timer is not None:
            timer.add("matching", time.perf_counter() - t0, (j, j + 1))
    return out


def _check_same_count(name, a, b, what):
    if len(a) != len(b):
        raise EventGemError(f"--method {name}: {len(a)} {what} windows but {len(b)} global windows; "
                            f"the representations disagree on the window count")


def _model_method(name):
    def run(ctx: EvalContext) -> MethodResult:
        needs_events(ctx, name)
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
            # The paper's SuperEvent alone: OpenCV brute-force cross-checked matching of every
            # query against every reference, distance = mean L2 of the matches (stream.py).
            kr, _ = keypoint_features(ctx, "reference")
            kq, qt = keypoint_features(ctx, "query")
            add(qt, "keypoints")
            dist = bf_distance_matrix(kr, kq, timer=query)
            return result(-dist, info={"similarity": "-(mean L2 distance of the cross-checked descriptor matches; "
                                                     "1 without any), cv2.BFMatcher(NORM_L2, crossCheck=True)"})
        if name == "superevent-inliers":
            # Every query against every reference by homography inliers (this project's variant).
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
        if name in ("eventgem-d", "global+depth"):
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
        if dp["depth_ref"] is not None:
            rec = depth_is_recurrent(ctx.run.weights["depthanyevent"])
            info["depth_initial_state"] = ("feed-forward model: none" if not rec else
                                           "the reference's final state" if ctx.config.depth_state == "reference"
                                           else "zeros")
        if dp["depth_ref"] is not None:
            info["tencode"] = ctx.config.tencode
        examples = {"depth": dp} if dp["depth_ref"] is not None else \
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
        needs_events(ctx, name)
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
                            recall_on=res.recall_on if res.recall_on and res.recall_on[0] is None else None,
                            examples={"keypoints": dict(sim=sim, kp_ref=kr, kp_qry=kq, config=cfg)},
                            excluded_queries=res.excluded_queries, latency=res.latency)

    return run


# --------------------------------------------------------------------------- the registry's contents

register_method("global", _model_method("global"), help="ECDPT ViT-S/16 + GeM, cosine similarity",
                models=("ecdpt",), rerank=False)
register_method("superevent", _model_method("superevent"),
                help="the paper's SuperEvent alone: every query x every reference, OpenCV brute-force "
                     "cross-checked L2 matches, distance = their mean L2 (EventGeM's stream.py)",
                models=("superevent",), rerank=False)
register_method("superevent-inliers", _model_method("superevent-inliers"),
                help="SuperEvent keypoints matched query x every reference by homography inliers (this project's)",
                models=("superevent",), rerank=False)
register_method("eventgem", _model_method("eventgem"), help="global + keypoint re-rank of the top-k",
                models=("ecdpt", "superevent"), rerank=False)
register_method("eventgem-d", _model_method("eventgem-d"), help="eventgem + depth SSIM re-rank",
                models=("ecdpt", "superevent", "depthanyevent"), rerank=False)
register_method("global+depth", _model_method("global+depth"),
                help="global + depth SSIM re-rank of the top-k, no keypoints (the authors' --rerank_mode depth)",
                models=("ecdpt", "depthanyevent"), rerank=False)

register_method("sad", method_sad,
                help="sum of absolute differences of normalised, downsampled frames (this project's definition: "
                     "neither EventGeM's code nor Event-LAB defines SAD)")
register_method("sparse-event-vpr", method_sparse,
                help="Fischer & Milford 2022 as Event-LAB runs it: cityblock over --sparse-pixels (150) salient "
                     "pixels, clipped at 10, sequence-matched over --sparse-seq-len (10) windows, scored on "
                     "Event-LAB's resized and row-dilated ground truth (--sparse-gt)")

register_method("eventvlad", method_eventvlad, models=EVENTVLAD_MODELS,
                help="Event-LAB's EventVLAD baseline: polarity-frame triplets -> denoiser -> VGG16 fc8 -> NetVLAD, "
                     "1 - dot distance (windows of --window-ms: Event-LAB's config.yaml default is 100 ms, the "
                     "paper's places 50 ms)")
register_method("e2vid-apgem", method_e2vid_apgem,
                help="the paper's E2VID + AP-GeM baseline: E2VID reconstructions described by ResNet101-AP-GeM",
                models=("e2vid", "apgem"))
# No apgem+rerank row: the keypoint re-rank needs events (SuperEvent), which a frames dataset lacks.
register_method("apgem", method_apgem,
                help="ResNet101-AP-GeM on --dataset frames images (e.g. reconstructions made elsewhere), any size",
                models=("apgem",), rerank=False)

register_method("lens", method_lens,
                help="LENS spiking network (Hines et al. 2025): trained on the reference (or --lens-model), "
                     "spike-count similarity, sequence matching", uses_cache=True)
