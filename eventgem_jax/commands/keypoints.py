"""``eventgem keypoints FILE --weights DIR --out kp.npz``: SuperEvent keypoints per window."""

from __future__ import annotations

import dataclasses
import os
import sys
import zipfile

import cv2
import numpy as np

from eventgem_jax.commands import (
    add_distributed_arguments,
    add_precision_argument,
    add_source_arguments,
    add_window_arguments,
    gather_rows,
    join_run,
    open_source,
    parse_sensor,
    window_kwargs,
    window_share,
)
from eventgem_jax.distributed import Cluster
from eventgem_jax.errors import EventGemError
from eventgem_jax.frames import representations as R
from eventgem_jax.frames.build import RepresentationSpec, iter_frames, load_frames, save_npz_atomic
from eventgem_jax.frames.superevent_ts import is_time_surface_file, load_time_surface
from eventgem_jax.models import superevent as S
from eventgem_jax.stages.keypoints import KeypointExtractor

NAME = "keypoints"
HELP = "SuperEvent keypoints and 256-d descriptors for every MCTS window (EventGeM 0.1.0 extraction)"
DESCRIPTION = HELP + """

FILE is one of
  an event recording   MCTS built per window with --preset (eventgem: 240x320 on a DAVIS346;
                       superevent: centre-cropped to multiples of 40, as EventGeM crops)
  a frames file        from `eventgem represent --kind mcts`, used as given ((n, H, W, 10)
                       NHWC, no further crop); its recorded crop_offset (or --sensor WxH, --crop-offset) puts
                       coordinates in the full sensor frame instead of the frames' own frame
  a SuperEvent time surface (time_surfaces/*.npz) or a folder of them, centre-cropped to
                       multiples of 40

Writes OUT.npz: keypoints (n, k, 2) float32 (x, y) in the full frame, scores (n, k),
descriptors (n, k, 256) float32 (L2-normalised), valid (n, k) bool (False rows are 0),
t_start_us, t_end_us. k = max(H, W) // 2 of the network input unless --top-k is given.
"""


def add_arguments(p) -> None:
    p.add_argument("file", help="event recording, frames file (.npz) or SuperEvent time surface(s)")
    p.add_argument("--weights", required=True, help="weights directory from 'python -m weights_convert superevent'")
    p.add_argument("--preset", choices=tuple(R.MCTS_PRESETS), default="eventgem",
                   help="MCTS convention for event recordings (default eventgem)")
    p.add_argument("--top-k", type=int, default=None, help="keypoints per window (default max(H, W) // 2)")
    p.add_argument("--crop-offset", metavar="TOP,LEFT", default=None,
                   help="frames file: offset of the frames inside the full frame (default: from --sensor, else 0,0)")
    add_window_arguments(p)
    add_source_arguments(p)
    p.add_argument("--batch-size", type=int, default=16, help="windows per compiled call (default 16)")
    p.add_argument("--out", required=True, help="output .npz")
    p.add_argument("--png", metavar="DIR", default=None, help="also draw the keypoints over each MCTS into DIR "
                   "(keypoints_NNNNNN.png by window; in a run of several processes each writes its own windows')")
    p.add_argument("--quiet", action="store_true", help="no progress or summary")
    add_precision_argument(p)
    add_distributed_arguments(p)


def _npz_members(path) -> set[str]:
    try:
        with zipfile.ZipFile(path) as z:
            return {n.removesuffix(".npy") for n in z.namelist()}
    except (OSError, zipfile.BadZipFile):
        return set()


def _parse_offset(text):
    try:
        top, left = (int(v) for v in text.split(","))
    except ValueError:
        raise EventGemError(f"--crop-offset must look like 0,13 (top,left), got {text!r}") from None
    if top < 0 or left < 0:
        raise EventGemError(f"--crop-offset must be >= 0, got {text!r}")
    return (top, left)


