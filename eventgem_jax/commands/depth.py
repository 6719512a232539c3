"""``eventgem depth FILE --weights DIR --out depth.npz``: metric depth per Tencode window."""

from __future__ import annotations

import os
import sys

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
    window_kwargs,
    window_share,
)
from eventgem_jax.distributed import Cluster
from eventgem_jax.errors import EventGemError
from eventgem_jax.frames.build import RepresentationSpec, build_frames, load_frames, save_npz_atomic
from eventgem_jax.frames.representations import tencode_depth_input
from eventgem_jax.models import depthanyevent
from eventgem_jax.stages import depth as D

NAME = "depth"
HELP = "Depth AnyEvent depth maps (metres) for every Tencode window of a recording"
DESCRIPTION = HELP + """

FILE is an event recording, or a frames file of kind tencode from `eventgem represent`.
Each window's Tencode goes through EventGeM's 8-bit PNG round trip, then Depth AnyEvent
(converted with `python -m weights_convert depthanyevent SRC DIR`). A recurrent (RecDAv2)
model carries its state from window to window, from zeros at the first window, as
EventGeM 0.1.0 does. Writes OUT.npz with `depth` (n, H, W) float32 metres clipped to
[0, 80], `t_start_us`, `t_end_us`; --png DIR adds one colour-mapped PNG per window
(magma, near = bright, scaled to each map's 1st..99th percentile).
"""


def add_arguments(p) -> None:
    p.add_argument("file", help="event recording, or a tencode frames .npz from 'eventgem represent'")
    p.add_argument("--weights", required=True, help="converted Depth AnyEvent weights directory")
    p.add_argument("--compat", choices=("eventgem-0.1.0",), default=None,
                   help="Tencode: reproduce EventGeM 0.1.0's constant-G defect (recordings only)")
    add_window_arguments(p)
    add_source_arguments(p)
    p.add_argument("--batch-size", type=int, default=8, help="windows per compiled call (default 8)")
    p.add_argument("--out", required=True, help="output .npz")
    p.add_argument("--png", metavar="DIR", default=None, help="also write one colour-mapped PNG per window to DIR")
    p.add_argument("--quiet", action="store_true", help="no summary")
    add_precision_argument(p)
    add_distributed_arguments(p)


def _is_frames_file(path) -> bool:
    if not str(path).endswith(".npz") or not os.path.isfile(path):
        return False
    try:
        with np.load(path, allow_pickle=False) as d:
            return "frames" in d.files
    except (OSError, ValueError):
        return False


def load_tencode(args, cluster: Cluster | None = None):
    """(frames (n, H, W, 3) as the depth model sees them, t_start_us, t_end_us); with a
    ``cluster``, this process's contiguous share of the windows only."""
    cluster = cluster or Cluster()
    if _is_frames_file(args.file):
        if args.compat:
            raise EventGemError("--compat applies when building Tencode from a recording, not to a frames file")
        batch, _ = load_frames(args.file, kinds=("tencode",))
        start, stop = cluster.share(len(batch.frames))
        batch = type(batch)(*(a[start:stop] for a in (batch.frames, batch.t_start_us, batch.t_end_us)))
    else:
        spec = RepresentationSpec(kind="tencode", compat=args.compat)
        source = open_source(args)
        kw = window_share(cluster, source, window_kwargs(args))
        if kw is None:  # an empty share
            h, w = spec.frame_hw(source.height, source.width)
            return np.zeros((0, h, w, 3), np.float32), np.zeros(0, np.int64), np.zeros(0, np.int64)
        batch = build_frames(source, spec, **kw, batch_size=args.batch_size)
    frames = np.asarray(tencode_depth_input(batch.frames))
    return frames.astype(np.float32), batch.t_start_us, batch.t_end_us


def run_model(model, frames: np.ndarray, batch_size: int) -> np.ndarray:
    """Depth for all frames in fixed-size chunks (one compiled shape; the last chunk padded)."""

    n = len(frames)
    out = []
    state = None
    for s in range(0, n, batch_size):
        chunk = frames[s:s + batch_size]
        k = len(chunk)
        if k < batch_size:  # padding after the last window: its outputs and state are dropped
            chunk = np.concatenate([chunk, np.zeros((batch_size - k,) + chunk.shape[1:], chunk.dtype)])
        if model.cfg.recurrent:
            d, state = D.predict_depth_sequence(model, chunk, state)
        else:
            d = D.predict_depth(model, chunk)
        out.append(np.asarray(d)[:k])
    return np.concatenate(out) if out else np.zeros((0,) + frames.shape[1:3], np.float32)


def depth_to_png(depth: np.ndarray) -> np.ndarray:
    """An 8-bit BGR picture (magma, near = bright) of one depth map."""

    valid = depth > 0
    if valid.any():
        lo, hi = np.percentile(depth[valid], [1, 99])
    else:
        lo, hi = 0.0, 1.0
    v = 1.0 - np.clip((depth - lo) / max(hi - lo, 1e-6), 0, 1)
    img = cv2.applyColorMap((v * 255).astype(np.uint8), cv2.COLORMAP_MAGMA)
    img[~valid] = 0
    return img


def run(args) -> int:
    cluster = join_run(args)
    if not args.out.endswith(".npz"):
        raise EventGemError(f"--out must end in .npz, got {args.out!r}")
    if args.batch_size <= 0:
        raise EventGemError(f"--batch-size must be positive, got {args.batch_size}")
    model, _ = depthanyevent.load(args.weights)
    # Several processes: a feed-forward model's windows are shared out; a recurrent model
    # carries its state through the recording, so process 0 runs it whole.
    share, mine = (Cluster(), cluster.writer) if model.cfg.recurrent else (cluster, True)
    got = None
    if mine:
        frames, t0, t1 = load_tencode(args, share)
        if len(frames):
            D.check_frames(frames)
        got = {"depth": run_model(model, frames, args.batch_size), "t0": t0, "t1": t1}
    got = gather_rows(cluster, got, "depth")
    if not cluster.writer:
        return 0
    depth, t0, t1 = got["depth"], got["t0"], got["t1"]
    save_npz_atomic(args.out, depth=depth.astype(np.float32), t_start_us=t0, t_end_us=t1)
    if args.png:

        os.makedirs(args.png, exist_ok=True)
        for i, d in enumerate(depth):
            path = os.path.join(args.png, f"depth_{i:06d}.png")
            if not cv2.imwrite(path, depth_to_png(d)):
                raise EventGemError(f"{path}: could not write PNG")
    if not args.quiet:
        kind = "RecDAv2" if model.cfg.recurrent else "DAv2"
        print(f"wrote {args.out}: depth {depth.shape} ({kind} {model.cfg.encoder})"
              + (f"; PNGs in {args.png}" if args.png else ""), file=sys.stderr)
    return 0
