"""``e2vid-apgem``: the paper's E2VID + AP-GeM baseline. E2VID reconstructions described by
ResNet101-AP-GeM; similarity = the dot product of the whitened descriptors.

Which frames (``--e2vid-frames``):

``grid`` (default)
    One grayscale pass a window on the evaluation's window grid, so descriptor i belongs to
    ground-truth window i (:func:`~eventgem_jax.pipeline.e2vid_apgem.e2vid_apgem_descriptors`).
``event-lab``
    What the paper's row ran, and exactly the frames of ``eventgem reconstruct --compat
    event-lab``: Event-LAB's ``datasets/format_data.py::E2VIDReconstructor`` exports the whole
    recording from its first event and runs rpg_e2vid's ``run_reconstruction.py --window_duration
    50 --fixed_duration --auto_hdr --color --hot_pixels_file FILE`` (its fixed-duration reader,
    the colour passes and LAB merge; the dataset's hot-pixel file is applied by E2VID, as
    ``datasets/dataloader.py`` hands reconstruction the file's path), one descriptor a frame
    (:func:`~eventgem_jax.pipeline.e2vid_apgem.e2vid_apgem_eventlab_descriptors`).

    **Which frame belongs to which place.** The reader makes m frames (drifting edges, the
    trailing partial window dropped), not the grid's n. Event-LAB never places a frame in time:
    ``baselines/vprmethods.py`` lists the PNGs in ``reconstruction/`` by their cumulative event
    count, AP-GeM describes them in that order, and ``EventBaselineLab.run_metrics`` resizes the
    ground truth nearest-neighbour to the (m_ref, m_qry) matrix (``skimage`` ``resize(order=0)``)
    and dilates it by ``ground_truth_tolerance`` rows. So frame j is the ground-truth row that
    resize assigns it: a proportional mapping. Recall@K is scored that way, on the (m_ref, m_qry)
    matrix (``MethodResult.recall_on``; the metric step's ground truth is the run's, resized from
    the grid); the (n_ref, n_qry) similarity the run records (predictions, ``+rerank``, the
    batch-1 check) is that matrix resized nearest-neighbour to the grid, the same proportional
    mapping read the other way. Event-LAB's ``filter_places_sec`` time filter
    (``utils/functional.py::_apply_time_filter_to_files`` on E2VID's ``timestamps.txt``) is not
    applied: the authors' run kept it effectively off (see ``lens``), and any gap <= 50 ms keeps
    every E2VID frame (their window ends are > 50 ms apart).
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from eventgem_jax.evaluation.context import EvalContext, MethodResult, cached_features, stage_inputs
from eventgem_jax.evaluation.groundtruth import nearest_resize_index
from eventgem_jax.evaluation.latency_path import LatencyPath, event_inputs, ranked, sensor_hw
from eventgem_jax.evaluation.methods import metric_step
from eventgem_jax.evaluation.methods.options import HotPixelOptions, Options, option
from eventgem_jax.evaluation.methods.registry import Method
from eventgem_jax.frames import voxel as V
from eventgem_jax.models import apgem, e2vid
from eventgem_jax.pipeline.e2vid_apgem import VOXEL_SPEC, e2vid_apgem_descriptors, e2vid_apgem_eventlab_descriptors
from eventgem_jax.pipeline.runners import Timed
from eventgem_jax.stages import e2vid as REC


@dataclasses.dataclass(frozen=True)
class E2VIDOptions(Options):
    GROUP, PREFIX, TITLE = "e2vid", "e2vid-", "e2vid-apgem's reconstructions"

    frames: str = option("grid", "grid: one grayscale pass a window on the evaluation's grid; event-lab: the frames of "
                                 "`reconstruct --compat event-lab` (E2VID's fixed-duration reader, colour passes, LAB "
                                 "merge), scored as Event-LAB scores them (the ground truth resized to the frames)",
                         choices=("grid", "event-lab"))


def _eventlab_features(ctx: EvalContext, side: str):
    """One side's Event-LAB frames -> ({"desc", "t_end_us", "event_end"}, :class:`Timed`)."""
    td = getattr(ctx, side)
    inputs = stage_inputs(ctx, side, ("e2vid", "apgem"), VOXEL_SPEC, hot_pixels=True, e2vid_frames="event-lab")
    end_us = None
    if td.max_windows is not None:  # read the events up to the grid's end
        start = td.traverse.offset_us
        if start is None:
            start = next(int(ev.t[0]) for ev in td.traverse.open_events().chunks() if len(ev))
        end_us = start + td.max_windows * td.window_us
    return cached_features(
        ctx, side, "e2vid-apgem-eventlab", inputs, lambda timer, cache, progress: e2vid_apgem_eventlab_descriptors(
            td.traverse.open_events, ctx.run.weights["e2vid"], ctx.run.weights["apgem"],
            window_ms=td.window_us / 1000.0, hot_pixels=td.hot_pixels, timer=timer,
            batch_size=min(ctx.config.batch_size, 8), end_us=end_us, cache=cache))


def features(ctx: EvalContext, side: str):
    """E2VID reconstructions -> AP-GeM descriptors of one side on the grid: (n, 2048), :class:`Timed`."""
    td = getattr(ctx, side)
    inputs = stage_inputs(ctx, side, ("e2vid", "apgem"), VOXEL_SPEC, hot_pixels=True)
    (desc, starts), timer = cached_features(
        ctx, side, "e2vid-apgem", inputs, lambda timer, cache, progress: e2vid_apgem_descriptors(
            td.traverse.open_events, ctx.run.weights["e2vid"], ctx.run.weights["apgem"],
            window_kw=td.window_kw(hot_pixels=True), timer=timer, batch_size=min(ctx.config.batch_size, 8),
            cache=cache, progress=progress))
    td.n, td.t_start_us = len(desc), starts
    return desc, timer


