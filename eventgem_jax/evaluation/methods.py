"""The method registry of ``eventgem evaluate``.

A method is a callable ``fn(ctx: EvalContext) -> MethodResult`` returning a refs x queries
**similarity** (higher = more similar) and per-stage seconds, registered with
:func:`register_method` under a name together with the converted models it needs.

Shipped: ``lens`` (LENS, trained on the reference traverse or given with ``--lens-model``; its
recall uses LENS's own protocol, ``MethodResult.recall_on``), the weight-free baselines ``sad``
(this project's definition: neither EventGeM's code nor Event-LAB defines one) and
``sparse-event-vpr``, and the network methods ``global``, ``superevent`` (the paper's:
brute-force cross-checked matching), ``superevent-inliers``, ``eventgem``, ``eventgem-d``,
``global+depth`` and the E2VID + AP-GeM baseline ``e2vid-apgem``, whose per-traverse features go
through
:func:`~eventgem_jax.evaluation.context.cached_features`.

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
re-rank is ``eventgem``) are registered with ``rerank=False``; ``global+depth`` is the
authors' depth-only re-rank (``--rerank_mode depth``) of the global shortlist. ``lens+rerank``
re-ranks LENS's spike-count similarity (R, Q) and, LENS's ``recall_on`` being on another matrix,
is scored on the window ground truth (no sequence matching, no dilation).
"""

from __future__ import annotations

import dataclasses
import pathlib
import time
from typing import Callable

import jax
import numpy as np

