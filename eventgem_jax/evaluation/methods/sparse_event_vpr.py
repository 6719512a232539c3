"""``sparse-event-vpr``: Fischer & Milford 2022 as Event-LAB runs it. Cityblock distance over
``--sparse-pixels`` salient pixels of the count frames (clipped at 10), sequence-matched over
``--sparse-seq-len`` windows, scored on Event-LAB's resized and row-dilated ground truth."""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from eventgem_jax.errors import EventGemError
from eventgem_jax.evaluation import baselines as B
from eventgem_jax.evaluation import datasets as D
from eventgem_jax.evaluation.context import EvalContext, MethodResult
from eventgem_jax.evaluation.latency_path import LatencyPath
from eventgem_jax.evaluation.methods.counts import count_frame_path, representation_seconds, timed_features
from eventgem_jax.evaluation.methods.metric_step import default_rows
from eventgem_jax.evaluation.methods.options import HotPixelOptions, Options, option
from eventgem_jax.evaluation.methods.registry import Method


@dataclasses.dataclass(frozen=True)
class SparseOptions(Options):
    GROUP, PREFIX, TITLE = "sparse", "sparse-", "sparse-event-vpr"

    pixels: int = option(150, "pixels (Event-LAB's)", positive=True)
    seq_len: int = option(10, "sequence length (Event-LAB's yaml; 1: single frames)", positive=True)
    radius: float | None = option(None, "pixel spacing (default 7 px, less where a small sensor cannot hold "
                                        "--sparse-pixels at 7 px)", positive=True)
    gt: str = option("eventlab", "score on Event-LAB's metrics-step ground truth (resized to the sequence matrix, "
                                 "dilated by --sparse-gt-rows rows) or on the run's, cropped",
                     choices=("eventlab", "run"))
    gt_rows: int | None = option(None, "--sparse-gt eventlab: dilation rows (default: the tolerance number, 70 "
                                       "outdoor / 3 indoor, as EventGeM sets Event-LAB's ground_truth_tolerance; "
                                       "0 with a ground-truth file)", minimum=0)


def _saliency_pixels(ctx: EvalContext, opts: SparseOptions):
    """Pass 1: the reference's mean clipped count per pixel (saliency), streamed; the chosen
    pixels, their spacing and the seconds spent."""
    clip, t_feat, total, n = B.SPARSE_BURST_CLIP, 0.0, None, 0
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
    pix, radius = B.choose_sparse_pixels(prob, shape=prob.shape, num_pixels=opts.pixels,
                                         radius=opts.radius or B.SPARSE_SUPPRESSION_RADIUS, seed=ctx.config.seed)
    return pix, radius, t_feat + time.perf_counter() - t0


def compute(ctx: EvalContext) -> MethodResult:
    D.check_count_frames(ctx.reference.traverse, ctx.query.traverse)
    opts, cfg, clip = ctx.options(SparseOptions), ctx.config, B.SPARSE_BURST_CLIP
    pix, radius, t_feat = _saliency_pixels(ctx, opts)
    # Pass 2: read the chosen pixels in both traverses.
    ctx.reference.stage_seconds.pop("representations", None)  # Hz counts one reference pass

    def gather(b):
        return np.minimum(b, clip)[:, pix[:, 0], pix[:, 1]]

    rv, t_r = timed_features(ctx.reference, gather)
    qv, t_q = timed_features(ctx.query, gather)
    t0 = time.perf_counter()
    L = opts.seq_len
    if L > min(len(rv), len(qv)):
        raise EventGemError(f"--sparse-seq-len {L} is longer than the traverses ({len(rv)} x {len(qv)} windows)")
    dist = -B.pairwise_neg_l1(rv, qv)  # cityblock
    seq = np.asarray(B.sequence_distances(dist, seq_len=L)) if L > 1 else dist
    # The (R - L + 1, Q - L + 1) matrix sits at the top left of the (R, Q) one (entry (i, j): the
    # sequences starting at reference i and query j); the other rows rank below every reference
    # and the other queries have no true reference in the scoring ground truth (dropped).
    sim = np.full(dist.shape, -float(seq.max()) - 1.0, np.float32)
    sim[:seq.shape[0], :seq.shape[1]] = -seq
    stages = {"representations": representation_seconds(ctx), "features": t_feat + t_r + t_q,
              "matching": time.perf_counter() - t0}
    rows = default_rows(ctx, opts.gt_rows)

    def scoring_gt(gt):
        g = B.eventlab_metric_gt(gt, seq.shape, rows) if opts.gt == "eventlab" else \
            np.asarray(gt, bool)[:seq.shape[0], :seq.shape[1]]
        out = np.zeros(np.shape(gt), bool)
        out[:seq.shape[0], :seq.shape[1]] = g
        return out, {"rule": opts.gt, "dilation_rows": rows if opts.gt == "eventlab" else 0,
                     "scored_shape": list(seq.shape), "num_matches": int(g.sum())}

    info = {"num_pixels": opts.pixels, "seed": cfg.seed, "radius": radius, "clip": clip, "seq_len": L,
            "pixels_yx": pix.tolist(),
            "similarity": "-(sum |a-b| over the pixels), averaged along the L-window diagonal (sequence "
                          "matching); the (R-L+1, Q-L+1) matrix at the top left"}
    return MethodResult(sim, stages, info=info, recall_on=(None, scoring_gt), metric_shape=tuple(seq.shape),
                        matrices={"single_frame": -dist} if L > 1 else {})


def latency(ctx: EvalContext, res: MethodResult) -> LatencyPath:
    """The window's count frame at the chosen pixels, the cityblock distances to every reference,
    the best (the single-frame match; the sequence matching over the last windows, O(R L)
    additions, is not timed)."""
    pix, clip = np.asarray(res.info["pixels_yx"]), res.info["clip"]
    ref = np.concatenate([np.minimum(b, clip)[:, pix[:, 0], pix[:, 1]] for b in ctx.reference.count_batches()])

    def score(counts):
        return B.pairwise_neg_l1(ref, np.minimum(counts, clip)[pix[:, 0], pix[:, 1]][None])[:, 0]

    why = "the path times the single-frame match; the evaluation's is sequence-matched"
    return count_frame_path(ctx, score, not_comparable=why if res.info.get("seq_len", 1) > 1 else None)


METHOD = Method(name="sparse-event-vpr", label="Sparse-Event-VPR",
                help="Fischer & Milford 2022 as Event-LAB runs it: cityblock over --sparse-pixels (150) salient "
                     "pixels, clipped at 10, sequence-matched over --sparse-seq-len (10) windows, scored on "
                     "Event-LAB's resized and row-dilated ground truth (--sparse-gt)",
                compute=compute, options=(SparseOptions, HotPixelOptions), latency=latency, inputs="any")
