"""``eventgem export``: the per-window query as a ``jax.export`` artefact.

The artefact (a directory, format 2; see :mod:`eventgem_jax.deploy.artefact` and
:mod:`eventgem_jax.deploy.query` for every input and output)
holds one serialized function per stage of the query, representations -> global [-> keypoints
[-> depth]] -> rank, each with its weights folded in as constants, and a manifest with the
settings and every signature; ``--fused`` adds the whole chain as one more function
(``query.jaxexport``, which repeats the weights), for ``eventgem localize --timing fused``.
Shapes are fixed: ``--capacity`` events per window and ``--bank-size`` places. eventgem-d
takes the recurrent Depth AnyEvent state in and out (the localiser threads it). Loading and
running an artefact needs jax only.
"""

from __future__ import annotations

import sys

from eventgem_jax.commands import parse_sensor
from eventgem_jax.deploy.common import METHODS, check_new_output
from eventgem_jax.deploy.export import export_query, save_artefact
from eventgem_jax.errors import EventGemError

NAME = "export"
HELP = "export the per-window query (events -> representations -> models -> ranked places) with jax.export"
DESCRIPTION = __doc__


def add_arguments(p) -> None:

    p.add_argument("--weights", required=True, metavar="DIR",
                   help="converted weights root (DIR/ecdpt, DIR/superevent, DIR/depthanyevent as the method needs)")
    p.add_argument("--method", choices=METHODS, default="global",
                   help="query to export: global (descriptor top-k), eventgem (+ keypoint re-rank), "
                        "eventgem-d (+ depth re-rank) (default global)")
    p.add_argument("--sensor", required=True, metavar="WxH", help="sensor size, e.g. 346x260")
    p.add_argument("--platforms", default="cpu", help="comma-separated lowering targets: cpu,cuda,tpu (default cpu)")
    p.add_argument("--capacity", type=int, default=1 << 17,
                   help="fixed events per window (default 131072); a larger window is reported, never truncated")
    p.add_argument("--bank-size", type=int, default=4096,
                   help="most reference places (default 4096); smaller banks are padded")
    p.add_argument("--top-k", type=int, default=50, help="shortlist / ranked places per window (default 50)")
    p.add_argument("--tencode", choices=("eventgem-0.1.0", "paper"), default="eventgem-0.1.0",
                   help="eventgem-d: Tencode convention of the depth stage, as build-bank's --tencode "
                        "(default eventgem-0.1.0)")
    p.add_argument("--fused", action="store_true",
                   help="also store the whole query as one function (for localize --timing fused; repeats the weights)")
    p.add_argument("--out", required=True, metavar="ARTEFACT", help="output artefact directory")
    p.add_argument("--overwrite", action="store_true", help="replace an existing ARTEFACT")


def run(args) -> int:

    check_new_output(args.out, overwrite=args.overwrite)
    hw = parse_sensor(args.sensor)
    platforms = tuple(s.strip() for s in args.platforms.split(",") if s.strip())
    if not platforms:
        raise EventGemError("--platforms is empty; give e.g. cpu,cuda")
    files, manifest = export_query(args.weights, method=args.method, sensor_hw=hw, capacity=args.capacity,
                                   bank_size=args.bank_size, top_k=args.top_k, platforms=platforms,
                                   fused=args.fused, compat=None if args.tencode == "paper" else args.tencode)
    save_artefact(args.out, files, manifest, overwrite=args.overwrite)
    size = sum(len(b) for b in files.values())
    print(f"artefact: {args.method} for {', '.join(manifest['platforms'])}, stages "
          f"{' -> '.join(s['name'] for s in manifest['stages'])}{' + fused' if args.fused else ''}, "
          f"{size:,} bytes -> {args.out}", file=sys.stderr)
    return 0
