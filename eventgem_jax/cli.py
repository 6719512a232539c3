"""The ``eventgem`` command line. Each subcommand lives in ``eventgem_jax/commands/``.

A command module defines ``NAME``, ``HELP``, ``add_arguments(parser)`` and ``run(args)``.
Bad input surfaces as one line ``eventgem: error: ...`` and exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from eventgem_jax import __version__, distributed, precision
from eventgem_jax.errors import EventGemError

COMMANDS = ["info", "convert", "represent", "describe", "retrieve", "keypoints", "depth", "reconstruct", "evaluate", "train-gem",
            "train-lens", "build-bank",
            "export", "localize", "demo", "paper"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="eventgem",
        description="EventGeM in JAX: event-camera visual place recognition (global descriptor, "
                    "keypoint and depth re-ranking).")
    parser.add_argument("--version", action="version", version=f"eventgem-jax {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMANDS:
        mod = importlib.import_module(f"eventgem_jax.commands.{name.replace('-', '_')}")
        p = sub.add_parser(mod.NAME, help=mod.HELP, description=getattr(mod, "DESCRIPTION", mod.HELP),
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        mod.add_arguments(p)
        p.set_defaults(func=mod.run)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parser.parse_args(argv)
    if distributed.wants_supervisor(args):  # one process of several: its work runs in a watched child
        return distributed.supervise(argv, args)
    distributed.die_with_parent()
    try:
        with precision.use(getattr(args, "precision", None) or precision.DEFAULT):  # --precision (commands/__init__)
            rc = args.func(args)
        distributed.finish()  # a run of several processes: leave it together
    except EventGemError as exc:
        print(f"eventgem: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("eventgem: interrupted", file=sys.stderr)
        return 130
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