def _grid_sides(ctx: EvalContext) -> None:
    """Sets each side's grid windows (n, starts) from a histogram pass over its events: the
    rows the run's ground truth has when the frames are E2VID's own."""
    for td in (ctx.reference, ctx.query):
        for _ in td.count_batches():
            pass


def _compute_eventlab(ctx: EvalContext) -> MethodResult:
    ref, _ = _eventlab_features(ctx, "reference")
    qry, qt = _eventlab_features(ctx, "query")
    _grid_sides(ctx)
    own = (ref["desc"] @ qry["desc"].T).astype(np.float32)
    rows = nearest_resize_index(own.shape[0], ctx.reference.n)
    cols = nearest_resize_index(own.shape[1], ctx.query.n)
    sim = own[rows][:, cols]
    recall_on = None  # --metric-gt run: the recorded (grid) similarity against the run's ground truth
    if metric_step.uses_eventlab(ctx):
        rows_tol = metric_step.default_rows(ctx, ctx.options(metric_step.MetricStepOptions).gt_rows)
        recall_on = (own, metric_step.eventlab_scoring(own.shape, rows_tol))
    info = {"similarity": "dot product of whitened AP-GeM descriptors of E2VID frames",
            "e2vid_mode": "event-lab: the frames of `reconstruct --compat event-lab` (E2VID's fixed-duration "
                          "reader, colour passes, LAB merge), one descriptor a frame",
            "frames": {"reference": int(own.shape[0]), "query": int(own.shape[1])},
            "windows": {"reference": int(ctx.reference.n), "query": int(ctx.query.n)},
            "scored_matrix": ("the (reference frames, query frames) matrix against the ground truth resized "
                              "nearest-neighbour to it and dilated (Event-LAB's run_metrics)" if recall_on else
                              "the recorded similarity against the run's ground truth (--metric-gt run)"),
            "recorded_similarity": "the frames matrix resized nearest-neighbour to the windows",
            "stages_are": "query side only"}
    feats = {k: ctx.run.feature_report[k] for k in ("reference/e2vid-apgem-eventlab", "query/e2vid-apgem-eventlab")}
    grid_ref, grid_qry = ref["desc"][rows], qry["desc"][cols]
    return MethodResult(sim, qt.totals(), per_window=dict(qt.per_window), features=feats, info=info,
                        latency={"reference": grid_ref, "compat": "event-lab"}, recall_on=recall_on,
                        matrices={"frames_matrix": own},
                        descriptors={"kind": "e2vid-apgem-eventlab", "reference": grid_ref, "query": grid_qry})


def compute(ctx: EvalContext) -> MethodResult:
    if ctx.options(E2VIDOptions).frames == "event-lab":
        return _compute_eventlab(ctx)
    query = Timed()
    ref, _ = features(ctx, "reference")
    qry, qt = features(ctx, "query")
    query.merge(qt)
    sim = (ref @ qry.T).astype(np.float32)
    info = {"similarity": "dot product of whitened AP-GeM descriptors of E2VID frames",
            "e2vid_mode": "grid: grayscale on the evaluation's window grid (see pipeline/e2vid_apgem.py)",
            "stages_are": "query side only"}
    feats = {k: ctx.run.feature_report[k] for k in ("reference/e2vid-apgem", "query/e2vid-apgem")}
    return MethodResult(sim, query.totals(), per_window=dict(query.per_window), features=feats, info=info,
                        latency={"reference": ref}, recall_on=metric_step.recall_on(ctx, sim),
                        descriptors={"kind": "e2vid-apgem", "reference": ref, "query": qry})


def latency(ctx: EvalContext, res: MethodResult) -> LatencyPath:
    """The window's voxel grid, one E2VID step (its recurrent state carried from sampled window
    to sampled window, from zeros; ``--e2vid-frames event-lab``: the five colour passes and the
    LAB merge, the hot pixels zeroed in the grid as E2VID does), the frame's AP-GeM descriptor,
    the dot with every reference."""
    ref = res.latency["reference"]
    compat = res.latency.get("compat")
    model, _ = e2vid.load(ctx.run.weights["e2vid"])
    net, _ = apgem.load(ctx.run.weights["apgem"])
    h, w = sensor_hw(ctx)
    mask = None if compat is None else jax.numpy.asarray(V.hot_pixel_mask(ctx.query.hot_pixels, h, w))
    vox = jax.jit(lambda e: V.voxel_grid(e, height=h, width=w, hot_mask=mask)[None])
    state = [REC.initial_state(model, h, w, compat=compat)]

    def scores(inputs):
        out, state[0] = REC.reconstruct_voxels(model, vox(inputs["events"]), state[0], compat=compat)
        return ref @ apgem.describe(net, REC.frames_from_outputs(out))[0]

    return ranked(event_inputs, scores,
                  reset=lambda: state.__setitem__(0, REC.initial_state(model, h, w, compat=compat)))


METHOD = Method(name="e2vid-apgem", label="E2VID+AP-GeM",
                help="the paper's E2VID + AP-GeM baseline: E2VID reconstructions described by ResNet101-AP-GeM",
                compute=compute, models=("e2vid", "apgem"),
                options=(E2VIDOptions, metric_step.MetricStepOptions, HotPixelOptions), latency=latency)
