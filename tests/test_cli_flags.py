"""One flag vocabulary across commands: ``--batch-size`` for frames per call, the old spellings still parse."""
from __future__ import annotations

from bfr.cli import build_parser


def test_profile_batch_size_flag_and_old_spelling():
    """``bfr profile`` takes ``--batch-size`` like the training commands; ``--batch`` still parses."""
    parser = build_parser()
    for flag in ("--batch-size", "--batch"):
        args = parser.parse_args(["profile", "--host", "h", "--data", "d", flag, "3"])
        assert args.batch_size == 3


def test_command_table_matches_what_each_module_registers():
    """``bfr.cli.COMMAND_MODULES`` (which module to import for a command) names exactly the sub-commands
    each module adds, so a command never loads another command's module and none goes missing."""
    import argparse
    import importlib

    from bfr.cli import COMMAND_MODULES

    for module, commands in COMMAND_MODULES.items():
        sub = argparse.ArgumentParser().add_subparsers()
        importlib.import_module(module).register(sub)
        assert tuple(sub.choices) == commands, module
    assert build_parser("grid")._subparsers._group_actions[0].choices.keys() == {"grid"}