def _center_crop(frames, multiple):
    h, w = frames.shape[1:3]
    t, l, b, r = R.crop_offsets(h, w, multiple)
    return frames[:, t:h - b, l:w - r], (t, l)


def frame_batches(args, multiple: int, cluster: Cluster | None = None, first: list | None = None):
    """Yields (frames (b, H, W, C), t_start_us, t_end_us, (top, left)) in file order; with a
    ``cluster``, of this process's contiguous share of the windows only (its first window's
    index goes to ``first[0]``)."""
    cluster = cluster or Cluster()
    first = [0] if first is None else first
    path = args.file
    if os.path.isdir(path):
        files = sorted(os.path.join(path, f) for f in os.listdir(path) if f.endswith(".npz"))
        files = [f for f in files if is_time_surface_file(f)]
        if not files:
            raise EventGemError(f"{path}: a folder, but it holds no SuperEvent time-surface .npz files")
        start, stop = cluster.share(len(files))
        files, first[0] = files[start:stop], start
        for i in range(0, len(files), args.batch_size):
            frames = np.stack([load_time_surface(f) for f in files[i:i + args.batch_size]])
            frames, off = _center_crop(frames, multiple)
            z = np.zeros(len(frames), np.int64)
            yield frames, z, z, off
        return
    if not os.path.exists(path):
        raise EventGemError(f"{path}: no such file")
    members = _npz_members(path) if path.endswith(".npz") else set()
    if is_time_surface_file(path):
        if not cluster.writer:  # one window: process 0's
            return
        frames, off = _center_crop(load_time_surface(path)[None], multiple)
        yield frames, np.zeros(1, np.int64), np.zeros(1, np.int64), off
        return
    if "frames" in members:
        batch, kind = load_frames(path, kinds=("mcts",))
        off = (0, 0)
        if "crop_offset" in members and not (args.crop_offset or args.sensor):
            with np.load(path, allow_pickle=False) as d:  # recorded by `eventgem represent`
                off = tuple(int(v) for v in d["crop_offset"])
        elif args.crop_offset:
            off = _parse_offset(args.crop_offset)
        elif args.sensor:
            h, w = parse_sensor(args.sensor)
            fields = dict(f.split("=", 1) for f in kind.split()[1:] if "=" in f)
            mr = fields.get("max_rows", "None")
            max_rows = None if mr == "None" else mr if mr == R.SENSOR_ROWS else int(mr)
            mult = None if fields.get("crop_multiple", "None") == "None" else int(fields["crop_multiple"])
            rows = R.kept_rows(h, max_rows)
            t, l, b, r = R.crop_offsets(rows, w, mult)
            if (rows - t - b, w - l - r) != tuple(batch.frames.shape[1:3]):
                raise EventGemError(f"{path}: frames are {batch.frames.shape[1]}x{batch.frames.shape[2]}, which a "
                                    f"{args.sensor} sensor with '{kind}' does not give; use --crop-offset")
            off = (t, l)
        start, stop = cluster.share(len(batch.frames))
        batch = type(batch)(*(a[start:stop] for a in (batch.frames, batch.t_start_us, batch.t_end_us)))
        first[0] = start
        for i in range(0, len(batch.frames), args.batch_size):
            s = slice(i, i + args.batch_size)
            yield batch.frames[s], batch.t_start_us[s], batch.t_end_us[s], off
        return
    mcts = R.mcts_preset(args.preset)
    if mcts.crop_multiple is None:  # EventGeM always crops its MCTS for the network
        mcts = dataclasses.replace(mcts, crop_multiple=multiple)
    spec = RepresentationSpec(kind="mcts", mcts=mcts)
    source = open_source(args)
    t, l, _, _ = R.crop_offsets(R.mcts_rows(source.height, mcts), source.width, mcts.crop_multiple)
    kw = window_share(cluster, source, window_kwargs(args))
    if kw is None:
        return
    first[0] = kw.get("skip_windows", 0)
    for fb in iter_frames(source, spec, **kw, batch_size=args.batch_size):
        yield fb.frames, fb.t_start_us, fb.t_end_us, (t, l)


