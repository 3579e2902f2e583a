"""``bfr`` reports the errors a user can fix in one line and keeps the traceback of everything else: an
unknown name (``UnknownNameError``) is a user error, a bare ``KeyError`` is a bug."""
from __future__ import annotations

import argparse

import pytest

import bfr.cli
from bfr.cli import USER_ERRORS, main
from bfr.data.errors import UnknownNameError


@pytest.fixture
def failing_command(monkeypatch):
    """``bfr fail`` raising the exception the test sets in ``raised[0]``."""
    raised = []

    def build_parser(command=None):
        parser = argparse.ArgumentParser(prog="bfr")
        parser.add_argument("-v", "--verbose", action="store_true")
        parser.add_argument("--debug", action="store_true")
        sub = parser.add_subparsers(dest="command")

        def fail(args):
            raise raised[0]

        sub.add_parser("fail").set_defaults(func=fail)
        return parser

    monkeypatch.setattr(bfr.cli, "build_parser", build_parser)
    return raised


def test_an_unknown_name_is_one_line(failing_command, capsys):
    failing_command.append(UnknownNameError("unknown corruption 'fogg'; did you mean 'fog'?"))
    assert main(["fail"], report_errors=True) == 2
    assert capsys.readouterr().err == "error: unknown corruption 'fogg'; did you mean 'fog'?\n"
    assert str(failing_command[0]) == "unknown corruption 'fogg'; did you mean 'fog'?"  # no KeyError quotes


def test_a_bare_key_error_keeps_its_traceback(failing_command):
    failing_command.append(KeyError("config"))
    assert not isinstance(failing_command[0], USER_ERRORS)
    with pytest.raises(KeyError, match="config"):
        main(["fail"], report_errors=True)
