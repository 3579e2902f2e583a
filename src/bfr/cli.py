"""The ``bfr`` command.

Each sub-command lives beside the code it drives and exposes ``register(subparsers)``, which adds
its parser and sets ``func`` (called with the parsed namespace, returns an exit code). This file
only lists those modules, so adding a command is one line here.

Errors a user can fix (a bad file, flag, name or folder: :data:`USER_ERRORS`) end the command here
with one ``error: ...`` line on stderr and exit status 2; ``--debug`` shows the traceback instead.
Ctrl-C ends it with status 130 and one line.
"""
from __future__ import annotations

import argparse
import importlib
import logging
import sys

from bfr.data.errors import UnknownNameError

#: Exceptions that report a user mistake (malformed input, bad flag, unknown name, unusable folder); their
#: message names the file, line, key or flag. Anything else (a bare ``KeyError`` included) is a bug and
#: keeps its traceback.
USER_ERRORS = (ValueError, OSError, UnknownNameError)

#: Modules that contribute sub-commands -> the sub-commands each adds, in the order ``bfr --help``
#: lists them (``tests/test_cli_flags.py`` checks this table against what each module registers).
COMMAND_MODULES = {
    "bfr.demo": ("demo",),
    "bfr.zoo": ("models",),
    "bfr.sim.cli": ("sim",),
    "bfr.data.cli": ("data",),
    "bfr.corrupt.cli": ("corrupt",),
    "bfr.eval.cli": ("eval",),
    "bfr.models.cli": ("eval-host",),
    "bfr.training.cli": ("train-host", "repair", "finetune"),
    "bfr.training.history": ("history",),
    "bfr.bench.grid": ("grid",),
    "bfr.bench.report": ("report",),
    "bfr.bench.profile": ("profile",),
    "bfr.bench.diagnose": ("diagnose",),
}


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The ``bfr`` parser. With ``command`` (a sub-command's name) only the module that adds it is
    imported, so a command loads only what it needs (``bfr eval kitti`` never imports torch or the
    corruption suite); without it, or for an unknown name, every module is."""
    parser = argparse.ArgumentParser(
        prog="bfr",
        description="Boundary Feature Repair: make a frozen camera-LiDAR 3D detector robust "
        "to corrupted sensors without retraining it.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    parser.add_argument("--debug", action="store_true",
                        help="show the full traceback of an error instead of its one-line message (default: off)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    owners = [m for m, commands in COMMAND_MODULES.items() if command in commands] or list(COMMAND_MODULES)
    for name in owners:
        importlib.import_module(name).register(sub)
    _accept_debug_everywhere(sub)
    return parser


def _accept_debug_everywhere(sub: argparse._SubParsersAction) -> None:
    """Let ``--debug`` also follow a sub-command (``bfr grid ... --debug``), at any depth."""
    for parser in sub.choices.values():
        parser.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                            help="show the full traceback of an error (default: off)")
        for action in parser._subparsers._group_actions if parser._subparsers else []:
            if isinstance(action, argparse._SubParsersAction):
                _accept_debug_everywhere(action)


def main(argv: list[str] | None = None, report_errors: bool | None = None) -> int:
    """Run the ``bfr`` command line ``argv`` (default ``sys.argv[1:]``); returns the exit status.

    With ``report_errors`` (the default when ``argv`` is None, i.e. when run as the ``bfr`` command), a
    user error prints one ``error: ...`` line and returns 2, Ctrl-C one line and 130; otherwise
    (a Python caller passing ``argv``) the exception propagates, as it does with ``--debug``.
    """
    words = sys.argv[1:] if argv is None else argv
    parser = build_parser(next((w for w in words if not w.startswith("-")), None))  # global flags take no value
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
    )
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    if report_errors is None:
        report_errors = argv is None
    from tqdm.contrib.logging import logging_redirect_tqdm

    try:
        with logging_redirect_tqdm():  # log lines print above the progress bars instead of through them
            return int(args.func(args) or 0)
    except USER_ERRORS as exc:
        if args.debug or not report_errors:
            raise
        _close_progress_bars()
        print(f"error: {error_message(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:
        if args.debug or not report_errors:
            raise
        _close_progress_bars()
        print(f"interrupted: {exc.args[0] if exc.args else 'rerun the same command to resume'}", file=sys.stderr)
        return 130


def _close_progress_bars() -> None:
    """Close the progress bars an error left open, so that the error starts a line of its own (on a
    terminal the closed bar is erased; in a log it ends its line)."""
    from tqdm import tqdm

    bars = list(getattr(tqdm, "_instances", ()))
    for bar in bars:
        bar.close()
    if bars and not sys.stderr.isatty():
        print(file=sys.stderr)


def error_message(exc: BaseException) -> str:
    """The one-line message of a user error (a ``KeyError``'s without its quotes)."""
    text = exc.args[0] if isinstance(exc, KeyError) and exc.args else str(exc)
    return " ".join(str(text).split()) or type(exc).__name__


if __name__ == "__main__":
    sys.exit(main())