def mcts_image(frame: np.ndarray) -> np.ndarray:
    """An 8-bit BGR picture of one MCTS: brightest channel of each polarity half (first half
    blue, second half red), so both channel orders look alike."""
    c = frame.shape[-1] // 2
    a, b = frame[..., :c].max(-1), frame[..., c:].max(-1)
    img = np.stack([a, np.minimum(a, b) * 0.5, b], -1)
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)


def write_png(path, frame, keypoints, valid, offset) -> None:

    img = np.ascontiguousarray(mcts_image(frame))
    top, left = offset
    for (x, y) in keypoints[valid]:
        cv2.circle(img, (round(float(x)) - left, round(float(y)) - top), 2, (0, 255, 0), 1, lineType=cv2.LINE_AA)
    if not cv2.imwrite(path, img):
        raise EventGemError(f"{path}: could not write PNG")


def run(args) -> int:
    cluster = join_run(args)  # several processes: each takes its share of the windows
    if not args.out.endswith(".npz"):
        raise EventGemError(f"--out must end in .npz, got {args.out!r}")
    if args.batch_size <= 0:
        raise EventGemError(f"--batch-size must be positive, got {args.batch_size}")
    if args.top_k is not None and args.top_k <= 0:
        raise EventGemError(f"--top-k must be positive, got {args.top_k}")
    model, _ = S.load(args.weights)
    multiple = model.cfg.input_multiple
    if args.png:  # several processes: each draws its own windows (distinct names), as cache chunks are written
        os.makedirs(args.png, exist_ok=True)
    extractors, parts, ts, te, n, first = {}, [], [], [], 0, [0]
    for frames, t0, t1, off in frame_batches(args, multiple, cluster, first):
        if not len(frames):
            continue
        if off not in extractors:
            extractors[off] = KeypointExtractor(model, k=args.top_k, offset=off)
        b = len(frames)
        if b < args.batch_size and n > 0:  # pad a short last batch: no recompilation
            frames = np.concatenate([frames, np.zeros((args.batch_size - b,) + frames.shape[1:], frames.dtype)])
        out = extractors[off](frames)
        out = {k: v[:b] for k, v in out.items()}
        if args.png:
            for i in range(b):
                write_png(os.path.join(args.png, f"keypoints_{first[0] + n + i:06d}.png"), frames[i], out["keypoints"][i],
                          out["valid"][i], off)
        parts.append(out)
        ts.append(np.asarray(t0, np.int64))
        te.append(np.asarray(t1, np.int64))
        n += b
        if not args.quiet and cluster.writer:
            print(f"\rkeypoints: {n} windows", end="", file=sys.stderr)
    names = ("keypoints", "scores", "descriptors", "valid")
    res = {name: np.concatenate([p[name] for p in parts]) for name in names} if parts else None
    if res is not None:
        res["t0"], res["t1"] = np.concatenate(ts), np.concatenate(te)
    res = gather_rows(cluster, res, "keypoints")
    if res is None:
        raise EventGemError(f"{args.file}: no windows to process")
    if not cluster.writer:
        return 0
    n, k = len(res["valid"]), res["scores"].shape[1]
    save_npz_atomic(args.out, keypoints=res["keypoints"].astype(np.float32), scores=res["scores"].astype(np.float32),
                    descriptors=res["descriptors"].astype(np.float32), valid=res["valid"].astype(bool),
                    t_start_us=res["t0"].astype(np.int64), t_end_us=res["t1"].astype(np.int64))
    if not args.quiet:
        print(f"\rwrote {args.out}: {n} windows, k = {k}"
              f"{'' if args.top_k else ' (max(H, W) // 2)'}, mean valid {res['valid'].sum(1).mean():.1f}"
              + (f"; PNGs in {args.png}" if args.png else ""), file=sys.stderr)
    return 0
