"""``python -m weights_convert MODEL SRC DST_DIR``: convert an authors' checkpoint."""

from __future__ import annotations

import argparse
import sys

from eventgem_jax.errors import EventGemError

# Each converter module exposes NAME, HELP, add_arguments(parser) and run(args), or a list
# COMMANDS of objects with those four attributes (one module, several checkpoints).
CONVERTERS: list[str] = ["ecdpt", "superevent", "depthanyevent", "e2vid", "apgem", "lens", "eventvlad"]


def main(argv=None) -> int:
    import importlib

    parser = argparse.ArgumentParser(prog="python -m weights_convert",
                                     description="Convert the authors' PyTorch checkpoints to eventgem-jax weights.")
    sub = parser.add_subparsers(dest="model", required=True, metavar="MODEL")
    for modname in CONVERTERS:
        mod = importlib.import_module(f"weights_convert.{modname}")
        for cmd in getattr(mod, "COMMANDS", [mod]):
            p = sub.add_parser(cmd.NAME, help=cmd.HELP, description=cmd.HELP)
            p.add_argument("src", help="the authors' checkpoint file")
            p.add_argument("dst", help="output weights directory (must not exist unless --overwrite)")
            p.add_argument("--overwrite", action="store_true", help="replace an existing output directory")
            cmd.add_arguments(p)
            p.set_defaults(func=cmd.run)
    args = parser.parse_args(argv)
    try:
        args.func(args)
    except EventGemError as exc:
        print(f"weights_convert: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
