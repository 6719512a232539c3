"""``eventgem reconstruct REC --weights DIR --out frames.npz``: E2VID intensity frames per window."""

from __future__ import annotations

import os
import sys

import cv2
import numpy as np
from tqdm import tqdm

from eventgem_jax.checkpoint import META_FILE
from eventgem_jax.commands import add_precision_argument, add_source_arguments, open_source
from eventgem_jax.errors import EventGemError
from eventgem_jax.frames.build import save_npz_atomic
from eventgem_jax.frames.windows import load_hot_pixels
from eventgem_jax.models import e2vid
from eventgem_jax.stages import e2vid as R

NAME = "reconstruct"
HELP = "E2VID image reconstructions (8-bit) for every window of a recording"
DESCRIPTION = HELP + """

E2VID (converted with `python -m weights_convert e2vid SRC DIR`) runs over the recording's
voxel grids with its recurrent state carried from window to window. By default the windows
are the project's fixed grid (as `eventgem evaluate` uses, so frame i covers ground-truth
window i) and each frame is one grayscale pass: `frames` (n, H, W) uint8.
--compat event-lab reproduces what Event-LAB runs (the paper's E2VID + AP-GeM row):
rpg_e2vid's fixed-duration reader (window edges drift by the inter-event gap), the
`--color` passes and LAB merge: `frames` (n, H, W, 3) uint8 RGB. Also written:
`t_end_us` (window ends: the grid end, or the closing event's time) and `event_end`
(cumulative event counts, Event-LAB's PNG names). --png DIR writes one PNG per frame.
"""


def add_arguments(p) -> None:
    p.add_argument("file", help="event recording")
    p.add_argument("--weights", required=True, help="converted E2VID weights directory (or a folder holding e2vid/)")
    p.add_argument("--out", required=True, help="output .npz")
    p.add_argument("--png", metavar="DIR", default=None, help="also write one PNG per frame to DIR")
    p.add_argument("--compat", choices=("event-lab",), default=None,
                   help="Event-LAB's reader, colour passes and LAB merge (the paper's baseline)")
    p.add_argument("--window-ms", type=float, default=50.0, help="window length in ms (default 50)")
    p.add_argument("--hot-pixels", metavar="FILE", default=None,
                   help="hot-pixel list ('x, y' per line): zeroed in every voxel grid, as E2VID does")
    p.add_argument("--batch-size", type=int, default=8, help="windows per compiled call (default 8)")
    add_source_arguments(p)
    add_precision_argument(p)
    p.add_argument("--quiet", action="store_true", help="no progress bar or summary")


def weights_dir(path) -> str:
    """``path`` itself when it is a weights folder, else ``path/e2vid`` (as evaluate's --weights)."""
    if os.path.isfile(os.path.join(path, META_FILE)):
        return path
    sub = os.path.join(path, e2vid.MODEL_NAME)
    return sub if os.path.isfile(os.path.join(sub, META_FILE)) else path


def run(args) -> int:
    if not args.out.endswith(".npz"):
        raise EventGemError(f"--out must end in .npz, got {args.out!r}")
    if args.batch_size <= 0:
        raise EventGemError(f"--batch-size must be positive, got {args.batch_size}")
    model, _ = e2vid.load(weights_dir(args.weights))
    hot = load_hot_pixels(args.hot_pixels) if args.hot_pixels else None
    src = open_source(args)
    frames, ends, counts = [], [], []
    bar = tqdm(unit="window", disable=args.quiet, desc="reconstruct")
    for f, info, _ in R.reconstruct_stream(model, src.chunks(), window_ms=args.window_ms, compat=args.compat,
                                           hot_pixels=hot, chunk_windows=args.batch_size):
        frames.append(f)
        ends.append(info["t_end_us"])
        counts.append(info["event_end"])
        bar.update(len(f))
    bar.close()
    frames = np.concatenate(frames)
    save_npz_atomic(args.out, frames=frames, t_end_us=np.concatenate(ends), event_end=np.concatenate(counts),
                    window_ms=np.float64(args.window_ms), compat=np.str_(args.compat or "none"))
    if args.png:
        os.makedirs(args.png, exist_ok=True)
        for f, n in zip(frames, np.concatenate(counts)):
            path = os.path.join(args.png, f"frame_{int(n):010d}.png")
            if not cv2.imwrite(path, f[..., ::-1] if f.ndim == 3 else f):
                raise EventGemError(f"{path}: could not write PNG")
    if not args.quiet:
        print(f"wrote {args.out}: frames {frames.shape} ({'Event-LAB colour' if args.compat else 'grayscale'})"
              + (f"; PNGs in {args.png}" if args.png else ""), file=sys.stderr)
    return 0
