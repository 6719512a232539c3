"""``eventgem convert IN OUT``: any readable recording or bag to .npz or the Event-LAB HDF5 layout."""

from __future__ import annotations

import os
import sys

from eventgem_jax.commands import add_source_arguments, open_source
from eventgem_jax.errors import EventGemError
from eventgem_jax.events.convert import convert

NAME = "convert"
HELP = "convert a recording or a ROS bag to .npz or the Event-LAB HDF5 layout (streaming, atomic)"
DESCRIPTION = HELP + """

IN: any file eventgem reads (.npz .npy .h5 .aedat4 .raw EVT 2.0/3.0 .txt) or a ROS 1 / ROS 2 bag
(--topic picks the event topic where there are several).
OUT.npz: x, y uint16, t int64 microseconds, p uint8 (1 = positive), sensor_hw [H, W].
OUT.h5 / OUT.hdf5: events/{x,y,t,p} (x, y uint16, t uint64, p uint8), events.attrs height/width,
t.attrs unit: nanoseconds by default (Event-LAB's Brisbane-Event-VPR and NSAVP files), --t-unit us
for Event-LAB's Fast-and-Slow layout.
Events outside the sensor are dropped and counted; the output appears only when complete.
"""


def add_arguments(p) -> None:
    p.add_argument("file", metavar="IN", help="event recording or ROS bag (file, or a ROS 2 bag folder)")
    p.add_argument("out", metavar="OUT", help="output .npz, .h5 or .hdf5")
    add_source_arguments(p)
    p.add_argument("--t-start", type=float, default=None, metavar="S",
                   help="keep events at or after this absolute time in seconds")
    p.add_argument("--t-end", type=float, default=None, metavar="S", help="keep events before this time (s)")
    p.add_argument("--t-unit", choices=("ns", "us"), default="ns",
                   help="HDF5 output: unit of t (default ns, as Event-LAB's Brisbane-Event-VPR files)")
    p.add_argument("--force", action="store_true", help="replace OUT if it exists")
    p.add_argument("--quiet", action="store_true", help="no progress bar or summary")


def run(args) -> int:
    if os.path.exists(args.out) and not args.force:
        raise EventGemError(f"{args.out}: exists (pass --force to replace it)")
    source = open_source(args)
    us = lambda s: None if s is None else int(round(s * 1e6))  # noqa: E731
    r = convert(source, args.out, t_start_us=us(args.t_start), t_end_us=us(args.t_end), t_unit=args.t_unit,
                progress=not args.quiet)
    if not args.quiet:
        print(f"wrote {args.out}: {r.written:,} events of {r.events_read:,} read, "
              f"{source.width}x{source.height} (W x H)", file=sys.stderr)
        if r.written:
            print(f"time:    {r.t_first_us / 1e6:.6f} s .. {r.t_last_us / 1e6:.6f} s", file=sys.stderr)
        for n, what in ((r.out_of_sensor, "events outside the sensor, dropped"),
                        (r.outside_time, "events outside --t-start/--t-end, left out"),
                        (r.backward_steps, "timestamps going backwards (kept in stream order; the windowing "
                                           "rejects such a stream)")):
            if n:
                print(f"warning: {n:,} {what}", file=sys.stderr)
    return 0
