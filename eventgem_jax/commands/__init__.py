"""Subcommands of the ``eventgem`` CLI (one module each) and their shared options."""

from __future__ import annotations

import numpy as np

from eventgem_jax import precision
from eventgem_jax.distributed import DEFAULT_PEER_TIMEOUT_S, Cluster, gather_arrays, initialize
from eventgem_jax.errors import EventGemError
from eventgem_jax.events.container import TIME_UNITS
from eventgem_jax.events.readers import FORMATS, open_events
from eventgem_jax.frames.build import expected_windows
from eventgem_jax.frames.windows import DEFAULT_MAX_CAPACITY, load_hot_pixels, parse_size


def add_source_arguments(p) -> None:
    """Options every command that reads an event recording accepts."""
    p.add_argument("--format", choices=FORMATS, default="auto", help="event file format (default: from the file)")
    p.add_argument("--sensor", metavar="WxH", help="sensor size, e.g. 346x260 (default: from the file)")
    p.add_argument("--time-unit", choices=TIME_UNITS, default="auto",
                   help="raw timestamp unit (default: per format; see README)")
    p.add_argument("--topic", metavar="NAME", default=None,
                   help="ROS bag: the event topic to read (default: the bag's one event topic)")


def parse_sensor(text):
    return parse_size(text, what="--sensor")


def open_source(args):
    return open_events(args.file, format=args.format, sensor_hw=parse_sensor(args.sensor), time_unit=args.time_unit,
                       topic=getattr(args, "topic", None))


def add_precision_argument(p, *, default: str | None = precision.DEFAULT, note: str = "") -> None:
    """``--precision float32|bfloat16``: the networks' compute precision (:mod:`eventgem_jax.precision`).

    The CLI puts the chosen precision in force around the command (``eventgem_jax.cli``), so every
    model the command loads computes at it; ``default`` None leaves the choice to the command
    (``localize``: the artefact's own)."""
    p.add_argument("--precision", choices=precision.NAMES, default=default,
                   help="the networks' compute precision: float32 (full float32 on every backend, the golden "
                        "parity) or bfloat16 (convolution / attention / MLP matmuls in bfloat16 with float32 "
                        "parameters; norms, softmax, GeM, normalisation, keypoint scores and recurrent states stay "
                        "float32; for GPUs / TPUs, emulated and slower on CPU; measured cost: "
                        "experiments/results/precision.md)" + (f" (default {default})" if default else "") + note)


def add_window_arguments(p) -> None:
    """Windowing options (Event-LAB convention)."""
    p.add_argument("--window-ms", type=float, default=50.0, help="window length in ms (default 50)")
    p.add_argument("--offset-s", type=float, default=None,
                   help="absolute start of the first window in seconds, as dataset offsets are given "
                        "(default: the first event)")
    p.add_argument("--events-per-window", type=int, default=None,
                   help="fixed-event-count windows instead of time windows")
    p.add_argument("--max-windows", type=int, default=None, help="stop after N windows")
    p.add_argument("--hot-pixels", metavar="FILE", default=None,
                   help="hot-pixel list (Brisbane-Event-VPR format: one 'x, y' per line) to remove")
    p.add_argument("--max-capacity", type=int, default=DEFAULT_MAX_CAPACITY,
                   help=f"most events one window may hold (default {DEFAULT_MAX_CAPACITY:,}); a larger "
                        f"window is an error, never truncated")


def window_kwargs(args) -> dict:

    if args.window_ms is not None and not args.window_ms > 0:
        raise EventGemError(f"--window-ms must be positive, got {args.window_ms}")
    if args.max_windows is not None and args.max_windows <= 0:
        raise EventGemError(f"--max-windows must be positive, got {args.max_windows}")
    window_us = int(round(args.window_ms * 1000))
    if window_us <= 0:
        raise EventGemError(f"--window-ms {args.window_ms} is shorter than 1 us")
    if args.max_capacity <= 0:
        raise EventGemError(f"--max-capacity must be positive, got {args.max_capacity}")
    if args.events_per_window is not None and args.events_per_window <= 0:
        raise EventGemError(f"--events-per-window must be positive, got {args.events_per_window}")
    return dict(
        max_capacity=args.max_capacity,
        window_us=window_us,
        offset_us=None if args.offset_s is None else int(round(args.offset_s * 1e6)),
        events_per_window=args.events_per_window,
        max_windows=args.max_windows,
        hot_pixels=None if args.hot_pixels is None else load_hot_pixels(args.hot_pixels),
    )


def add_distributed_arguments(p) -> None:
    """Options of the commands that run as N cooperating processes (:mod:`eventgem_jax.distributed`)."""
    g = p.add_argument_group("several processes (JAX's distributed runtime; one process needs none of these)")
    g.add_argument("--coordinator", metavar="HOST:PORT", default=None,
                   help="process 0's address, the same for every process (with --num-processes and --process-id)")
    g.add_argument("--num-processes", type=int, default=None, metavar="N", help="how many processes the run has")
    g.add_argument("--process-id", type=int, default=None, metavar="I", help="this process's index, 0 .. N-1")
    g.add_argument("--distributed", action="store_true",
                   help="join the run JAX finds in the environment (jax.distributed.initialize's cluster "
                        "detection: SLURM, Open MPI, Cloud TPU, JAX_COORDINATOR_ADDRESS); implied by a SLURM or "
                        "Open MPI job of more than one task")
    g.add_argument("--peer-timeout", type=int, default=DEFAULT_PEER_TIMEOUT_S, metavar="S",
                   help=f"seconds to wait for the other processes (joining, barriers) and after which a silent "
                        f"one counts as dead (default {DEFAULT_PEER_TIMEOUT_S})")


def join_run(args) -> Cluster:
    """Joins the distributed run the options describe (nothing for one process)."""
    return initialize(coordinator=args.coordinator, num_processes=args.num_processes, process_id=args.process_id,
                      auto=args.distributed, timeout_s=args.peer_timeout)


def window_share(cluster: Cluster, source, kw: dict) -> dict | None:
    """This process's windowing options in a distributed run: ``kw`` (from :func:`window_kwargs`)
    with ``skip_windows`` and a ``max_windows`` cap for its contiguous share (None: an empty
    share). The last process reads to the end, so the shares tile the windows exactly."""
    if cluster.count == 1:
        return kw
    n = expected_windows(source, window_us=kw.get("window_us"), offset_us=kw.get("offset_us"),
                         events_per_window=kw.get("events_per_window"), max_windows=kw.get("max_windows"))
    start, stop = cluster.share(n)
    if stop == 0:
        return None
    cap = kw.get("max_windows")
    return {**kw, "skip_windows": start,
            "max_windows": cap if stop is None else (stop if cap is None else min(cap, stop))}


def gather_rows(cluster: Cluster, arrays: dict | None, what: str) -> dict | None:
    """Every process's rows of ``{name: (n, ...) array}`` concatenated in process order (None
    where no process had any)."""
    if cluster.count == 1:
        return arrays
    parts = [g for g in gather_arrays(arrays or {}, what=what) if g]
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]} if parts else None
