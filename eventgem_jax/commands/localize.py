"""``eventgem localize``: stream a recording or a live source window by window against a bank.

One JSON line per window on stdout, flushed as it is written: ``window``, ``t_start_us``,
``place`` (bank index), ``place_t_start_us``, ``position`` (null without a pose track),
``score`` (cosine similarity for global, 1 - the re-ranked distance for eventgem,
eventgem-d and global+depth), ``capacity`` (the event capacity it ran at: the smallest of the artefact's, or of
the offline pipeline's buckets for --weights, that holds it), ``latency_ms``; a window above the
largest capacity C is localised on its latest C events and says so in ``truncated`` ({"events",
"kept", "rule"}). The last line is ``{"summary": ...}``: per
stage mean / median / p95 / max in ms, and the windows whose end-to-end time exceeded the
window length. The stages are read, pad, then with ``--timing stages`` (default) the query's
own: representations, global, keypoints (eventgem, eventgem-d), depth (eventgem-d, global+depth), rank, each
waited for and timed on its own; then query (their sum) and end_to_end. ``--timing fused``
runs the query as one function (an artefact exported with ``--fused``, or one jit of the whole
chain with ``--weights``) and reports query only. --weights and --artefact give the same stage
names. A depth method with a recurrent depth model carries its state from window to window,
starting from zeros.

Stream events are lines with an ``event`` key:

  stall             no packet for --stall-timeout s (live sources; repeated each period while
                    it lasts; ``action`` "waiting", or "end" once --stall-abort is reached)
  resumed           packets arrive again after a stall
  malformed         events dropped because their timestamps go backwards, or counted because
                    they fall outside the sensor (the windowing drops those, as for files):
                    ``count``, ``reason``; the window position and latency stats are kept
  error             the reader failed (truncated or corrupt file): the lines before it stand
  interrupted       Ctrl-C: the window in progress (not localised); the summary follows
  ended_mid_window  the stream ended inside a window: a partial window is not a window
                    (Event-LAB), so it is not localised; ``window``, ``t_start_us``, ``events``

The summary also holds ``end`` ("end of file", "disconnected", "stall abort", "max windows",
"error", "interrupted"), ``error``, ``ended_mid_window``, ``partial_window_events``, ``stalls``,
``malformed_dropped``, and for sizing an artefact's capacity ladder ``capacities`` (per
capacity: ``windows`` run at it, ``first_call_ms`` its first call, compile included, and
``compiled``: "before the stream" (every capacity of an artefact, the smallest for --weights)
or "in the stream"), ``largest_capacity``, ``truncated_windows`` and ``max_window_events``.

A live source is ``--source tcp://HOST:PORT``: a dv-processing NetworkWriter or DV's network
output (needs the ``live`` extra: pip install 'eventgem-jax[live]'); the sensor size is the
stream's; packets are queued from the moment of connecting, so none is lost while the model
compiles. For a live source the read stage starts when the localiser takes the packet that
completes the window (the wait for the sender is excluded). dv-processing 2.0.4 aborts the
whole process on a packet whose bytes do not parse (its reader thread throws); the lines
already written stand.

Exit status: 0 when the stream ends (end of file, the sender disconnecting, --max-windows),
also inside a window; 3 after --stall-abort; 2 with ``eventgem: error: ...`` on stderr when
the reader fails mid-stream (after the summary) or on bad input; 130 on Ctrl-C (after the
summary).
"""

from __future__ import annotations

import json
import sys

from eventgem_jax.commands import add_precision_argument, add_source_arguments, open_source, parse_sensor
from eventgem_jax.deploy.artefact import Artefact
from eventgem_jax.deploy.bank import check_compatible, load_bank
from eventgem_jax.deploy.localize import localize
from eventgem_jax.deploy.query import live_query
from eventgem_jax.errors import EventGemError
from eventgem_jax.events.live import open_network, parse_tcp_url
from eventgem_jax.frames.windows import load_hot_pixels

NAME = "localize"
HELP = "online localiser: per-window best place of a recording against a bank (JSON lines)"
DESCRIPTION = __doc__


def add_arguments(p) -> None:
    p.add_argument("--bank", required=True, metavar="BANK_DIR", help="a bank from eventgem build-bank")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--weights", metavar="DIR", help="run the Python model code (jit) with these weights")
    g.add_argument("--artefact", metavar="ARTEFACT", help="run an artefact from eventgem export (jax only)")
    p.add_argument("--source", required=True, dest="file", metavar="FILE|tcp://HOST:PORT",
                   help="event recording to stream, or a live dv-processing network stream")
    p.add_argument("--realtime", action="store_true", help="pace a recording's windows at the recorded rate")
    p.add_argument("--stall-timeout", type=float, default=2.0, metavar="S",
                   help="live source: report a stall after S seconds without a packet (default 2)")
    p.add_argument("--stall-abort", type=float, default=None, metavar="S",
                   help="live source: end the run (exit 3) after S seconds without a packet (default: keep waiting)")
    p.add_argument("--connect-timeout", type=float, default=5.0, metavar="S",
                   help="live source: give up connecting after S seconds (default 5)")
    p.add_argument("--timing", choices=("stages", "fused"), default="stages",
                   help="stages: run and time the query stage by stage (default); fused: as one function "
                        "(an artefact needs export --fused)")
    p.add_argument("--top-k", type=int, default=50,
                   help="--weights: shortlist / ranked places per window (default 50, EventGeM's k)")
    p.add_argument("--max-windows", type=int, default=None, help="stop after N windows")
    p.add_argument("--hot-pixels", metavar="FILE", default=None,
                   help="hot-pixel list to remove (the bank records how many it removed; they must agree)")
    add_source_arguments(p)
    add_precision_argument(p, default=None, note=" (default: float32 with --weights; an --artefact computes at the "
                                                 "precision it was exported at, which --precision may only repeat)")


