"""``lens``: LENS (Hines et al. 2025), the spiking network, trained on the reference traverse
(kept in the feature cache) or given with ``--lens-model``; similarity = the output spike counts,
Recall@K on the sequence-matched matrix (``MethodResult.recall_on``), against Event-LAB's
metric-step ground truth on event traverses (:mod:`~eventgem_jax.evaluation.methods.metric_step`)
or the dilated one of LENS's ``run_model.py``. ``lens+rerank`` re-ranks the spike-count
similarity (R, Q) and is scored on the window ground truth.

Frames (``--lens-frames``): ``lens``, LENS v0.1.1's own tools (a square ``--lens-frame-size``
region, counts modulo 256, the authors' one-pixel shift); or ``event-lab``, as Event-LAB's
``baselines/lens.py`` writes them: each window's frame summed over polarity over the full sensor,
``np.clip(0, 255).astype(uint8)``, read by a LENS that takes ``--roi_dim W H`` (the sensor's) and
``--dims D D``. That LENS is newer than v0.1.1 and not readable here: its W x H subsampling is
inferred as v0.1.1's per axis (:func:`eventgem_jax.models.lens.subsample_index`), its noise as
v0.1.1's torch ``rand(timebin, H*W)``. The paper's settings (``eventgem paper``'s protocol):
``--lens-frames event-lab --lens-dims 28 --lens-timebin 1000 --lens-sequence 10
--lens-tolerance 0``; Event-LAB's ``filter_places_sec`` time filter is not applied (the authors'
Brisbane model holds 12,824 places against 12,828 windows: effectively off)."""

from __future__ import annotations

import dataclasses
import pathlib
import time

import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from eventgem_jax.errors import EventGemError
from eventgem_jax.evaluation.context import EvalContext, MethodResult, TraverseData
from eventgem_jax.evaluation.latency_path import LatencyPath, counts_fn, event_inputs, ranked, sensor_hw
from eventgem_jax.evaluation.methods import metric_step
from eventgem_jax.evaluation.methods.options import HotPixelOptions, Options, option
from eventgem_jax.evaluation.methods.registry import Method
from eventgem_jax.frames.lens_frames import (
    eventlab_frames,
    frames_as_uint8,
    frames_from_counts,
    lens_frame,
    parse_origin,
)
from eventgem_jax.models import lens as lens_model
from eventgem_jax.provenance import cache_record
from eventgem_jax.stages import lens as lens_stage
from eventgem_jax.training import lens as lens_training


@dataclasses.dataclass(frozen=True)
class LensOptions(Options):
    GROUP, PREFIX, TITLE = "lens", "lens-", "lens"

    model: str | None = option(None, "a converted or train-lens model (default: train one on the reference, "
                                     "cached)", metavar="DIR")
    frames: str = option("lens", "event datasets: LENS frames as LENS v0.1.1's tools build them (a square region, "
                                 "counts mod 256) or as Event-LAB does (the full sensor, clipped to 0-255)",
                         choices=("lens", "event-lab"))
    dims: int = option(10, "input side: the frame is subsampled to dims x dims (Event-LAB's lens.yaml: 28)",
                       positive=True)
    frame_size: int = option(80, "--lens-frames lens: side of the square region counted into LENS frames",
                             positive=True)
    origin: str | None = option(None, "event datasets: top-left pixel of that region (default: centred; the Speck "
                                      "set-up: 23,0)", metavar="X,Y")
    timebin: int = option(250, "simulation steps per frame", positive=True)
    sequence: int = option(2, "sequence-matching length", positive=True)
    tolerance: int = option(3, "ground-truth dilation in frames", minimum=0)
    reset_state: bool = option(False, "reset the membranes for every query frame (the authors carry them across)")
    seed: int = option(0, "seed of LENS's initial state and sample order")
    epochs: int = option(128, "LENS training epochs per layer", positive=True)

    def check(self) -> None:
        super().check()
        parse_origin(self.origin)


