"""The derived ``NAME+rerank`` rows: the paper re-ranks every baseline's top-k with SuperEvent
keypoints and RANSAC, as EventGeM re-ranks its global shortlist.

A method registered with ``rerank=True`` gets a ``NAME+rerank`` row
(:func:`eventgem_jax.evaluation.methods.registry.register`): it runs NAME (once per run: its
result is memoised in ``RunContext.results``, so ``NAME`` and ``NAME+rerank`` in one run share
it), takes distance = 1 - similarity and applies :func:`~eventgem_jax.pipeline.runners.eventgem_rank`'s
keypoint re-rank to each query's shortlist (``distance - alpha * inliers``; the SuperEvent keypoint
sets are the ones ``eventgem`` uses, shared through the same memo).

Its settings are its own (:class:`BaselineRerankOptions`, ``--baseline-rerank-*``), not EventGeM's
(``--top-k`` / ``--rerank-alpha`` / ``--ransac``), so that one run gives each row the protocol the
paper ran: the defaults are the authors' baseline re-rank script (EventGeM 0.1.0
``eventgem/rerank.py``: top-k 100, weight 0.5 on the baseline's distance, ``cv2.findHomography``
with plain ``cv2.RANSAC`` at OpenCV's default 2000 iterations, threshold 5 px, Recall@K on the
ground truth resized nearest-neighbour to the matrix and not dilated), while EventGeM's rows keep
50 / 0.05 / USAC_FAST. The distance 1 - similarity is the baseline's own distance for EventVLAD
(Event-LAB's 1 - q . r) and, up to a constant, for Sparse-Event-VPR (cityblock); for LENS (spike
counts, a similarity) it is inferred.
Its stages are NAME's plus the query side's keypoints and re-rank; it saves NAME's similarity as
``before_rerank``. Its batch-1 path is NAME's path to its similarity column, the window's
keypoints and the re-rank of its top-k (none when NAME's path ranks without a column).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from eventgem_jax.errors import EventGemError
from eventgem_jax.evaluation.baselines import eventlab_metric_gt
from eventgem_jax.evaluation.context import EvalContext, MethodResult
from eventgem_jax.evaluation.latency_path import LatencyPath, NoBatchPath, device_keypoints, keypoints_fn, rerank_top1
from eventgem_jax.evaluation.methods.network import RANSAC_MODES, RANSAC_REFINE_ITERS, keypoint_features
from eventgem_jax.evaluation.methods.options import Options, option
from eventgem_jax.pipeline.runners import RankConfig, Timed, eventgem_rank
from eventgem_jax.rerank.matching import MATCH_FILTERS

RERANK_SUFFIX = "+rerank"


@dataclasses.dataclass(frozen=True)
class BaselineRerankOptions(Options):
    """The keypoint re-rank of every derived ``NAME+rerank`` row (module docstring)."""

    GROUP, PREFIX = "baseline_rerank", "baseline-rerank-"
    TITLE = "baseline re-rank (every NAME+rerank row; defaults: EventGeM 0.1.0's eventgem/rerank.py)"

    top_k: int = option(100, "shortlist length", positive=True)
    alpha: float = option(0.5, "weight: distance -= alpha * inliers", positive=True)
    ransac: str = option("ransac", "the homography RANSAC modelled: ransac (plain cv2.RANSAC, the authors' "
                                   "script) or usac-fast (EventGeM's call)", choices=RANSAC_MODES)
    hypotheses: int = option(2000, "RANSAC samples per pair (OpenCV's default maxIters for cv2.RANSAC)",
                             positive=True)
    match_filter: str = option("ratio", "keypoint matches: ratio (Lowe's test 0.8, the authors' script) or mutual "
                                        "(mutual nearest neighbours, EventGeM HEAD 0611d85)", choices=MATCH_FILTERS)
    gt: str = option("resized", "score on the ground truth resized nearest-neighbour to the base method's "
                                "matrix, not dilated (the authors' script), or on the base method's own rule",
                     choices=("resized", "base"))


def rank_config(ctx: EvalContext) -> RankConfig:
    """The re-rank settings of a ``NAME+rerank`` row and the run's seed."""
    o = ctx.options(BaselineRerankOptions)
    return RankConfig(top_k=o.top_k, alpha=o.alpha, hypotheses=o.hypotheses, seed=ctx.config.seed,
                      refine_iters=RANSAC_REFINE_ITERS[o.ransac], match_filter=o.match_filter)