from eventgem_jax.checkpoint import sha256_tree
from eventgem_jax.errors import EventGemError
from eventgem_jax.evaluation import baselines as B
from eventgem_jax.evaluation.context import EvalContext, TraverseData, cached_features, stage_inputs
from eventgem_jax.evaluation.feature_cache import array_sha256
from eventgem_jax.evaluation.pipeline import (
    RankConfig,
    Timed,
    depth_maps,
    eventgem_rank,
    global_descriptors,
    keypoint_sets,
)
from eventgem_jax.evaluation.reconstruction import VOXEL_SPEC, e2vid_apgem_descriptors
from eventgem_jax.frames.build import GLOBAL_SPEC, KEYPOINT_SPEC, depth_spec
from eventgem_jax.frames.lens_frames import frames_as_uint8, frames_from_counts, parse_origin
from eventgem_jax.frames.windows import parse_size
from eventgem_jax.models import lens as lens_model
from eventgem_jax.rerank.matching import crosscheck_distances
from eventgem_jax.stages import lens as lens_stage
from eventgem_jax.training.lens import LensTrainConfig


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
    recall_on: optional ``(similarity or None, gt_fn)``: the method's own evaluation protocol;
      Recall@K is computed on ``similarity`` (None: the method's ``similarity``) against
      ``gt_fn(gt)``, which returns the derived ground truth or (it, a description recorded in
      results.json). LENS: its sequence-matched matrix against the sliced, dilated ground truth;
      sparse-event-vpr: its own matrix against Event-LAB's metrics-step ground truth.
    """

    similarity: np.ndarray
    stages: dict
    query_stages: tuple | None = None
    matrices: dict = dataclasses.field(default_factory=dict)
    info: dict = dataclasses.field(default_factory=dict)
    examples: dict = dataclasses.field(default_factory=dict)
    per_window: dict = dataclasses.field(default_factory=dict)
    features: dict = dataclasses.field(default_factory=dict)
    recall_on: tuple | None = None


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
    size = parse_size(ctx.config.sad_size, what="--sad-size")
    rf, t_rf = _timed_features(ctx.reference, lambda b: B.sad_features(b, size=size))
    qf, t_qf = _timed_features(ctx.query, lambda b: B.sad_features(b, size=size))
    t0 = time.perf_counter()
    sim = B.pairwise_neg_l1(rf, qf, mean=True)
    stages = {"representations": _representation_seconds(ctx), "features": t_rf + t_qf,
              "matching": time.perf_counter() - t0}
    return MethodResult(sim, stages, info={"size_hw": list(size), "similarity": "-mean |a-b| (SAD / pixels)"})


def method_sparse(ctx: EvalContext) -> MethodResult:
    c = ctx.config
    if c.sparse_radius is not None and not c.sparse_radius > 0:
        raise EventGemError(f"--sparse-radius must be positive, got {c.sparse_radius}")
    if c.sparse_gt_rows is not None and c.sparse_gt_rows < 0:
        raise EventGemError(f"--sparse-gt-rows must be >= 0, got {c.sparse_gt_rows}")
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
    cfg = ctx.config
    prob = B.saliency_probabilities((total / n)[None])
    pix, radius = B.choose_sparse_pixels(prob, shape=prob.shape, num_pixels=cfg.sparse_pixels,
                                         radius=cfg.sparse_radius or B.SPARSE_SUPPRESSION_RADIUS, seed=cfg.seed)
    t_feat += time.perf_counter() - t0
    # Pass 2: read the chosen pixels in both traverses.
    ctx.reference.stage_seconds.pop("representations", None)  # Hz counts one reference pass

    def gather(b):
        return np.minimum(b, clip)[:, pix[:, 0], pix[:, 1]]

    rv, t_r = _timed_features(ctx.reference, gather)
    qv, t_q = _timed_features(ctx.query, gather)
    t0 = time.perf_counter()
    L = cfg.sparse_seq_len
    if L > min(len(rv), len(qv)):
        raise EventGemError(f"--sparse-seq-len {L} is longer than the traverses ({len(rv)} x {len(qv)} windows)")
    dist = -B.pairwise_neg_l1(rv, qv)  # cityblock
    seq = np.asarray(B.sequence_distances(dist, seq_len=L)) if L > 1 else dist
    # The (R - L + 1, Q - L + 1) matrix sits at the top left of the (R, Q) one (entry (i, j): the
    # sequences starting at reference i and query j); the other rows rank below every reference
    # and the other queries have no true reference in the scoring ground truth (dropped).
    sim = np.full(dist.shape, -float(seq.max()) - 1.0, np.float32)
    sim[:seq.shape[0], :seq.shape[1]] = -seq
    stages = {"representations": _representation_seconds(ctx), "features": t_feat + t_r + t_q,
              "matching": time.perf_counter() - t0}
    from_file = ctx.reference.traverse.frames is not None or cfg.gt is not None
    rows = cfg.sparse_gt_rows
    if rows is None:  # EventGeM sets Event-LAB's ground_truth_tolerance to its 70 / 3 (m), used as rows
        rows = 0 if from_file else int(cfg.tolerance_m if cfg.tolerance_m is not None
                                       else ctx.reference.traverse.default_tolerance_m)

    def scoring_gt(gt):
        g = B.eventlab_metric_gt(gt, seq.shape, rows) if cfg.sparse_gt == "eventlab" else \
            np.asarray(gt, bool)[:seq.shape[0], :seq.shape[1]]
        out = np.zeros(np.shape(gt), bool)
        out[:seq.shape[0], :seq.shape[1]] = g
        return out, {"rule": cfg.sparse_gt, "dilation_rows": rows if cfg.sparse_gt == "eventlab" else 0,
                     "scored_shape": list(seq.shape), "num_matches": int(g.sum())}

    info = {"num_pixels": cfg.sparse_pixels, "seed": cfg.seed, "radius": radius, "clip": clip, "seq_len": L,
            "pixels_yx": pix.tolist(),
            "similarity": "-(sum |a-b| over the pixels), averaged along the L-window diagonal (sequence "
                          "matching); the (R-L+1, Q-L+1) matrix at the top left"}
    return MethodResult(sim, stages, info=info, recall_on=(None, scoring_gt),
                        matrices={"single_frame": -dist} if L > 1 else {})


# --------------------------------------------------------------------------- the network methods


def _needs_events(ctx, name):
    if ctx.reference.traverse.frames is not None or ctx.query.traverse.frames is not None:
        raise EventGemError(f"--method {name} needs event traverses: a frames dataset holds ready count frames, "
                            f"not the events its representations are built from")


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
                            recall_on=res.recall_on if res.recall_on and res.recall_on[0] is None else None,
                            examples={"keypoints": dict(sim=sim, kp_ref=kr, kp_qry=kq, config=cfg)})

    return run


# --------------------------------------------------------------------------- the registry's contents

register_method("sad", method_sad,
                help="sum of absolute differences of normalised, downsampled frames (this project's definition: "
                     "neither EventGeM's code nor Event-LAB defines SAD)")
register_method("sparse-event-vpr", method_sparse,
                help="Fischer & Milford 2022 as Event-LAB runs it: cityblock over --sparse-pixels (150) salient "
                     "pixels, clipped at 10, sequence-matched over --sparse-seq-len (10) windows, scored on "
                     "Event-LAB's resized and row-dilated ground truth (--sparse-gt)")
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


# e2vid-apgem+rerank comes from register_method's generic NAME+rerank row.
register_method("e2vid-apgem", method_e2vid_apgem,
                help="the paper's E2VID + AP-GeM baseline: E2VID reconstructions described by ResNet101-AP-GeM",
                models=("e2vid", "apgem"))


# --------------------------------------------------------------------------- LENS


def lens_frames_of(td: TraverseData, *, frame_size: int = 80, origin: str | None = None) -> np.ndarray:
    """A traverse's LENS frames (n, roi, roi) uint8: a frames dataset's images as they are, else
    event-count images of each window's region of interest (``origin`` "X,Y", default centred)."""
    if td.traverse.frames is not None:
        return frames_as_uint8(np.concatenate(list(td.count_batches())), what=f"traverse {td.traverse.name!r}")
    return frames_from_counts(td.count_batches(), roi=frame_size, origin=parse_origin(origin))


def lens_frames(ctx: EvalContext, side: str) -> tuple[np.ndarray, float]:
    """One side's LENS frames and the seconds spent building them."""
    t0 = time.perf_counter()
    frames = lens_frames_of(getattr(ctx, side), frame_size=ctx.config.lens_frame_size, origin=ctx.config.lens_origin)
    return frames, time.perf_counter() - t0


def _lens_model(ctx: EvalContext, ref_frames: np.ndarray):
    """(model, description, training seconds): --lens-model, or one trained on the reference
    (kept in the feature cache under a key of the frames and every training setting)."""
    cfg = ctx.config
    if cfg.lens_model is not None:
        model, meta = lens_model.load(cfg.lens_model)
        lens_stage.check_fits(model.cfg, n_reference=len(ref_frames), roi=ref_frames.shape[1],
                              what=f"--lens-model {cfg.lens_model}")
        return model, {"model": str(cfg.lens_model), "source": meta.get("source")}, 0.0
    tcfg = LensTrainConfig(epochs_feature=cfg.lens_epochs, epochs_output=cfg.lens_epochs)
    settings = {"frames_sha256": lens_stage.frames_sha256(ref_frames), "seed": cfg.lens_seed, "timebin": cfg.lens_timebin,
                "train": tcfg.to_dict(), "dims": 10, "feature_multiplier": 2.0}
    desc = {"model": "trained on the reference traverse", **settings}
    key = array_sha256(np.frombuffer(repr(sorted(settings.items())).encode(), np.uint8))[:24]
    folder = None if ctx.run.cache_root is None else pathlib.Path(ctx.run.cache_root) / "lens-models" / key
    if folder is not None and folder.is_dir():
        return lens_model.load(folder)[0], {**desc, "cache": str(folder)}, 0.0
    t0 = time.perf_counter()
    bar = None
    if not ctx.config.quiet:
        from tqdm import tqdm

        bar = tqdm(total=len(ref_frames) * 2 * cfg.lens_epochs, unit="step", desc="train LENS", leave=False)
    model = lens_stage.train_model(ref_frames, seed=cfg.lens_seed, tcfg=tcfg, timebin=cfg.lens_timebin,
                                   progress=None if bar is None else bar.update)
    if bar is not None:
        bar.close()
    seconds = time.perf_counter() - t0
    if folder is not None:
        lens_stage.save_model(folder, model, source=f"eventgem evaluate: LENS trained on {ctx.config.reference}",
                              source_sha256=settings["frames_sha256"], overwrite=True)
    return model, {**desc, "cache": None if folder is None else str(folder)}, seconds


def method_lens(ctx: EvalContext) -> MethodResult:
    cfg = ctx.config
    ref, t_ref = lens_frames(ctx, "reference")
    qry, t_qry = lens_frames(ctx, "query")
    if ref.shape[1:] != qry.shape[1:]:
        raise EventGemError(f"LENS frames differ in size: reference {ref.shape[1:]}, query {qry.shape[1:]}")
    model, desc, t_train = _lens_model(ctx, ref)
    model.cfg = dataclasses.replace(model.cfg, reset_state=cfg.lens_reset_state, timebin=cfg.lens_timebin)
    t0 = time.perf_counter()
    counts, _ = lens_model.run(model, qry)
    t_feat = time.perf_counter() - t0
    t0 = time.perf_counter()
    seq = np.asarray(lens_stage.sequence_match(counts, cfg.lens_sequence))
    t_match = time.perf_counter() - t0
    length, tol = cfg.lens_sequence, cfg.lens_tolerance

    def gt_fn(gt):
        return lens_stage.lens_ground_truth(gt, length, tol)

    info = {"similarity": "output spike counts (R, Q); Recall@K on the sequence-matched matrix "
                          f"(L = {length}) against the ground truth dilated by {tol} frames, as LENS's run_model.py",
            "lens": {**desc, "network": model.cfg.name, "timebin": model.cfg.timebin,
                     "reset_state": model.cfg.reset_state, "frame_size": int(ref.shape[1]),
                     "origin": cfg.lens_origin, "sequence_length": length, "gt_tolerance_frames": tol}}
    stages = {"representations": t_qry, "features": t_feat, "matching": t_match,
              "reference_representations": t_ref, "training": t_train}
    return MethodResult(counts.T.astype(np.float32), stages, query_stages=("representations", "features", "matching"),
                        info=info, recall_on=(seq, gt_fn), matrices={"sequence_matched": seq})


register_method("lens", method_lens,
                help="LENS spiking network (Hines et al. 2025): trained on the reference (or --lens-model), "
                     "spike-count similarity, sequence matching", uses_cache=True)