def lens_frames_of(td: TraverseData, *, frame_size: int = 80, origin: str | None = None,
                   frames: str = "lens") -> np.ndarray:
    """A traverse's LENS frames uint8: a frames dataset's images as they are (n, roi, roi), else
    event-count images of each window: ``frames`` "lens", the region of interest (n, roi, roi)
    (``origin`` "X,Y", default centred); "event-lab", the full sensor (n, H, W) clipped to 0-255."""
    if td.traverse.frames is not None:
        return frames_as_uint8(np.concatenate(list(td.count_batches())), what=f"traverse {td.traverse.name!r}")
    if frames == "event-lab":
        return eventlab_frames(td.count_batches())
    return frames_from_counts(td.count_batches(), roi=frame_size, origin=parse_origin(origin))


def _frames(ctx: EvalContext, side: str) -> tuple[np.ndarray, float]:
    """One side's LENS frames and the seconds spent building them."""
    t0 = time.perf_counter()
    o = ctx.options(LensOptions)
    frames = lens_frames_of(getattr(ctx, side), frame_size=o.frame_size, origin=o.origin, frames=o.frames)
    return frames, time.perf_counter() - t0


def _model(ctx: EvalContext, ref_frames: np.ndarray):
    """(model, description, training seconds): --lens-model, or one trained on the reference
    (kept in the feature cache under a key of the frames, every training setting and the code)."""
    o = ctx.options(LensOptions)
    if o.model is not None:
        model, meta = lens_model.load(o.model)
        lens_training.check_fits(model.cfg, n_reference=len(ref_frames), roi=ref_frames.shape[1:],
                                 what=f"--lens-model {o.model}")
        return model, {"model": str(o.model), "source": meta.get("source")}, 0.0
    tcfg = lens_training.LensTrainConfig(epochs_feature=o.epochs, epochs_output=o.epochs)
    settings = {"frames_sha256": lens_stage.frames_sha256(ref_frames), "seed": o.seed, "timebin": o.timebin,
                "train": tcfg.to_dict(), **lens_training.architecture_defaults(), "dims": o.dims}
    desc = {"model": "trained on the reference traverse", **settings}
    key = cache_record("lens-model", settings, networks=False)[0][:24]  # LENS has no --precision
    folder = None if ctx.run.cache_root is None else pathlib.Path(ctx.run.cache_root) / "lens-models" / key
    if folder is not None and folder.is_dir():
        return lens_model.load(folder)[0], {**desc, "cache": str(folder)}, 0.0
    t0 = time.perf_counter()
    bar = None
    if not ctx.config.quiet:
        bar = tqdm(total=len(ref_frames) * 2 * o.epochs, unit="step", desc="train LENS", leave=False)
    model = lens_training.train_model(ref_frames, seed=o.seed, dims=o.dims, tcfg=tcfg, timebin=o.timebin,
                                      progress=None if bar is None else bar.update)
    if bar is not None:
        bar.close()
    seconds = time.perf_counter() - t0
    if folder is not None:
        lens_training.save_model(folder, model, source=f"eventgem evaluate: LENS trained on {ctx.config.reference}",
                                 source_sha256=settings["frames_sha256"], overwrite=True)
    return model, {**desc, "cache": None if folder is None else str(folder)}, seconds


