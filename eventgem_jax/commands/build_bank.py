"""``eventgem build-bank``: a reference traverse's features for the online localiser."""

from __future__ import annotations

import sys

from eventgem_jax.commands import (
    add_distributed_arguments,
    add_precision_argument,
    add_source_arguments,
    add_window_arguments,
    join_run,
    open_source,
    window_kwargs,
)
from eventgem_jax.deploy.bank import build_bank, save_bank
from eventgem_jax.deploy.common import CHAINS, check_new_output
from eventgem_jax.distributed import barrier
from eventgem_jax.errors import EventGemError
from eventgem_jax.evaluation.datasets import read_pose_csv
from eventgem_jax.evaluation.groundtruth import frame_times, positions_at
from eventgem_jax.frames.representations import TENCODE_MODES, tencode_compat

NAME = "build-bank"
HELP = "build a reference bank (descriptors, keypoints, depth, times, positions) for eventgem localize"


def add_arguments(p) -> None:
    p.add_argument("file", metavar="REF_FILE", help="the reference traverse's event file")
    p.add_argument("--weights", required=True, metavar="DIR",
                   help="converted weights root (DIR/ecdpt, DIR/superevent, DIR/depthanyevent as the method needs)")
    p.add_argument("--method", choices=tuple(CHAINS), default="global", help="what to store (default global)")
    p.add_argument("--pose", metavar="CSV", default=None, help="pose track CSV (time + x,y or lat,lon): store "
                   "each window's position, interpolated at its centre")
    p.add_argument("--align", choices=("pose-start", "absolute"), default="pose-start",
                   help="place windows on the pose clock from its first sample (default) or absolutely")
    p.add_argument("--tencode", choices=tuple(TENCODE_MODES), default="eventgem-0.1.0",
                   help="eventgem-d, global+depth: Tencode convention for the depth input (default EventGeM 0.1.0's)")
    p.add_argument("--no-whiten", action="store_true",
                   help="superevent-gem, eventgem-se: store no PCA whitening (the identity; the authors' "
                        "--gem-whiten); by default it is fitted on this bank's GeM descriptors and stored with it")
    p.add_argument("--batch-size", type=int, default=32, help="windows per compiled call (default 32)")
    p.add_argument("--out", required=True, metavar="BANK_DIR", help="output bank directory")
    p.add_argument("--overwrite", action="store_true", help="replace an existing BANK_DIR")
    add_source_arguments(p)
    add_window_arguments(p)
    add_precision_argument(p)
    add_distributed_arguments(p)


def run(args) -> int:
    cluster = join_run(args)
    if cluster.writer:  # process 0 alone writes the bank
        check_new_output(args.out, overwrite=args.overwrite)
    kw = window_kwargs(args)
    if kw["events_per_window"] is not None:
        raise EventGemError("build-bank uses time windows; --events-per-window is not supported")
    kw.pop("events_per_window")
    if args.batch_size <= 0:
        raise EventGemError(f"--batch-size must be positive, got {args.batch_size}")
    open_source(args)  # a bad file fails here, before any model loads
    place = None
    if args.pose:
        pose = read_pose_csv(args.pose)

        def place(n):  # each window's centre time on the pose track
            centres = frame_times(pose, n, kw["window_us"] / 1e6, align=args.align, origin_s=args.offset_s)
            return positions_at(pose, centres), {"kind": pose.kind, "align": args.align, "source": pose.source}

    arrays, manifest = build_bank(lambda: open_source(args), args.weights, method=args.method, window_kw=kw,
                                 place=place, batch_size=args.batch_size, compat=tencode_compat(args.tencode),
                                 whiten=not args.no_whiten)
    if cluster.writer and (manifest.get("whitening") or {}).get("warning"):
        print(f"eventgem: warning: build-bank --method {args.method}: {manifest['whitening']['warning']}",
              file=sys.stderr)
    barrier("build-bank: every share computed")
    if cluster.writer:
        save_bank(args.out, arrays, manifest, overwrite=args.overwrite)
        print(f"bank: {manifest['size']} places ({args.method}) -> {args.out}", file=sys.stderr)
    return 0
