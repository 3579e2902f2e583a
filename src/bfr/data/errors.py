"""Errors raised by the data layer for malformed input: they always name the file (and line)."""
from __future__ import annotations

import os
from pathlib import Path


class DataFormatError(ValueError):
    """A data file is malformed. The message starts with ``path[:line]:`` so it can be located.

    Attributes:
        path: the offending file (or folder).
        line: 1-based line number, or None when the problem is not tied to a line.
    """

    def __init__(self, path: str | os.PathLike, message: str, line: int | None = None):
        self.path = Path(path)
        self.line = line
        where = f"{self.path}:{line}" if line is not None else str(self.path)
        super().__init__(f"{where}: {message}")


class UnknownNameError(KeyError):
    """A name or id given by the user is not known (a corruption, a suite, a frame id). The message names
    it and what is known instead; ``str()`` is that message (a plain ``KeyError`` would quote it)."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""