def compute(ctx: EvalContext) -> MethodResult:
    o = ctx.options(LensOptions)
    ref, t_ref = _frames(ctx, "reference")
    qry, t_qry = _frames(ctx, "query")
    if ref.shape[1:] != qry.shape[1:]:
        raise EventGemError(f"LENS frames differ in size: reference {ref.shape[1:]}, query {qry.shape[1:]}")
    model, desc, t_train = _model(ctx, ref)
    model.cfg = dataclasses.replace(model.cfg, reset_state=o.reset_state, timebin=o.timebin)
    t0 = time.perf_counter()
    counts, _ = lens_model.run(model, qry)
    t_feat = time.perf_counter() - t0
    t0 = time.perf_counter()
    seq = np.asarray(lens_stage.sequence_match(counts, o.sequence))
    t_match = time.perf_counter() - t0
    length, tol = o.sequence, o.tolerance
    if metric_step.uses_eventlab(ctx):
        rows = metric_step.default_rows(ctx, ctx.options(metric_step.MetricStepOptions).gt_rows)
        gt_fn = metric_step.eventlab_scoring(seq.shape, rows)
        scored = f"Event-LAB's metric-step ground truth (resized to it, dilated by {rows} rows)"
    else:
        def gt_fn(gt):
            return lens_stage.lens_ground_truth(gt, length, tol)

        scored = f"the ground truth dilated by {tol} frames, as LENS's run_model.py"
    info = {"similarity": "output spike counts (R, Q); Recall@K on the sequence-matched matrix "
                          f"(L = {length}) against {scored}",
            "lens": {**desc, "network": model.cfg.name, "timebin": model.cfg.timebin,
                     "reset_state": model.cfg.reset_state, "frames": o.frames, "frame_hw": list(ref.shape[1:]),
                     "dims": model.cfg.dims, "origin": o.origin if o.frames == "lens" else None,
                     "sequence_length": length, "gt_tolerance_frames": tol}}
    stages = {"representations": t_qry, "features": t_feat, "matching": t_match,
              "reference_representations": t_ref, "training": t_train}
    return MethodResult(counts.T.astype(np.float32), stages, query_stages=("representations", "features", "matching"),
                        info=info, recall_on=(seq, gt_fn), matrices={"sequence_matched": seq},
                        latency={"model": model})


def latency(ctx: EvalContext, res: MethodResult) -> LatencyPath:
    """The window's LENS frame (an event traverse's count image of the region of interest, or a
    frames traverse's frame), the network over its time bins with the membranes carried from
    sampled window to sampled window (from zeros; reset per frame with --lens-reset-state), the
    output spike counts (the similarity column). The sequence matching over the last windows,
    O(R L) additions, is not timed."""
    o = ctx.options(LensOptions)
    model = res.latency["model"]
    mcfg = model.cfg
    w1, w2 = model.weights()
    frames = ctx.query.traverse.frames is not None
    full = not frames and o.frames == "event-lab"
    roi = (ctx.query.traverse.frames.shape[1] if frames else tuple(sensor_hw(ctx)) if full else o.frame_size)
    noise = jnp.asarray(lens_model.noise_matrix(mcfg.timebin, roi, mcfg.dims, mcfg.noise_seed))
    state = [lens_model.zero_state(mcfg)]
    if frames:
        def frame(f):
            return frames_as_uint8(np.asarray(f)[None], what="a query frame")

        prepare = lambda f, cap: f  # noqa: E731
    else:
        counts = counts_fn(*sensor_hw(ctx))
        origin = parse_origin(o.origin)

        def frame(inputs):
            e = inputs["events"]
            c = counts(e.x, e.y, e.p, e.valid)
            if full:
                return eventlab_frames([np.asarray(c)[None]])
            return np.asarray(lens_frame(c, roi=roi, origin=origin))[None]

        prepare = event_inputs

    def scores(inputs):
        x = lens_model.input_intensity(frame(inputs), mcfg.dims)
        out = lens_model.spike_counts(w1, w2, jnp.asarray(x), noise, state[0], reset_state=mcfg.reset_state)
        state[0] = out["state"]
        return np.asarray(out["counts"])[0]

    return ranked(prepare, scores, reads="frames" if frames else "events",
                  reset=lambda: state.__setitem__(0, lens_model.zero_state(mcfg)))


METHOD = Method(name="lens", label="LENS",
                help="LENS spiking network (Hines et al. 2025): trained on the reference (or --lens-model), "
                     "spike-count similarity, sequence matching",
                compute=compute, options=(LensOptions, metric_step.MetricStepOptions, HotPixelOptions), latency=latency, inputs="any", uses_cache=True, demo=True)
