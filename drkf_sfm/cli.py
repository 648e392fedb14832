"""The ``drkf-sfm`` command: one sub-command per stage, each a thin call into the package.

Each stage module defines ``register(subparsers)``, which adds its sub-command(s) and sets
``func`` on the parser. User mistakes raise ``UserError`` and print as one line.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from . import __version__
from .errors import UserError

# Modules that add sub-commands; a module that is missing (optional part) is skipped.
COMMAND_MODULES = (
    "drkf_sfm.features.cli",
    "drkf_sfm.matching.cli",
    "drkf_sfm.sfm.cli",
    "drkf_sfm.export.cli",
    "drkf_sfm.bench.cli",
    "drkf_sfm.bench.bev_cli",
    "drkf_sfm.train.cli",
    "drkf_sfm.sim.cli",
    "drkf_sfm.steerers.cli",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="drkf-sfm",
        description="Rotation-robust learned features (DRKF) and geo-registered drone SfM.")
    parser.add_argument("--version", action="version", version=f"drkf-sfm {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as e:
            if e.name == name:
                continue
            raise
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    try:
        result = args.func(args)
    except UserError as e:
        print(f"drkf-sfm {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"\ndrkf-sfm {args.command}: interrupted; finished work is saved, "
              "run the same command again to continue.", file=sys.stderr)
        return 130
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