def run(args) -> int:

    live = args.file.startswith("tcp://")
    if args.max_windows is not None and args.max_windows <= 0:
        raise EventGemError(f"--max-windows must be positive, got {args.max_windows}")
    for name in ("stall_timeout", "stall_abort", "connect_timeout"):
        v = getattr(args, name)
        if v is not None and not v > 0:
            raise EventGemError(f"--{name.replace('_', '-')} must be positive seconds, got {v}")
    if live:

        parse_tcp_url(args.file)  # a malformed address fails before any model loads
        if args.realtime:
            raise EventGemError("--realtime paces a recording; a live source is paced by its sender")
        if args.format != "auto" or args.time_unit != "auto":
            raise EventGemError("--format and --time-unit apply to recordings; a live stream declares its own (us)")
    bank = load_bank(args.bank)
    if live:

        source = open_network(args.file, sensor_hw=parse_sensor(args.sensor), connect_timeout_s=args.connect_timeout)
    else:
        source = open_source(args)
    hw = (source.height, source.width)
    if args.artefact:
        art = Artefact(args.artefact, timing=args.timing)
        man = art.manifest
        if list(man["sensor_hw"]) != list(hw):
            raise EventGemError(f"the artefact is for a {man['sensor_hw'][1]}x{man['sensor_hw'][0]} sensor, the "
                                f"source is {hw[1]}x{hw[0]}")
        exported = (man.get("precision") or {}).get("name", "float32")
        if args.precision is not None and args.precision != exported:
            raise EventGemError(f"the artefact was exported at precision {exported}, not {args.precision}: --precision "
                                f"applies to --weights (re-export with eventgem export --precision {args.precision})")
        check_compatible(bank, weights=man["weights"], method=man["method"], sensor_hw=hw, what="the artefact",
                         depth_compat=man["depth_compat"], precision_name=exported)
        query, bank_size = art, man["bank_size"]
    else:
        if args.top_k <= 0:
            raise EventGemError(f"--top-k must be positive, got {args.top_k}")
        compat = bank.manifest.get("depth_compat")
        query, fp = live_query(args.weights, sensor_hw=hw, top_k=min(args.top_k, bank.size), method=bank.method,
                               timing=args.timing, compat=compat)
        check_compatible(bank, weights=fp, method=bank.method, sensor_hw=hw, what="--weights", depth_compat=compat,
                         precision_name=args.precision or "float32")
        bank_size = None
    w = bank.manifest["window"]
    hot = None if args.hot_pixels is None else load_hot_pixels(args.hot_pixels)
    if (0 if hot is None else len(hot)) != w["hot_pixels"]:
        raise EventGemError(f"the bank was built removing {w['hot_pixels']} hot pixels but this run removes "
                            f"{0 if hot is None else len(hot)}: pass the same --hot-pixels file")
    kw = {"window_us": w["window_us"], "offset_us": None, "max_windows": args.max_windows, "hot_pixels": hot}
    summary = localize(source, bank, query, window_kw=kw, realtime=args.realtime, bank_size=bank_size,
                       stall_timeout_s=args.stall_timeout, stall_abort_s=args.stall_abort)
    sys.stdout.write(json.dumps({"summary": summary}) + "\n")
    sys.stdout.flush()
    s = summary["stages"].get("end_to_end")
    if s:
        print(f"localize: {summary['windows']} windows, {summary['hz']:.1f} Hz; end to end mean {s['mean_ms']:.1f} "
              f"ms, p95 {s['p95_ms']:.1f} ms, max {s['max_ms']:.1f} ms; {summary['over_budget']} over the "
              f"{summary['window_budget_ms']:.0f} ms budget", file=sys.stderr)
    use = ", ".join(f"{int(c):,}: {v['windows']}" for c, v in summary["capacities"].items())
    print(f"localize: windows per event capacity {use}; {summary['truncated_windows']} above the largest "
          f"({summary['largest_capacity']:,}) localised on their latest events; the busiest window held "
          f"{summary['max_window_events']:,}", file=sys.stderr)
    drops = summary["malformed_dropped"]
    print(f"localize: stream ended ({summary['end']}){' inside a window' if summary['ended_mid_window'] else ''}; "
          f"{summary['stalls']} stalls, {drops['backwards']:,} events dropped going backwards in time, "
          f"{drops['out_of_sensor']:,} outside the sensor", file=sys.stderr)
    if summary["end"] == "error":
        raise EventGemError(f"the stream failed after {summary['windows']} windows: {summary['error']}")
    return {"stall abort": 3, "interrupted": 130}.get(summary["end"], 0)
