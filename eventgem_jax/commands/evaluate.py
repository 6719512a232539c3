"""``eventgem evaluate``: a reference traverse against a query traverse, Recall@1/5/10 and reports.

Methods are looked up in :data:`METHODS` (name -> :class:`Method`). A method is a callable
``fn(ctx: EvalContext) -> MethodResult`` returning a refs x queries **similarity** (higher = more
similar) and per-stage seconds; register more with :func:`register_method`. This module ships
the two weight-free baselines, ``sad`` and ``sparse-event-vpr``.

Everything is written into a temporary folder next to ``--out`` and renamed into place at the
end, so an interrupted or failed run leaves nothing half-written; an existing ``--out`` is
refused unless ``--overwrite``. The files are listed in :data:`OUTPUTS` (the --help epilog)
and, for each run, in results.json's ``outputs``; the figures are drawn by
:mod:`eventgem_jax.plots`.

The EventGeM methods' per-traverse features (global descriptors, keypoints, depth) are also
cached on disk (``--cache``, :mod:`eventgem_jax.feature_cache`): chunk by chunk as they are
computed, under a key of everything they depend on, so a rerun reuses them and an interrupted
run resumes at its first missing window. Timings of cached features are the ones measured
when they were computed (stored with them), so Hz never counts a cache read as the method's
cost; results.json says, per traverse and stage, whether features were a cache hit, resumed,
or computed.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import platform
import sys
import time
from typing import Callable, Iterator

import numpy as np

from eventgem_jax import __version__
from eventgem_jax.errors import EventGemError
from eventgem_jax.fsutil import atomic_dir
from eventgem_jax.plots import (plot_distance_matrix, plot_recall_curves, plot_runtime_vs_recall,
                                write_example_figures)

NAME = "evaluate"
HELP = "evaluate place recognition: reference vs query traverse, Recall@1/5/10, runtime, plots"
DESCRIPTION = HELP + """

