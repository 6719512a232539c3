"""The paper's E2VID + AP-GeM baseline inside ``eventgem evaluate``: voxel grids -> E2VID -> AP-GeM;
and AP-GeM alone on a frames dataset's images (:func:`apgem_image_descriptors`).

Each traverse's windows (the evaluation's window grid, so descriptor i belongs to
ground-truth window i) become normalised voxel grids (:mod:`eventgem_jax.frames.voxel`;
hot pixels removed in the windowing, as the histogram path does), E2VID reconstructions
with the recurrent state carried across the whole traverse (stored with every feature-cache
chunk, as the depth stage does, so a resume continues exactly), then AP-GeM descriptors of
the frames (a grayscale reconstruction replicated to RGB, as ``PIL.convert("RGB")`` would)
with the checkpoint's float64 PCA whitening. Similarity: the descriptors' dot product
(= IndexFlatL2's ranking on unit vectors).

Which E2VID mode: the grayscale default, on the evaluation's window grid, or
(:func:`e2vid_apgem_eventlab_descriptors`) what the paper's row ran: Event-LAB's colour passes
on E2VID's own fixed-duration reader, whose windows drift away from the ground-truth grid --
the frames of ``eventgem reconstruct --compat event-lab``, one descriptor a frame.
"""

from __future__ import annotations

import time

import jax
import numpy as np

from eventgem_jax.errors import EventGemError
from eventgem_jax.frames.build import RepresentationSpec
from eventgem_jax.models import apgem, e2vid
from eventgem_jax.pipeline.runners import Timed
from eventgem_jax.pipeline.streaming import run_stage, state_from_leaves
from eventgem_jax.stages import e2vid as REC

VOXEL_SPEC = RepresentationSpec(kind="voxel")


def e2vid_apgem_descriptors(source_factory, e2vid_dir, apgem_dir, *, window_kw: dict, timer: Timed,
                            batch_size: int = 8, cache=None, progress: str | None = None):
    """((n, 2048) float32 whitened AP-GeM descriptors of E2VID frames, (n,) window starts)."""

    def make():
        model, _ = e2vid.load(e2vid_dir)
        net, _ = apgem.load(apgem_dir)

        def compute(vox, state):
            empty = np.flatnonzero(~np.asarray(jax.numpy.any(vox != 0, axis=(1, 2, 3))))
            if len(empty):
                raise EventGemError("a window holds no events (E2VID needs at least one a window); "
                                    "use longer windows")
            out, state = REC.reconstruct_voxels(model, vox, state)
            frames = REC.frames_from_outputs(out)
            return {"desc": apgem.describe(net, frames)}, state

        def restore(leaves):
            src = source_factory()
            return state_from_leaves(REC.initial_state(model, src.height, src.width), leaves, what="E2VID")

        return compute, restore

    out = run_stage("e2vid-apgem", source_factory, VOXEL_SPEC, window_kw, timer, batch_size, make, cache=cache,
                    progress=progress, split=False)
    return out["desc"], out["t_start_us"]


def _until(chunks, end_us: int | None):
    """The chunks' events before ``end_us`` (None: all of them)."""
    for ev in chunks:
        if end_us is not None and len(ev) and int(ev.t[-1]) >= end_us:
            ev = ev[: int(np.searchsorted(ev.t, end_us, side="left"))]
            if len(ev):
                yield ev
            return
        yield ev


