"""The paper's baselines as ``eventgem evaluate`` methods (registered by
:mod:`eventgem_jax.evaluation.methods`): ``sad`` (this project's definition: neither EventGeM's code nor Event-LAB
defines one), ``sparse-event-vpr`` (as Event-LAB runs it), ``eventvlad`` (Event-LAB's EventVLAD:
denoiser, VGG16 + NetVLAD), ``e2vid-apgem`` (E2VID
reconstructions described by ResNet101-AP-GeM) and ``lens`` (LENS, trained on the reference
traverse or given with ``--lens-model``; its recall uses LENS's own protocol,
``MethodResult.recall_on``). Each also gets its ``NAME+rerank`` row from the registry.
"""

from __future__ import annotations

import dataclasses
import pathlib
import time

import numpy as np
from tqdm import tqdm

from eventgem_jax.errors import EventGemError
from eventgem_jax.evaluation import baselines as B
from eventgem_jax.evaluation import datasets as D
from eventgem_jax.evaluation.context import (
    EvalContext,
    MethodResult,
    TraverseData,
    cached_features,
    needs_events,
    stage_inputs,
)
from eventgem_jax.evaluation.pipeline import (
    EVENTVLAD_MODELS,
    Timed,
    eventvlad_descriptors,
)
from eventgem_jax.evaluation.reconstruction import VOXEL_SPEC, apgem_image_descriptors, e2vid_apgem_descriptors
from eventgem_jax.frames.build import EVENTVLAD_SPEC
from eventgem_jax.frames.lens_frames import frames_as_uint8, frames_from_counts, parse_origin
from eventgem_jax.frames.triplets import DenoiserInputSpec
from eventgem_jax.frames.windows import parse_size
from eventgem_jax.models import lens as lens_model
from eventgem_jax.provenance import cache_record
from eventgem_jax.stages import lens as lens_stage
from eventgem_jax.training.lens import LensTrainConfig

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
    needs_events(ctx, "e2vid-apgem")
    query = Timed()
    ref, _ = e2vid_apgem_features(ctx, "reference")
    qry, qt = e2vid_apgem_features(ctx, "query")
    query.merge(qt)
    sim = (ref @ qry.T).astype(np.float32)
    info = {"similarity": "dot product of whitened AP-GeM descriptors of E2VID frames",
            "e2vid_mode": "grayscale on the evaluation's window grid (see evaluation/reconstruction.py)",
            "stages_are": "query side only"}
    feats = {k: ctx.run.feature_report[k] for k in ("reference/e2vid-apgem", "query/e2vid-apgem")}
    return MethodResult(sim, query.totals(), per_window=dict(query.per_window), features=feats, info=info,
                        latency={"reference": ref})


# e2vid-apgem+rerank comes from register_method's generic NAME+rerank row.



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
                "train": tcfg.to_dict(), **lens_stage.architecture_defaults()}
    desc = {"model": "trained on the reference traverse", **settings}
    key = cache_record("lens-model", settings)[0][:24]
    folder = None if ctx.run.cache_root is None else pathlib.Path(ctx.run.cache_root) / "lens-models" / key
    if folder is not None and folder.is_dir():
        return lens_model.load(folder)[0], {**desc, "cache": str(folder)}, 0.0
    t0 = time.perf_counter()
    bar = None
    if not ctx.config.quiet:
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
                        info=info, recall_on=(seq, gt_fn), matrices={"sequence_matched": seq},
                        latency={"model": model})


def eventvlad_features(ctx: EvalContext, side: str):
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


def method_eventvlad(ctx: EvalContext) -> MethodResult:
    """Event-LAB's EventVLAD: similarity = q . r (its distance D = 1 - q . r) on the raw
    descriptors. Window j is described by the triplet (j - 1, j, j + 1), so each traverse's
    first and last window have no descriptor: as references they can never be retrieved (a
    similarity below every real one), as queries they are excluded from Recall@K and counted."""
    needs_events(ctx, "eventvlad")
    ref, _ = eventvlad_features(ctx, "reference")
    qry, qt = eventvlad_features(ctx, "query")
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
                        excluded_queries=excluded,
                        latency={"reference": ref["descriptors"], "reference_valid": ref["valid"]})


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
    return MethodResult(sim, query.totals(), per_window=dict(query.per_window), info=info,
                        latency={"reference": descs[0]})
