"""``eventgem localize``: stream a recording window by window against a reference bank.

One JSON line per window on stdout, flushed as it is written: ``window``, ``t_start_us``,
``place`` (bank index), ``place_t_start_us``, ``position`` (null without a pose track),
``score`` (cosine similarity for global, 1 - the re-ranked distance for eventgem and
eventgem-d), ``latency_ms``; a window the artefact's capacity cannot hold gives
``{"window", "t_start_us", "error"}`` instead. The last line is ``{"summary": ...}``: per
stage mean / median / p95 / max in ms, and the windows whose end-to-end time exceeded the
window length. The stages are read, pad, then with ``--timing stages`` (default) the query's
own: representations, global, keypoints (eventgem, eventgem-d), depth (eventgem-d), rank, each
waited for and timed on its own; then query (their sum) and end_to_end. ``--timing fused``
runs the query as one function (an artefact exported with ``--fused``, or one jit of the whole
chain with ``--weights``) and reports query only. --weights and --artefact give the same stage
names. eventgem-d with a recurrent depth model carries its state from window to window,
starting from zeros.
"""

from __future__ import annotations

import json
import sys

from eventgem_jax.commands import add_source_arguments, open_source
from eventgem_jax.errors import EventGemError

NAME = "localize"
HELP = "online localiser: per-window best place of a recording against a bank (JSON lines)"
DESCRIPTION = __doc__


def add_arguments(p) -> None:
    p.add_argument("--bank", required=True, metavar="BANK_DIR", help="a bank from eventgem build-bank")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--weights", metavar="DIR", help="run the Python model code (jit) with these weights")
    g.add_argument("--artefact", metavar="ARTEFACT", help="run an artefact from eventgem export (jax only)")
    p.add_argument("--source", required=True, dest="file", metavar="FILE", help="event recording to stream")
    p.add_argument("--realtime", action="store_true", help="pace windows at the recorded rate")
    p.add_argument("--timing", choices=("stages", "fused"), default="stages",
                   help="stages: run and time the query stage by stage (default); fused: as one function "
                        "(an artefact needs export --fused)")
    p.add_argument("--top-k", type=int, default=50,
                   help="--weights: shortlist / ranked places per window (default 50, EventGeM's k)")
    p.add_argument("--max-windows", type=int, default=None, help="stop after N windows")
    p.add_argument("--hot-pixels", metavar="FILE", default=None,
                   help="hot-pixel list to remove (the bank records how many it removed; they must agree)")
    add_source_arguments(p)


def run(args) -> int:
    from eventgem_jax import deploy as D
    from eventgem_jax.windows import load_hot_pixels

    if args.file.startswith("tcp://"):
        raise EventGemError("live tcp:// sources are not supported yet; replay a recording file")
    if args.max_windows is not None and args.max_windows <= 0:
        raise EventGemError(f"--max-windows must be positive, got {args.max_windows}")
    bank = D.load_bank(args.bank)
    source = open_source(args)
    hw = (source.height, source.width)
    if args.artefact:
        art = D.Artefact(args.artefact, timing=args.timing)
        man = art.manifest
        if list(man["sensor_hw"]) != list(hw):
            raise EventGemError(f"the artefact is for a {man['sensor_hw'][1]}x{man['sensor_hw'][0]} sensor, the "
                                f"source is {hw[1]}x{hw[0]}")
        D.check_compatible(bank, weights=man["weights"], method=man["method"], sensor_hw=hw, what="the artefact",
                           depth_compat=man["depth_compat"])
        query, capacity, bank_size = art, man["capacity"], man["bank_size"]
    else:
        if args.top_k <= 0:
            raise EventGemError(f"--top-k must be positive, got {args.top_k}")
        compat = bank.manifest.get("depth_compat")
        query, fp = D.live_query(args.weights, sensor_hw=hw, top_k=min(args.top_k, bank.size), method=bank.method,
                                 timing=args.timing, compat=compat)
        D.check_compatible(bank, weights=fp, method=bank.method, sensor_hw=hw, what="--weights", depth_compat=compat)
        capacity, bank_size = None, None
    w = bank.manifest["window"]
    hot = None if args.hot_pixels is None else load_hot_pixels(args.hot_pixels)
    if (0 if hot is None else len(hot)) != w["hot_pixels"]:
        raise EventGemError(f"the bank was built removing {w['hot_pixels']} hot pixels but this run removes "
                            f"{0 if hot is None else len(hot)}: pass the same --hot-pixels file")
    kw = {"window_us": w["window_us"], "offset_us": None, "max_windows": args.max_windows, "hot_pixels": hot}
    summary = D.localize(source, bank, query, capacity=capacity, window_kw=kw, realtime=args.realtime,
                         bank_size=bank_size)
    sys.stdout.write(json.dumps({"summary": summary}) + "\n")
    sys.stdout.flush()
    s = summary["stages"].get("end_to_end")
    if s:
        print(f"localize: {summary['windows']} windows, {summary['hz']:.1f} Hz; end to end mean {s['mean_ms']:.1f} "
              f"ms, p95 {s['p95_ms']:.1f} ms, max {s['max_ms']:.1f} ms; {summary['over_budget']} over the "
              f"{summary['window_budget_ms']:.0f} ms budget", file=sys.stderr)
    return 0