def e2vid_apgem_eventlab_descriptors(source_factory, e2vid_dir, apgem_dir, *, window_ms: float, hot_pixels,
                                     timer: Timed, batch_size: int = 8, end_us: int | None = None, cache=None):
    """AP-GeM descriptors of the frames ``eventgem reconstruct --compat event-lab`` makes.

    The whole recording (from its first event, as Event-LAB exports it to E2VID's text file;
    events from ``end_us`` on are not read, for ``--max-windows``) goes through
    :func:`eventgem_jax.stages.e2vid.reconstruct_stream` with ``compat="event-lab"`` and
    ``hot_pixels`` (Event-LAB hands E2VID the dataset's hot-pixel file), ``batch_size`` windows
    a call; each chunk's RGB frames go to :func:`eventgem_jax.models.apgem.describe`.

    ``cache`` (a :class:`~eventgem_jax.pipeline.feature_cache.StageCache`) is read when it holds
    the finished traverse; otherwise the traverse is computed from its first event (the reader
    and the five recurrent states run as one stream) and stored. ``timer`` gets stages
    ``"e2vid"`` (reader, voxel grids, the five passes, the LAB merge) and ``"apgem"``, per frame.

    Returns:
        ``{"desc": (m, D) float32, "t_end_us": (m,) int64 (each window's closing event),
        "event_end": (m,) int64 (cumulative event counts, Event-LAB's PNG names)}``.
    """
    if cache is not None:
        got = cache.load()
        if got.complete:
            for k, v in got.seconds.items():
                timer.add_per_window(k, 0, v)
            cache.status = "hit"
            return got.arrays
        cache.begin()
    model, _ = e2vid.load(e2vid_dir)
    net, _ = apgem.load(apgem_dir)
    src = source_factory()
    parts, pos = [], 0
    stream = REC.reconstruct_stream(model, _until(src.chunks(), end_us), window_ms=window_ms, compat="event-lab",
                                    hot_pixels=hot_pixels, chunk_windows=batch_size)
    while True:
        t0 = time.perf_counter()
        try:
            frames, info, _ = next(stream)
        except StopIteration:
            break
        t_rec = time.perf_counter() - t0
        t1 = time.perf_counter()
        desc = np.asarray(apgem.describe(net, frames), np.float32)
        t_desc = time.perf_counter() - t1
        n = len(frames)
        timer.add("e2vid", t_rec, (pos, pos + n))
        timer.add("apgem", t_desc, (pos, pos + n))
        arrays = {"desc": desc, "t_end_us": np.asarray(info["t_end_us"], np.int64),
                  "event_end": np.asarray(info["event_end"], np.int64)}
        if cache is not None:
            cache.write_chunk(pos, arrays, {"e2vid": np.full(n, t_rec / n), "apgem": np.full(n, t_desc / n)})
        parts.append(arrays)
        pos += n
    out = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    if cache is not None:
        cache.finish(pos, {})
        cache.status = "computed"
    return out


def rgb8(image: np.ndarray, where) -> np.ndarray:
    """(H, W) gray or (H, W, 3) RGB uint8 -> (H, W, 3) uint8 (gray replicated, as ``PIL.convert("RGB")``)."""
    if image.dtype != np.uint8:
        raise EventGemError(f"{where}: a {image.dtype} image; AP-GeM takes 8-bit images (save the frames as "
                            f"8-bit PNGs)")
    if image.ndim == 2:
        image = np.repeat(image[..., None], 3, axis=-1)
    if image.shape[0] < apgem.MIN_SIDE or image.shape[1] < apgem.MIN_SIDE:
        raise EventGemError(f"{where}: a {image.shape[0]}x{image.shape[1]} image is smaller than "
                            f"{apgem.MIN_SIDE}x{apgem.MIN_SIDE} (ResNet-101's stride)")
    return image


def apgem_image_descriptors(images, apgem_dir, *, timer: Timed, batch_size: int = 16, files=()) -> np.ndarray:
    """(n, 2048) float32 whitened AP-GeM descriptors of ``images`` ((H, W) gray or (H, W, 3) RGB
    uint8, any sizes), in order.

    Each image goes in at its own size, as VPR-methods-evaluation feeds them (no resize); images
    of one size are batched together (``batch_size`` a call), so a folder of mixed sizes costs
    one compilation per size. ``timer`` gets stage ``"apgem"``, each batch's seconds shared
    among its images. ``files`` (the images' paths) name the culprit in errors.
    """
    if not len(images):
        raise EventGemError("no images to describe: the traverse is empty")
    names = list(files) if len(files) == len(images) else [f"image {i}" for i in range(len(images))]
    rgb = [rgb8(im, f) for im, f in zip(images, names)]
    net, _ = apgem.load(apgem_dir)
    groups: dict[tuple, list[int]] = {}
    for i, im in enumerate(rgb):
        groups.setdefault(im.shape, []).append(i)
    out = np.zeros((len(rgb), net.cfg.out_dim), np.float32)
    for idx in groups.values():
        for s in range(0, len(idx), batch_size):
            chunk = idx[s:s + batch_size]
            t0 = time.perf_counter()
            out[chunk] = apgem.describe(net, np.stack([rgb[i] for i in chunk]))
            share = (time.perf_counter() - t0) / len(chunk)
            for i in chunk:
                timer.add_per_window("apgem", i, [share])
    return out