datasets (--dataset):
  brisbane   Brisbane-Event-VPR (ROOT/NAME/NAME.hdf5 + NAME_ground_truth.nmea + NAME_hot_pixels.txt,
             or the release file names); window offsets from the dataset table
  nsavp      NSAVP (ROOT/NAME_dvxplorer_left.h5 + NAME_applanix.h5)
  fast-slow  QCR Fast-and-Slow (ROOT/NAME/NAME.hdf5 in us + NAME_ground_truth.parquet), 3 m tolerance
  generic    --reference / --query are event files; --reference-pose / --query-pose CSVs
  frames     ROOT/NAME/*.png sorted by name; ground truth ROOT/GT.npy (refs x queries) or --gt

feature cache (global / eventgem / eventgem-d / superevent):
  features are stored per traverse and stage under --cache (default $EVENTGEM_CACHE, else
  ~/.cache/eventgem-jax/features), one file per compiled batch, keyed by the SHA-256 of: the
  stage, the code (package version + a hash of its sources, jax version), the weights' SHA-256,
  the --gem run, the representation settings, window length / offset / --max-windows, the
  hot-pixel list and the events file's path, size and mtime (its content is not hashed: that
  would cost a full read of the recording). Any change recomputes; a rerun of an interrupted
  evaluation resumes at the first missing window; a damaged chunk is recomputed. --batch-size
  and --devices are not in the key: features do not depend on them (measured on CPU: bit for
  bit, except feed-forward depth sharded over devices, within 5e-7 m).

runtime (results.json methods.NAME.stages): per stage total_s and mean / median / p95 ms over
  per-window samples (each window's share of the compiled batch or query batch that computed
  it); Hz = query windows / seconds of the query-side stages, as the paper measures it (raw
  events of a window to the final ranking; the reference bank is built offline).

methods (--method, repeatable): """

OUTPUTS = """\
outputs (in --out; results.json's "outputs" lists the files of the run with what each shows):
  results.json                 configuration, versions, ground truth, per-method Recall@K, Hz, stage times,
                               the example pairs drawn (inlier counts, SSIM) and the list of outputs
  results.md                   the R@1/5/10 and Hz table
  gt.npy                       (R, Q) bool ground truth, refs x queries
  similarity_METHOD.npy        (R, Q) float32 similarity, higher = more similar
  similarity_METHOD_STAGE.npy  eventgem / eventgem-d: the similarity before_rerank, after_keypoint_rerank
  distance_matrix_METHOD.png   distance image, ground truth in white, top-1 matches green / red
  recall_at_k.png              Recall@K against K, every method
  runtime_vs_recall.png        queries per second (log) against R@1, every method with a rate
  matches_METHOD.png           superevent / eventgem: example queries (the first 2 with a correct and the
                               first 2 with a wrong top-1) beside their top-1 reference, the MCTS images the
                               keypoints were found on, ratio-test matches: RANSAC inliers green, outliers red
  depth_METHOD.png             eventgem-d: example queries (the same rule) with their depth maps beside their
                               top-1 reference's, and the 28x28 thumbnails the depth re-rank's SSIM compares
"""


@dataclasses.dataclass
class TraverseData:
    """One side of the evaluation as a method sees it.

    ``count_batches()`` yields (n, H, W) float32 event-count frames (both polarities summed) in
    window order, re-reading the events each call (frames datasets: slices of the array); it
    adds the time it spends to ``stage_seconds["representations"]``.
    """

    traverse: object
    window_us: int
    max_windows: int | None
    hot_pixels: np.ndarray | None
    batch_size: int = 64
    n: int | None = None
    t_start_us: np.ndarray | None = None
    stage_seconds: dict = dataclasses.field(default_factory=dict)

    def count_batches(self) -> Iterator[np.ndarray]:
        t0 = time.perf_counter()
        frames = self.traverse.frames
        if frames is not None:
            stop = len(frames) if self.max_windows is None else min(len(frames), self.max_windows)
            self.n = stop
            for i in range(0, stop, self.batch_size):
                self._add(time.perf_counter() - t0)
                yield frames[i:min(i + self.batch_size, stop)]
                t0 = time.perf_counter()
            return
        from eventgem_jax.build import RepresentationSpec, iter_frames

        spec = RepresentationSpec(kind="histogram")
        n, starts = 0, []
        for b in iter_frames(self.traverse.open_events(), spec, window_us=self.window_us,
                             offset_us=self.traverse.offset_us, max_windows=self.max_windows,
                             hot_pixels=self.hot_pixels, batch_size=self.batch_size):
            counts = b.frames.sum(axis=-1)
            n += len(counts)
            starts.append(b.t_start_us)
            self._add(time.perf_counter() - t0)
            yield counts
            t0 = time.perf_counter()
        self.n = n
        self.t_start_us = np.concatenate(starts) if starts else np.zeros(0, np.int64)
        self._add(time.perf_counter() - t0)

    def _add(self, dt):
        self.stage_seconds["representations"] = self.stage_seconds.get("representations", 0.0) + dt


@dataclasses.dataclass
class EvalContext:
    """What a method receives: both traverses and the parsed command-line options."""

    reference: TraverseData
    query: TraverseData
    args: object


@dataclasses.dataclass
class MethodResult:
    """A method's output.

    similarity: (R, Q) float32 refs x queries, higher = more similar.
    stages: seconds per stage (e.g. {"representations": ..., "features": ..., "matching": ...}).
    query_stages: the stages whose time scales with the queries (used for Hz); default all.
    matrices: extra (R, Q) matrices to save, e.g. {"before_rerank": ...}.
    info: JSON-serialisable details recorded in results.json.
    examples: what the example figures need, not saved (``keypoints`` / ``depth``, see
      :func:`eventgem_jax.plots.write_example_figures`); empty: no example figures.
    per_window: optional ``{stage: per-query-window seconds}`` samples for the stage
      statistics (:class:`eventgem_jax.pipeline.Timed`); stages without them report totals only.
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
    name: str
    fn: Callable[[EvalContext], MethodResult]
    help: str
    needs_weights: bool = False


METHODS: dict[str, Method] = {}
CURVE_KS = (1, 2, 5, 10, 20, 50)  # Recall@K curve; 1, 5, 10 are the reported figures


def register_method(name: str, fn, *, help: str = "", needs_weights: bool = False) -> None:
    """Adds (or replaces) a method in :data:`METHODS`."""
    METHODS[name] = Method(name=name, fn=fn, help=help, needs_weights=needs_weights)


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


def _parse_size(text):
    try:
        w, h = (int(v) for v in str(text).lower().split("x"))
    except ValueError:
        raise EventGemError(f"--sad-size must look like 32x32 (width x height), got {text!r}") from None
    return (h, w)


def method_sad(ctx: EvalContext) -> MethodResult:
    from eventgem_jax.baselines import pairwise_neg_l1, sad_features

    size = _parse_size(ctx.args.sad_size)
    rf, t_rf = _timed_features(ctx.reference, lambda b: sad_features(b, size=size))
    qf, t_qf = _timed_features(ctx.query, lambda b: sad_features(b, size=size))
    t0 = time.perf_counter()
    sim = pairwise_neg_l1(rf, qf, mean=True)
    t_m = time.perf_counter() - t0
    stages = {"representations": ctx.reference.stage_seconds.get("representations", 0.0)
              + ctx.query.stage_seconds.get("representations", 0.0),
              "features": t_rf + t_qf, "matching": t_m}
    return MethodResult(sim, stages, info={"size_hw": list(size), "similarity": "-mean |a-b| (SAD / pixels)"})


def method_sparse(ctx: EvalContext) -> MethodResult:
    from eventgem_jax import baselines as B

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
    pix = B.select_sparse_pixels(prob, shape=prob.shape, num_pixels=ctx.args.sparse_pixels,
                                 radius=B.SPARSE_SUPPRESSION_RADIUS, seed=ctx.args.seed)
    t_feat += time.perf_counter() - t0
    # Pass 2: read the chosen pixels in both traverses.
    ctx.reference.stage_seconds.pop("representations", None)  # Hz counts one reference pass

    def gather(b):
        return np.minimum(b, clip)[:, pix[:, 0], pix[:, 1]]

    rv, t_r = _timed_features(ctx.reference, gather)
    qv, t_q = _timed_features(ctx.query, gather)
    t0 = time.perf_counter()
    sim = B.pairwise_neg_l1(rv, qv)
    t_m = time.perf_counter() - t0
    stages = {"representations": ctx.reference.stage_seconds.get("representations", 0.0)
              + ctx.query.stage_seconds.get("representations", 0.0),
              "features": t_feat + t_r + t_q, "matching": t_m}
    return MethodResult(sim, stages, info={"num_pixels": ctx.args.sparse_pixels, "seed": ctx.args.seed,
                                           "radius": B.SPARSE_SUPPRESSION_RADIUS, "clip": clip,
                                           "pixels_yx": pix.tolist(), "similarity": "-sum |a-b| over the pixels"})


register_method("sad", method_sad, help="sum of absolute differences of normalised, downsampled frames")
register_method("sparse-event-vpr", method_sparse,
                help="Fischer & Milford 2022: SAD over ~100 informative pixels chosen on the reference")


# --------------------------------------------------------------------------- the EventGeM methods


def _needs_events(ctx, name):
    if ctx.reference.traverse.frames is not None or ctx.query.traverse.frames is not None:
        raise EventGemError(f"--method {name} needs event traverses: a frames dataset holds ready count frames, "
                            f"not the events its representations are built from")


_TIMING_NOTE = {
    "hit": "seconds measured when the features were computed (stored in the cache), not the cache read",
    "computed": "seconds measured in this run",
    "disabled": "seconds measured in this run (--no-cache)",
}


def _cached(ctx, side, stage, inputs, fn):
    """Features of one traverse and stage, computed once per evaluate run and shared by the
    methods that need them (global descriptors serve global, eventgem and eventgem-d), and
    kept in the on-disk feature cache under a key of ``inputs``. ``fn(timer, cache, progress)``
    computes them. Returns (features, :class:`~eventgem_jax.pipeline.Timed`)."""
    memo = ctx.args._feature_cache
    key = (side, stage)
    if key not in memo:
        from eventgem_jax.feature_cache import StageCache
        from eventgem_jax.pipeline import Timed

        timer = Timed()
        sc = None if ctx.args._cache_root is None else StageCache(ctx.args._cache_root, stage, inputs)
        td = getattr(ctx, side)
        progress = None if ctx.args.quiet else f"{side} {td.traverse.name}: {stage}"
        memo[key] = (fn(timer, sc, progress), timer)
        rep = {"cache": "disabled"} if sc is None else sc.report()
        status = rep["cache"]
        rep["timing"] = _TIMING_NOTE.get(status) or (
            f"windows before {status.split()[-1]}: seconds measured when they were computed (stored in the "
            f"cache); the rest: measured in this run")
        ctx.args._feature_report[f"{side}/{stage}"] = rep
    return memo[key]


def _stage_inputs(ctx, side, models, spec, *, hot_pixels: bool, **extra) -> dict:
    """What a stage's features depend on: the feature cache key's inputs."""
    from eventgem_jax.deploy import weights_fingerprint
    from eventgem_jax.feature_cache import array_sha256, file_identity

    td = getattr(ctx, side)
    t = td.traverse
    fps = ctx.args._fingerprints
    for m in models:
        if m not in fps:
            fps.update(weights_fingerprint({m: ctx.args._weights[m]}))
    return {"weights": {m: fps[m] for m in models}, "representation": spec.describe(), "window_us": td.window_us,
            "offset_us": t.offset_us, "max_windows": td.max_windows,
            "hot_pixels_sha256": array_sha256(td.hot_pixels) if hot_pixels else None,
            "events": file_identity(t.events_path), "time_unit": t.time_unit,
            "sensor_hw": None if t.sensor_hw is None else list(t.sensor_hw), **extra}


def _window_kw(td, *, hot_pixels: bool):
    # Hot pixels are removed on the histogram path only, as Event-LAB / EventGeM do.
    return dict(window_us=td.window_us, offset_us=td.traverse.offset_us, max_windows=td.max_windows,
                hot_pixels=td.hot_pixels if hot_pixels else None)


def _global(ctx, side):
    from eventgem_jax.checkpoint import sha256_tree
    from eventgem_jax.pipeline import GLOBAL_SPEC, global_descriptors

    td = getattr(ctx, side)
    w = ctx.args._weights["ecdpt"]
    gem = getattr(ctx.args, "gem", None)
    inputs = _stage_inputs(ctx, side, ("ecdpt",), GLOBAL_SPEC, hot_pixels=True,
                           gem_run_sha256=None if gem is None else sha256_tree(gem))
    (desc, starts), timer = _cached(ctx, side, "global", inputs, lambda timer, cache, progress: global_descriptors(
        td.traverse.open_events, w, window_kw=_window_kw(td, hot_pixels=True), timer=timer,
        batch_size=ctx.args.batch_size, gem_dir=gem, mesh=ctx.args._mesh, cache=cache, progress=progress))
    td.n, td.t_start_us = len(desc), starts
    return desc, timer


def _keypoints(ctx, side):
    from eventgem_jax.pipeline import KEYPOINT_SPEC, keypoint_sets

    td = getattr(ctx, side)
    w = ctx.args._weights["superevent"]
    src = td.traverse.open_events()
    inputs = _stage_inputs(ctx, side, ("superevent",), KEYPOINT_SPEC, hot_pixels=False,
                           source_hw=[src.height, src.width])
    (kps, starts), timer = _cached(ctx, side, "keypoints", inputs, lambda timer, cache, progress: keypoint_sets(
        td.traverse.open_events, w, height=src.height, width=src.width,
        window_kw=_window_kw(td, hot_pixels=False), timer=timer, mesh=ctx.args._mesh, cache=cache,
        progress=progress))
    td.n, td.t_start_us = len(kps.valid), starts
    return kps, timer


def _depth(ctx, side):
    from eventgem_jax.pipeline import depth_maps, depth_spec

    td = getattr(ctx, side)
    w = ctx.args._weights["depthanyevent"]
    compat = None if ctx.args.tencode == "paper" else "eventgem-0.1.0"
    inputs = _stage_inputs(ctx, side, ("depthanyevent",), depth_spec(compat), hot_pixels=False)
    return _cached(ctx, side, "depth", inputs, lambda timer, cache, progress: depth_maps(
        td.traverse.open_events, w, window_kw=_window_kw(td, hot_pixels=False), timer=timer, compat=compat,
        mesh=ctx.args._mesh, cache=cache, progress=progress))


def _check_same_count(name, a, b, what):
    if len(a) != len(b):
        raise EventGemError(f"--method {name}: {len(a)} {what} windows but {len(b)} global windows; "
                            f"the representations disagree on the window count")


def _model_method(name):
    def run(ctx: EvalContext) -> MethodResult:
        from eventgem_jax.pipeline import RankConfig, Timed, eventgem_rank

        _needs_events(ctx, name)
        query = Timed()  # the query side: what Hz and the stage statistics measure
        used = []

        def add(timer, stage):
            query.merge(timer)
            used.append(stage)

        def result(sim, **kw):
            feats = {k: ctx.args._feature_report[k] for s in dict.fromkeys(used)
                     for k in (f"reference/{s}", f"query/{s}")}
            return MethodResult(sim, query.totals(), per_window=dict(query.per_window), features=feats, **kw)

        cfg = RankConfig(top_k=ctx.args.top_k, hypotheses=ctx.args.ransac_hypotheses, seed=ctx.args.seed)
        if name == "superevent":
            # The paper's SuperEvent baseline: every query matched against every reference.
            kr, _ = _keypoints(ctx, "reference")
            kq, qt = _keypoints(ctx, "query")
            add(qt, "keypoints")
            sim0 = np.zeros((len(kr.valid), len(kq.valid)), np.float32)
            cfg = dataclasses.replace(cfg, top_k=len(kr.valid))
            out = eventgem_rank(sim0, kr, kq, config=cfg, timer=query)
            return result(out["keypoints"], info={"similarity": "0.05 * homography inliers (all pairs)",
                                                  "ransac_hypotheses": cfg.hypotheses},
                          examples={"keypoints": dict(sim=sim0, kp_ref=kr, kp_qry=kq, config=cfg)})
        ref, _ = _global(ctx, "reference")
        qry, qt = _global(ctx, "query")
        add(qt, "global")
        sim = (ref @ qry.T).astype(np.float32)
        kp = dict(kp_ref=None, kp_qry=None)
        if name in ("eventgem", "eventgem-d"):
            kr, _ = _keypoints(ctx, "reference")
            kq, qt = _keypoints(ctx, "query")
            _check_same_count(name, kr.valid, ref, "keypoint")
            _check_same_count(name, kq.valid, qry, "keypoint")
            add(qt, "keypoints")
            kp = dict(kp_ref=kr, kp_qry=kq)
        dp = dict(depth_ref=None, depth_qry=None)
        if name == "eventgem-d":
            dr, _ = _depth(ctx, "reference")
            dq, qt = _depth(ctx, "query")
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
            info["tencode"] = ctx.args.tencode
        examples = {"depth": dp} if name == "eventgem-d" else \
            {"keypoints": dict(sim=sim, kp_ref=kr, kp_qry=kq, config=cfg)} if name == "eventgem" else {}
        return result(final, matrices=extra, info=info, examples=examples)

    return run


register_method("global", _model_method("global"), help="ECDPT ViT-S/16 + GeM, cosine similarity",
                needs_weights=True)
register_method("superevent", _model_method("superevent"),
                help="SuperEvent keypoints matched query x every reference (homography inliers)", needs_weights=True)
register_method("eventgem", _model_method("eventgem"), help="global + keypoint re-rank of the top-k",
                needs_weights=True)
register_method("eventgem-d", _model_method("eventgem-d"), help="eventgem + depth SSIM re-rank",
                needs_weights=True)

METHOD_MODELS = {"global": ("ecdpt",), "superevent": ("superevent",), "eventgem": ("ecdpt", "superevent"),
                 "eventgem-d": ("ecdpt", "superevent", "depthanyevent")}


# --------------------------------------------------------------------------- command line


def add_arguments(p) -> None:
    p.description = DESCRIPTION + ", ".join(METHODS)
    p.epilog = OUTPUTS
    p.add_argument("--dataset", required=True, choices=("brisbane", "nsavp", "fast-slow", "generic", "frames"))
    p.add_argument("--data-root", default=None, help="dataset folder (not for generic)")
    p.add_argument("--reference", required=True, help="reference traverse name (generic: event file)")
    p.add_argument("--query", required=True, help="query traverse name (generic: event file)")
    p.add_argument("--reference-pose", default=None, help="generic: reference pose CSV")
    p.add_argument("--query-pose", default=None, help="generic: query pose CSV")
    p.add_argument("--method", action="append", choices=tuple(METHODS), required=True,
                   help="method to run (repeatable)")
    p.add_argument("--window-ms", type=float, default=50.0, help="window length in ms (default 50)")
    p.add_argument("--max-windows", type=int, default=None, help="evaluate only the first N windows of each traverse")
    p.add_argument("--gt", default=None, help="ground-truth .npy (refs x queries) instead of the dataset's")
    p.add_argument("--gt-rule", choices=("eventlab", "radius", "eventgem-0.1.0"), default="eventlab",
                   help="eventlab: route percentage + tolerance along the reference route (default); "
                        "radius: within --tolerance-m of the query position; eventgem-0.1.0: Event-LAB's "
                        "virtual frames resized nearest-neighbour to the windows, as EventGeM 0.1.0 does")
    p.add_argument("--tolerance-m", type=float, default=None, help="default 70 outdoor, 3 indoor")
    p.add_argument("--align", choices=("pose-start", "absolute"), default="pose-start",
                   help="place windows on the pose clock from its first sample (Event-LAB, default) "
                        "or at their absolute times")
    p.add_argument("--hot-pixels", choices=("dataset", "none"), default="dataset",
                   help="remove the dataset's hot-pixel list (default) or nothing; recorded in results.json")
    p.add_argument("--weights", default=None, metavar="DIR",
                   help="converted weights: DIR/ecdpt, DIR/superevent, DIR/depthanyevent (as written by "
                        "'python -m weights_convert MODEL SRC DIR/MODEL')")
    p.add_argument("--gem", default=None, metavar="RUN_DIR",
                   help="global stage: use the p (and whitening) trained by train-gem in RUN_DIR")
    p.add_argument("--top-k", type=int, default=50, help="shortlist length for the re-ranks (default 50)")
    p.add_argument("--ransac-hypotheses", type=int, default=1000,
                   help="homography RANSAC samples per pair (default 1000; the authors' OpenCV call uses 100)")
    p.add_argument("--tencode", choices=("eventgem-0.1.0", "paper"), default="eventgem-0.1.0",
                   help="eventgem-d: the Tencode EventGeM 0.1.0 feeds its depth model (default; G is constant) "
                        "or the paper's equation")
    p.add_argument("--sad-size", default="32x32", help="SAD: size after downsampling, WxH (default 32x32)")
    p.add_argument("--sparse-pixels", type=int, default=100, help="sparse-event-vpr: pixels (default 100)")
    p.add_argument("--seed", type=int, default=0, help="sparse-event-vpr pixel draw seed (default 0)")
    p.add_argument("--batch-size", type=int, default=64,
                   help="windows per compiled call of the global stage (default 64; keypoints use 16, depth 8)")
    p.add_argument("--devices", default="all", metavar="all|N",
                   help="shard each batch's windows over all (default) or the first N devices (a 1-D mesh); "
                        "a recurrent depth model runs on one device")
    p.add_argument("--cache", default=None, metavar="DIR",
                   help="feature cache folder (default $EVENTGEM_CACHE, else ~/.cache/eventgem-jax/features)")
    p.add_argument("--no-cache", action="store_true", help="neither read nor write the feature cache")
    p.add_argument("--out", required=True, help="output folder (refused if it exists, unless --overwrite)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out folder")
    p.add_argument("--quiet", action="store_true", help="no summary or progress bars on stderr")


def _traverses(args):
    from eventgem_jax import datasets as D

    if args.dataset == "generic":
        if args.reference_pose and args.query_pose:
            return D.generic_traverse(args.reference, args.reference_pose), D.generic_traverse(args.query, args.query_pose)
        if args.gt is None:
            raise EventGemError("--dataset generic needs --reference-pose and --query-pose CSVs (or --gt)")
        return tuple(D.Traverse(dataset="generic", name=pathlib.Path(f).stem, events_path=pathlib.Path(f))
                     for f in (args.reference, args.query))
    if args.data_root is None:
        raise EventGemError(f"--dataset {args.dataset} needs --data-root")
    if args.dataset == "frames":
        pair = D.load_frames_traverse_pair(args.data_root, reference=args.reference, query=args.query, gt=args.gt)
        return pair.reference, pair.query, pair.gt
    return D.open_traverse(args.dataset, args.data_root, args.reference), D.open_traverse(args.dataset, args.data_root, args.query)


def _check_out(args) -> pathlib.Path:
    out = pathlib.Path(args.out)
    if out.exists() and not args.overwrite:
        raise EventGemError(f"output folder {out} exists (pass --overwrite to replace it)")
    if out.exists() and not out.is_dir():
        raise EventGemError(f"--out {out} exists and is not a folder")
    return out


def _ground_truth(args, ref, qry, n_ref, n_qry, window_s, ref_start_us, qry_start_us, frames_gt):
    from eventgem_jax.datasets import ground_truth
    from eventgem_jax.groundtruth import check_overlap

    if frames_gt is not None:
        g, info = frames_gt[:n_ref, :n_qry], {"rule": "file", "path": args.gt or "GT.npy"}
    elif args.gt is not None:
        try:
            g = np.load(args.gt, allow_pickle=False).astype(bool)
        except (OSError, ValueError) as exc:
            raise EventGemError(f"--gt {args.gt}: not a readable .npy array ({exc})") from None
        if g.shape[0] < n_ref or g.shape[1] < n_qry:
            raise EventGemError(f"--gt {args.gt} is {g.shape} but {n_ref} x {n_qry} windows were evaluated")
        g, info = g[:n_ref, :n_qry], {"rule": "file", "path": args.gt}
    else:
        kw = {}
        if args.align == "absolute":
            kw = dict(ref_origin_s=ref.offset_s if ref.offset_s is not None else ref_start_us / 1e6,
                      qry_origin_s=qry.offset_s if qry.offset_s is not None else qry_start_us / 1e6)
        tol = {"radius_m": args.tolerance_m} if args.gt_rule == "radius" else {"tol_m": args.tolerance_m}
        g, info = ground_truth(ref, qry, n_ref=n_ref, n_qry=n_qry, window_s=window_s, rule=args.gt_rule,
                               align=args.align, **tol, **kw)
        info = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in info.items() if k != "nearest_reference"}
    check_overlap(g)
    return g, info


def run(args) -> int:
    from eventgem_jax.metrics import recall_at_k
    from eventgem_jax.pipeline import stage_stats

    out = _check_out(args)
    if not args.window_ms > 0:
        raise EventGemError(f"--window-ms must be positive, got {args.window_ms}")
    if args.max_windows is not None and args.max_windows <= 0:
        raise EventGemError(f"--max-windows must be positive, got {args.max_windows}")
    if args.sparse_pixels <= 0:
        raise EventGemError(f"--sparse-pixels must be positive, got {args.sparse_pixels}")
    if args.top_k <= 0:
        raise EventGemError(f"--top-k must be positive, got {args.top_k}")
    if args.ransac_hypotheses <= 0:
        raise EventGemError(f"--ransac-hypotheses must be positive, got {args.ransac_hypotheses}")
    if args.batch_size <= 0:
        raise EventGemError(f"--batch-size must be positive, got {args.batch_size}")
    devices = getattr(args, "devices", "all")
    if str(devices) != "all" and not (str(devices).isdigit() and int(devices) > 0):
        raise EventGemError(f"--devices must be 'all' or a positive count, got {devices!r}")
    needed = [m for name in dict.fromkeys(args.method) for m in METHOD_MODELS.get(name, ())]
    if needed:
        from eventgem_jax.pipeline import weights_dirs

        args._weights = weights_dirs(args.weights, list(dict.fromkeys(needed)))
    args._feature_cache, args._feature_report, args._fingerprints = {}, {}, {}
    if needed:
        from eventgem_jax.feature_cache import default_root
        from eventgem_jax.retrieval import mesh_for

        args._mesh = mesh_for(0 if str(devices) == "all" else int(devices))
        args._cache_root = None if getattr(args, "no_cache", False) else pathlib.Path(
            getattr(args, "cache", None) or default_root())
    else:
        args._mesh = args._cache_root = None
    got = _traverses(args)
    frames_gt = got[2] if len(got) == 3 else None
    ref, qry = got[0], got[1]
    window_us = int(round(args.window_ms * 1000))

    def side(t):
        hp = t.hot_pixels() if args.hot_pixels == "dataset" and t.hot_pixels_path is not None else None
        return TraverseData(traverse=t, window_us=window_us, max_windows=args.max_windows, hot_pixels=hp,
                            batch_size=args.batch_size)

    results = {}
    matrices = {}
    examples = {}
    gt = gt_info = None
    for name in dict.fromkeys(args.method):
        method = METHODS[name]
        ctx = EvalContext(reference=side(ref), query=side(qry), args=args)
        t0 = time.perf_counter()
        res = method.fn(ctx)
        wall = time.perf_counter() - t0
        sim = np.asarray(res.similarity, np.float32)
        n_ref, n_qry = ctx.reference.n, ctx.query.n
        if sim.shape != (n_ref, n_qry):
            raise EventGemError(f"method {name} returned a {sim.shape} matrix for {n_ref} x {n_qry} windows")
        if gt is None:
            r0 = int(ctx.reference.t_start_us[0]) if ctx.reference.t_start_us is not None and n_ref else 0
            q0 = int(ctx.query.t_start_us[0]) if ctx.query.t_start_us is not None and n_qry else 0
            gt, gt_info = _ground_truth(args, ref, qry, n_ref, n_qry, args.window_ms / 1000, r0, q0, frames_gt)
        elif gt.shape != sim.shape:
            raise EventGemError(f"method {name} evaluated {sim.shape} windows but an earlier method {gt.shape}")
        rec = recall_at_k(sim, gt, ks=CURVE_KS)
        qstages = res.query_stages or tuple(res.stages)
        q_seconds = sum(res.stages[s] for s in qstages if s in res.stages)
        # Hz: queries per second of the stages that scale with the queries (for the baselines:
        # both traverses' representations + features + matching, i.e. an upper bound on cost).
        results[name] = {
            "recall_at": {str(k): rec["recall_at"][k] for k in (1, 5, 10)},
            "recall_curve": {str(k): v for k, v in rec["recall_at"].items()},
            "hits": {str(k): rec["hits"][k] for k in (1, 5, 10)},
            "ties_at_k": {str(k): rec["ties_at_k"][k] for k in (1, 5, 10)},
            "num_queries": rec["num_queries"], "num_evaluated": rec["num_evaluated"],
            "num_dropped": rec["num_dropped"],
            "hz": (n_qry / q_seconds) if q_seconds > 0 else None,
            "stages": {k: {**stage_stats(v, res.per_window.get(k)), "per_query_ms": 1000 * v / n_qry}
                       for k, v in res.stages.items()},
            "wall_s": wall,
            "info": res.info,
        }
        if res.features:
            results[name]["features"] = res.features
        matrices[name] = (sim, res.matrices)
        examples[name] = (sim, res.examples)
    config = {k: v for k, v in vars(args).items() if k != "func" and not k.startswith("_")}
    doc = {
        "eventgem_jax_version": __version__,
        "python": sys.version.split()[0], "platform": platform.platform(),
        "versions": _versions(),
        "config": config,
        "reference": {"name": ref.name, "dataset": ref.dataset, "windows": int(gt.shape[0]),
                      "events": str(ref.events_path) if ref.events_path else None, "offset_s": ref.offset_s,
                      "hot_pixels": str(ref.hot_pixels_path) if (ref.hot_pixels_path and args.hot_pixels == "dataset") else None},
        "query": {"name": qry.name, "dataset": qry.dataset, "windows": int(gt.shape[1]),
                  "events": str(qry.events_path) if qry.events_path else None, "offset_s": qry.offset_s,
                  "hot_pixels": str(qry.hot_pixels_path) if (qry.hot_pixels_path and args.hot_pixels == "dataset") else None},
        "ground_truth": gt_info,
        "recall_tie_rule": "stable descending sort: among equal similarities the lower reference index ranks first",
        "similarity_convention": "refs x queries, higher = more similar",
        "stage_statistics": "methods.NAME.stages.STAGE: total_s = seconds of the stage over the run's "
                            "windows; mean_ms / median_ms / p95_ms over per-window samples, each window's "
                            "share of the compiled batch (or re-rank query batch) that computed it (batch "
                            "seconds / windows in the batch; representations: summed over the representations "
                            "a window needs); samples = how many (0: the stage is timed as a whole, totals "
                            "only); per_query_ms = total_s / queries. EventGeM methods: query side only.",
        "feature_cache": {"dir": None if args._cache_root is None else str(args._cache_root),
                          "sharded_over_devices": 1 if args._mesh is None else int(args._mesh.devices.size)},
        "methods": results,
    }
    sources = {s: (t.open_events, _window_kw(side(t), hot_pixels=False)) for s, t in (("reference", ref), ("query", qry))}
    _write_outputs(out, doc, gt, matrices, overwrite=args.overwrite, examples=examples, sources=sources,
                   progress=not args.quiet)
    if not args.quiet:
        print(results_markdown(doc), file=sys.stderr)
        print(f"wrote {out}", file=sys.stderr)
    return 0


def _versions() -> dict:
    v = {}
    for mod in ("jax", "numpy", "h5py", "cv2", "matplotlib", "pyarrow"):
        try:
            v[mod] = __import__(mod).__version__
        except Exception:  # noqa: BLE001 - optional packages
            v[mod] = None
    return v


def results_markdown(doc) -> str:
    lines = [f"# {doc['reference']['name']} (reference) vs {doc['query']['name']} (query)", "",
             f"{doc['reference']['windows']} references x {doc['query']['windows']} queries; ground truth: "
             f"{doc['ground_truth'].get('rule')}", "",
             "| Method | R@1 | R@5 | R@10 | Hz |", "|---|---|---|---|---|"]
    for name, r in doc["methods"].items():
        ra = r["recall_at"]
        hz = "-" if r["hz"] is None else f"{r['hz']:.2f}"
        lines.append(f"| {name} | {ra['1']:.3f} | {ra['5']:.3f} | {ra['10']:.3f} | {hz} |")
    ties = {n: r["ties_at_k"] for n, r in doc["methods"].items() if any(r["ties_at_k"].values())}
    lines += ["", f"Ties: {doc['recall_tie_rule']}."]
    if ties:
        lines.append("Queries with a tie across the K-th position: " + "; ".join(
            f"{n} " + ", ".join(f"K={k}: {v}" for k, v in t.items()) for n, t in ties.items()))
    return "\n".join(lines) + "\n"


def _write_outputs(out: pathlib.Path, doc, gt, matrices, *, overwrite: bool, examples=None, sources=None,
                   progress: bool = False) -> None:
    """Writes every output file into a temporary folder, then renames it to ``out``.

    ``examples``: ``{method: (similarity, MethodResult.examples)}`` and ``sources`` the two
    traverses' (event source factory, keypoint-stage window keywords), for the example
    figures. ``doc["outputs"]`` lists every file written with what it shows, ``doc["examples"]``
    the example pairs drawn (with their inlier counts / SSIM).
    """
    with atomic_dir(out) as staging:
        tmp = pathlib.Path(staging)
        outputs = {"results.json": "configuration, versions, ground truth, per-method recall, Hz and stage times, "
                                   "the example pairs drawn (examples) and this list of outputs",
                   "results.md": "the R@1/5/10 and Hz table",
                   "gt.npy": "(R, Q) bool ground truth, refs x queries"}
        np.save(tmp / "gt.npy", gt)
        for name, (sim, extra) in matrices.items():
            np.save(tmp / f"similarity_{name}.npy", sim)
            outputs[f"similarity_{name}.npy"] = f"{name}: (R, Q) float32 similarity, higher = more similar"
            for k, m in extra.items():
                np.save(tmp / f"similarity_{name}_{k}.npy", np.asarray(m, np.float32))
                outputs[f"similarity_{name}_{k}.npy"] = f"{name}: the (R, Q) similarity {k.replace('_', ' ')}"
            plot_distance_matrix(tmp / f"distance_matrix_{name}.png", sim, gt, name)
            outputs[f"distance_matrix_{name}.png"] = (f"{name}: distance (-similarity) image, ground truth in white, "
                                                      f"top-1 matches green (correct) / red (wrong)")
        plot_recall_curves(tmp / "recall_at_k.png", doc)
        outputs["recall_at_k.png"] = "Recall@K against K for every method"
        plot_runtime_vs_recall(tmp / "runtime_vs_recall.png", doc)
        outputs["runtime_vs_recall.png"] = ("queries per second (log) against R@1, one point per method with a "
                                           "rate, the others named in a note")
        if examples and any(ex for _, ex in examples.values()):
            figs = write_example_figures(tmp, gt, examples, sources, progress=progress)
            outputs.update(figs["outputs"])
            doc["examples"] = figs["examples"]
        doc["outputs"] = outputs
        (tmp / "results.json").write_text(json.dumps(doc, indent=2, default=_json_default))
        (tmp / "results.md").write_text(results_markdown(doc))
        if out.exists() and not overwrite:
            raise EventGemError(f"output folder {out} appeared while running (pass --overwrite)")


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, pathlib.Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o)}")
