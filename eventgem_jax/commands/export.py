"""``eventgem export``: the per-window query as a ``jax.export`` artefact.

The artefact (a directory, format 3; see :mod:`eventgem_jax.deploy.artefact` and
:mod:`eventgem_jax.deploy.query` for every input and output) holds the query as a chain of
serialized stage functions, representations -> global [-> keypoints [-> depth]] -> rank, with a
manifest of the settings and every signature. Only the representations stage sees the
window's events, and it holds no weights: it is stored once per event capacity of a ladder,
every later stage once with its weights folded in as constants, so each capacity more adds a
small file and no copy of the weights. ``eventgem localize`` runs each window at the smallest
capacity that holds it; a window above the largest is localised on its latest events, flagged.

Choosing the ladder: the largest capacity should hold the busiest window you expect, the
sensor's event rate at the fastest motion and densest texture times the window length (the
demo's generated route in 500 ms windows reached 390,143 events in one window); ``localize
--weights`` on a recording of the route reports ``max_window_events`` and how many windows
each capacity took. Rungs a factor of two apart
(the default: powers of two from 16,384 up to ``--max-capacity``) pad a window by less than
half; each rung costs one compile when the localiser starts (the summary's
``first_call_ms``). ``--fused`` adds the whole chain as one function per capacity
(``query-C.jaxexport``; each repeats the weights), for ``eventgem localize --timing fused``.
The bank size is fixed (``--bank-size`` places; smaller banks are padded). eventgem-d takes
the recurrent Depth AnyEvent state in and out (the localiser threads it). Loading and running
an artefact needs jax only.
"""

from __future__ import annotations

import sys

from eventgem_jax.commands import add_precision_argument, parse_sensor
from eventgem_jax.deploy.common import CHAINS, check_new_output
from eventgem_jax.deploy.export import DEFAULT_MAX_CAPACITY, capacity_ladder, export_query, save_artefact
from eventgem_jax.errors import EventGemError
from eventgem_jax.frames.representations import TENCODE_MODES, tencode_compat

NAME = "export"
HELP = "export the per-window query (events -> representations -> models -> ranked places) with jax.export"
DESCRIPTION = __doc__


def add_arguments(p) -> None:

    p.add_argument("--weights", required=True, metavar="DIR",
                   help="converted weights root (DIR/ecdpt, DIR/superevent, DIR/depthanyevent as the method needs)")
    p.add_argument("--method", choices=tuple(CHAINS), default="global",
                   help="query to export: global (descriptor top-k), eventgem (+ keypoint re-rank), "
                        "eventgem-d (+ depth re-rank), global+depth (global + depth re-rank, no keypoints: the authors' "
                        "--rerank_mode depth), superevent-gem (SuperEvent GeM whitened by the bank's transform, a bank "
                        "input) or eventgem-se (+ mutual-NN keypoint re-rank from the same SuperEvent forward: "
                        "EventGeM HEAD 0611d85) (default global)")
    p.add_argument("--sensor", required=True, metavar="WxH", help="sensor size, e.g. 346x260")
    p.add_argument("--platforms", default="cpu", help="comma-separated lowering targets: cpu,cuda,tpu (default cpu)")
    cap = p.add_mutually_exclusive_group()
    cap.add_argument("--max-capacity", type=int, default=None, metavar="N",
                     help=f"event capacities: powers of two from 16,384 below N, then N (default "
                          f"{DEFAULT_MAX_CAPACITY:,}); a window above N is localised on its latest N events")
    cap.add_argument("--capacities", metavar="LIST", default=None,
                     help="event capacities as a comma-separated list instead, e.g. 16384,65536,262144")
    cap.add_argument("--capacity", type=int, default=None, metavar="N", help="one capacity only (--capacities N)")
    p.add_argument("--bank-size", type=int, default=4096,
                   help="most reference places (default 4096); smaller banks are padded")
    p.add_argument("--top-k", type=int, default=50, help="shortlist / ranked places per window (default 50)")
    p.add_argument("--tencode", choices=tuple(TENCODE_MODES), default="eventgem-0.1.0",
                   help="eventgem-d, global+depth: Tencode convention of the depth stage, as build-bank's --tencode "
                        "(default eventgem-0.1.0)")
    p.add_argument("--fused", action="store_true",
                   help="also store the whole query as one function (for localize --timing fused; repeats the weights)")
    p.add_argument("--out", required=True, metavar="ARTEFACT", help="output artefact directory")
    p.add_argument("--overwrite", action="store_true", help="replace an existing ARTEFACT")
    add_precision_argument(p, note="; recorded in the manifest, the artefact computes at it")


def run(args) -> int:

    check_new_output(args.out, overwrite=args.overwrite)
    hw = parse_sensor(args.sensor)
    platforms = tuple(s.strip() for s in args.platforms.split(",") if s.strip())
    if not platforms:
        raise EventGemError("--platforms is empty; give e.g. cpu,cuda")
    caps = _ladder(args)
    files, manifest = export_query(args.weights, method=args.method, sensor_hw=hw, capacities=caps,
                                   bank_size=args.bank_size, top_k=args.top_k, platforms=platforms,
                                   fused=args.fused, compat=tencode_compat(args.tencode))
    save_artefact(args.out, files, manifest, overwrite=args.overwrite)
    size = sum(len(b) for b in files.values())
    rungs = [len(files[f]) for f in manifest["stages"][0]["files"].values()]
    print(f"artefact: {args.method} for {', '.join(manifest['platforms'])}, stages "
          f"{' -> '.join(s['name'] for s in manifest['stages'])}{' + fused' if args.fused else ''}, "
          f"capacities {', '.join(f'{c:,}' for c in caps)} (the representations stage: {min(rungs):,} to "
          f"{max(rungs):,} bytes each), {size:,} bytes -> {args.out}", file=sys.stderr)
    return 0


def _ladder(args) -> tuple[int, ...]:
    if args.capacity is not None:
        return capacity_ladder(capacities=[args.capacity])
    if args.capacities is not None:
        try:
            caps = [int(v) for v in args.capacities.split(",") if v.strip()]
        except ValueError:
            raise EventGemError(f"--capacities must be comma-separated event counts, got {args.capacities!r}") from None
        return capacity_ladder(capacities=caps)
    return capacity_ladder(max_capacity=args.max_capacity)
