"""The ``bfr`` command.

Each sub-command lives beside the code it drives and exposes ``register(subparsers)``, which adds
its parser and sets ``func`` (called with the parsed namespace, returns an exit code). This file
only lists those modules, so adding a command is one line here.
"""
from __future__ import annotations

import argparse
import importlib
import logging
import sys

#: Modules that contribute sub-commands, in the order ``bfr --help`` lists them.
COMMAND_MODULES = [
    "bfr.demo",
    "bfr.sim.cli",
    "bfr.data.cli",
    "bfr.corrupt.cli",
    "bfr.eval.cli",
    "bfr.training.cli",
    "bfr.bench.grid",
    "bfr.bench.report",
    "bfr.bench.profile",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="bfr",
        description="Boundary Feature Repair: make a frozen camera-LiDAR 3D detector robust "
        "to corrupted sensors without retraining it.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
    )
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
