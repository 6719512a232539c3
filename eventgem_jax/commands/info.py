"""``eventgem info FILE``: what a recording holds."""

from __future__ import annotations

import os

import numpy as np

from eventgem_jax.commands import add_source_arguments, open_source, parse_sensor
from eventgem_jax.events.bags import summarise_bag
from eventgem_jax.events.readers import detect_format

NAME = "info"
HELP = "sensor size, duration, event count, rate and polarity balance of a recording"


def add_arguments(p) -> None:
    p.add_argument("file", help="event recording (.npz .npy .h5 .aedat4 .raw .txt) or ROS bag (.bag, a ROS 2 "
                                "bag folder, .db3, .mcap): a bag lists every topic")
    add_source_arguments(p)


def summarise(source) -> dict:
    """One streaming pass over the file."""
    n = pos = 0
    t_first = t_last = None
    outside = 0
    for c in source.chunks():
        if not len(c):
            continue
        n += len(c)
        pos += int(np.count_nonzero(c.p))
        t_first = int(c.t[0]) if t_first is None else t_first
        t_last = int(c.t[-1])
        outside += int(np.count_nonzero((c.x < 0) | (c.x >= c.width) | (c.y < 0) | (c.y >= c.height)))
    dur = (t_last - t_first) / 1e6 if n else 0.0
    return dict(format=source.format, height=source.height, width=source.width,
                sensor_inferred=getattr(source, "sensor_inferred", False), time_unit=source.time_unit,
                events=n, t_first_us=t_first, t_last_us=t_last, duration_s=dur,
                rate_ev_s=(n / dur if dur > 0 else float("nan")), positive=pos, negative=n - pos,
                outside_sensor=outside, backward_steps=getattr(source, "backward_steps", None))


def _bag_info(args) -> int:
    topics = summarise_bag(args.file, sensor_hw=parse_sensor(args.sensor))
    print(f"file:       {args.file}")
    print("format:     rosbag")
    print(f"topics:     {len(topics)}")
    for name, t in sorted(topics.items()):
        line = f"  {name}  {t['msgtype']}  {t['messages']:,} messages"
        if "events" in t:
            line += f"  {t['events']:,} events  sensor {t['width']}x{t['height']} (W x H)"
            if t.get("encoding"):
                line += f"  encoding {t['encoding']}"
            if t["events"]:
                line += f"  time {t['t_first_us'] / 1e6:.6f} s .. {t['t_last_us'] / 1e6:.6f} s"
            if t.get("backward_steps"):
                line += f"  ({t['backward_steps']:,} timestamps go backwards)"
        print(line)
    return 0


def run(args) -> int:
    if args.format in ("auto", "rosbag") and args.topic is None and os.path.exists(args.file) \
            and detect_format(args.file) == "rosbag":
        return _bag_info(args)
    s = summarise(open_source(args))
    hw = f"{s['width']}x{s['height']} (W x H){' inferred from coordinates' if s['sensor_inferred'] else ''}"
    print(f"file:       {args.file}")
    print(f"format:     {s['format']} (raw time unit: {s['time_unit']})")
    print(f"sensor:     {hw}")
    print(f"events:     {s['events']:,}")
    if s["events"]:
        print(f"time:       {s['t_first_us'] / 1e6:.6f} s .. {s['t_last_us'] / 1e6:.6f} s")
        print(f"duration:   {s['duration_s']:.6f} s")
        print(f"rate:       {s['rate_ev_s'] / 1e6:.3f} Mev/s")
        print(f"polarity:   {s['positive']:,} positive ({100 * s['positive'] / s['events']:.1f} %), "
              f"{s['negative']:,} negative")
    if s["outside_sensor"]:
        print(f"warning:    {s['outside_sensor']:,} events lie outside the sensor and will be dropped")
    if s["backward_steps"]:
        print(f"warning:    {s['backward_steps']:,} timestamps go backwards (the windowing rejects this stream)")
    return 0
