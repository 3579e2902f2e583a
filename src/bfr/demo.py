"""``bfr demo``: the smallest end-to-end run of what exists (grows with every issue)."""
from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="run the embedded end-to-end demo",
                       description="Attach BFR to a small host and certify the exact identity.")
    p.add_argument("--out", default="runs/demo", help="output folder (default: runs/demo)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    print("bfr demo: nothing to run yet")
    return 0