def _scoring(res: MethodResult, opts: BaselineRerankOptions):
    """The row's ``recall_on``: with ``gt resized`` the run's ground truth, resized to the base's
    scored matrix (``res.metric_shape``, at the top left of the (R, Q) one) without dilation."""
    if opts.gt == "base":
        return res.recall_on if res.recall_on and res.recall_on[0] is None else None
    if res.metric_shape is None:
        return None
    shape = tuple(res.metric_shape)

    def gt_fn(gt):
        out = np.zeros(np.shape(gt), bool)
        out[:shape[0], :shape[1]] = eventlab_metric_gt(gt, shape, 0)
        return out, {"rule": "resized, not dilated (EventGeM 0.1.0 eventgem/rerank.py)", "scored_shape": list(shape)}

    return None, gt_fn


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


def _compute(base):
    name = base.name + RERANK_SUFFIX

    def compute(ctx: EvalContext) -> MethodResult:
        res = base.compute(dataclasses.replace(ctx, method=base.name))
        sim = np.asarray(res.similarity, np.float32)
        kr, _ = keypoint_features(ctx, "reference")
        kq, qt = keypoint_features(ctx, "query")
        if sim.shape != (len(kr.valid), len(kq.valid)):
            raise EventGemError(f"--method {name}: {base.name} gave a {sim.shape} similarity but the traverses have "
                                f"{len(kr.valid)} x {len(kq.valid)} keypoint windows")
        cfg = rank_config(ctx)
        timer = Timed()
        if "query/keypoints" not in res.features:  # a base on the same forward (superevent-gem) charged it
            timer.merge(qt)
        out = eventgem_rank(sim, kr, kq, config=cfg, timer=timer, cluster=ctx.run.cluster)
        stages, per_window = _add_stages(res, timer)
        report = ctx.run.feature_report
        feats = {**res.features, **{k: report[k] for k in ("reference/keypoints", "query/keypoints")}}
        query_stages = None if res.query_stages is None else tuple(dict.fromkeys((*res.query_stages, *timer.seconds)))
        opts = ctx.options(BaselineRerankOptions)
        info = {"base": base.name, "base_info": res.info, "top_k": cfg.top_k, "alpha": cfg.alpha,
                "ransac": opts.ransac, "ransac_hypotheses": cfg.hypotheses, "match_filter": cfg.match_filter,
                "ground_truth": opts.gt,
                "similarity": f"{base.name}'s similarity; shortlist entries 1 - (1 - similarity - alpha * inliers)"}
        return MethodResult(out["keypoints"], stages, query_stages=query_stages, matrices={"before_rerank": sim},
                            info=info, per_window=per_window, features=feats,
                            recall_on=_scoring(res, opts),
                            examples={"keypoints": dict(sim=sim, kp_ref=kr, kp_qry=kq, config=cfg)},
                            excluded_queries=res.excluded_queries, latency=res.latency,
                            descriptors=res.descriptors)

    return compute


def _latency(base):
    def make(ctx: EvalContext, res: MethodResult) -> LatencyPath:
        base_ctx = dataclasses.replace(ctx, method=base.name)
        path = base.latency(base_ctx, dataclasses.replace(res, info=res.info.get("base_info") or {}))
        if path.scores is None:
            raise NoBatchPath(f"{base.name}'s batch-1 path ranks without a similarity column to re-rank")
        refs = device_keypoints(keypoint_features(ctx, "reference")[0])
        keypoints = path.keypoints or keypoints_fn(ctx)  # the base's own forward's keypoints where it has them
        rank = rank_config(ctx)
        lag = -path.describes  # EventVLAD ranks the window before the arriving one
        held = [None]

        def rank_one(inputs):
            col = np.asarray(path.scores(inputs), np.float32)
            q = keypoints(inputs)  # the arriving window's: this window's re-rank, or (lag 1) the next one's
            if lag:
                q, held[0] = held[0], q
            return rerank_top1(rank, col, q, refs)

        hold = None
        if path.hold is not None:
            def hold(prev):
                path.hold(prev)
                if lag:  # the window the base ranks, its keypoints computed when it arrived
                    held[0] = keypoints(prev[-1])

        return dataclasses.replace(path, rank=rank_one, scores=None, hold=hold, keypoints=None)

    return make


def rerank_row(base):
    """The :class:`~eventgem_jax.evaluation.methods.registry.Method` ``BASE+rerank`` of a
    registered method ``base`` (module docstring)."""
    return dataclasses.replace(
        base, name=base.name + RERANK_SUFFIX, label=f"{base.label} + Re-rank",
        help=f"{base.name}, its top --top-k re-ranked with SuperEvent keypoint inliers",
        compute=_compute(base), models=tuple(dict.fromkeys((*base.models, "superevent"))),
        options=tuple(dict.fromkeys((*base.options, BaselineRerankOptions))),
        latency=None if base.latency is None else _latency(base), inputs="events", rerank=False, demo=False,
        base=base.name)
