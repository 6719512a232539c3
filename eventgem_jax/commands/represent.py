"""``eventgem represent FILE --kind ... --out OUT.npz``: build representations per window."""

from __future__ import annotations

import os
import sys

import cv2
import numpy as np

from eventgem_jax.commands import add_source_arguments, add_window_arguments, open_source, window_kwargs
from eventgem_jax.errors import EventGemError
from eventgem_jax.frames import representations as R
from eventgem_jax.frames.build import KINDS, RepresentationSpec, build_frames, save_frames
from eventgem_jax.frames.windows import FilterReport

NAME = "represent"
HELP = "build histogram / ECDPT input / MCTS / Tencode frames for every window of a recording"
DESCRIPTION = HELP + """

Writes OUT.npz with `frames` (n_windows, H, W, C) float32 NHWC, `t_start_us`, `t_end_us`
(absolute microseconds, half-open windows), `kind` (the settings used), `sensor_hw` and, except
for ecdpt-input, `crop_offset` (top, left of the frames in the sensor). Later stages
(describe, keypoints) accept this file in place of a recording.

kinds:
  histogram    per-pixel counts (H, W, 2), [pos, neg] (--order neg_pos for the other)
  ecdpt-input  the ECDPT ViT input (224, 224, 2) in [-1, 1]
  mcts         multi-channel time surface; --preset eventgem: exp decay, 10..50 ms, t_ref =
               window end, [pos x5, neg x5], rows >= 240 dropped, centre crop to multiples of
               40 (240x320 on a DAVIS346); --preset superevent: linear, 1/3/10/30/100 ms,
               t_ref = latest event, [neg x5, pos x5], full sensor
  tencode      (H, W, 3): R = pos, G = 1 - normalised time, B = neg (rows >= 240 dropped);
               --compat eventgem-0.1.0 reproduces EventGeM 0.1.0's constant-G defect
"""


def add_arguments(p) -> None:
    p.add_argument("file", help="event recording (.npz .npy .h5 .aedat4 .raw .txt)")
    p.add_argument("--kind", choices=KINDS, required=True, help="representation to build")
    p.add_argument("--preset", choices=tuple(R.MCTS_PRESETS), default="eventgem", help="MCTS convention (default eventgem)")
    p.add_argument("--taus-ms", default=None, help="MCTS time constants, comma-separated (default: the preset's)")
    p.add_argument("--no-crop", action="store_true", help="MCTS: skip the centre crop to multiples of 40")
    p.add_argument("--max-rows", type=int, default=None,
                   help="MCTS/Tencode: drop rows >= this (default for eventgem conventions: EventGeM's "
                        "per-sensor rule, 240 of a DAVIS346's 260 rows, all rows elsewhere, e.g. NSAVP's "
                        "480x640; 0 keeps all rows)")
    p.add_argument("--history", action="store_true",
                   help="superevent MCTS: carry pixel stamps across windows (events2ts-style)")
    p.add_argument("--compat", choices=("eventgem-0.1.0",), default=None, help="Tencode: reproduce EventGeM 0.1.0")
    p.add_argument("--order", choices=R.POLARITY_ORDERS, default="pos_neg",
                   help="histogram/ecdpt-input channel order (default pos_neg, the offline order)")
    add_window_arguments(p)
    add_source_arguments(p)
    p.add_argument("--batch-size", type=int, default=8, help="windows per compiled call (default 8)")
    p.add_argument("--out", required=True, help="output .npz")
    p.add_argument("--png", metavar="DIR", default=None, help="also write one PNG per window to DIR")
    p.add_argument("--quiet", action="store_true", help="no progress bar or summary")


def spec_from_args(args) -> RepresentationSpec:
    overrides = {}
    if args.taus_ms:
        try:
            overrides["taus_ms"] = tuple(float(v) for v in args.taus_ms.split(","))
        except ValueError:
            raise EventGemError(f"--taus-ms must be comma-separated numbers, got {args.taus_ms!r}") from None
    if args.no_crop:
        overrides["crop_multiple"] = None
    max_rows = None if args.max_rows == 0 else args.max_rows
    if args.max_rows is not None and args.max_rows < 0:
        raise EventGemError(f"--max-rows must be >= 0, got {args.max_rows}")
    if args.max_rows is not None:
        overrides["max_rows"] = max_rows
    mcts = R.mcts_preset(args.preset, **overrides)
    tencode_rows = R.SENSOR_ROWS if args.max_rows is None else max_rows
    return RepresentationSpec(kind=args.kind, order=args.order, mcts=mcts, history=args.history,
                              tencode_max_rows=tencode_rows, compat=args.compat)


def run(args) -> int:
    spec = spec_from_args(args)
    if not args.out.endswith(".npz"):
        raise EventGemError(f"--out must end in .npz, got {args.out!r}")
    source = open_source(args)
    report = FilterReport()
    batch = build_frames(source, spec, **window_kwargs(args), batch_size=args.batch_size, report=report,
                         progress=not args.quiet)
    save_frames(args.out, batch, spec, sensor_hw=(source.height, source.width))
    if args.png:
        os.makedirs(args.png, exist_ok=True)
        for i, frame in enumerate(batch.frames):
            write_png(os.path.join(args.png, f"{args.kind}_{i:06d}.png"), frame, spec)
    if not args.quiet:
        print(report.summary(), file=sys.stderr)
        print(f"wrote {args.out}: frames {batch.frames.shape} ({spec.describe()})"
              + (f"; PNGs in {args.png}" if args.png else ""), file=sys.stderr)
    return 0


def to_image(frame: np.ndarray, spec: RepresentationSpec) -> np.ndarray:
    """An 8-bit RGB picture of one frame for a person to look at."""
    f = np.asarray(frame, np.float32)
    if spec.kind == "tencode":
        return np.asarray(R.tencode_to_uint8(f))
    if spec.kind in ("histogram", "ecdpt-input"):
        v = (f + 1) / 2 if spec.kind == "ecdpt-input" else f / max(float(np.percentile(f, 99.5)), 1.0)
        pos, neg = (0, 1) if spec.order == "pos_neg" else (1, 0)
        rgb = np.stack([v[..., pos], np.zeros_like(v[..., 0]), v[..., neg]], -1)
        return (np.clip(rgb, 0, 1) * 255).astype(np.uint8)
    # MCTS: the channels as a 2 x T grid (polarity rows, tau columns), grey levels.
    t = spec.mcts.channels // 2
    h, w = f.shape[:2]
    tiles = f.reshape(h, w, 2, t).transpose(2, 0, 3, 1).reshape(2 * h, t * w)
    g = (np.clip(tiles, 0, 1) * 255).astype(np.uint8)
    return np.repeat(g[..., None], 3, -1)


def write_png(path, frame, spec) -> None:

    if not cv2.imwrite(path, to_image(frame, spec)[..., ::-1]):
        raise EventGemError(f"{path}: could not write PNG")
