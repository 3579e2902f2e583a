"""Fail when the running environment drifts from the lock file.

    python requirements/check.py [requirements/lock.txt]

Every ``name==version`` line of the lock must be installed at exactly that version, and nothing else may be
installed but the project itself (``bfr``, in editable mode). Prints one line per difference and exits 1 when
there is one. Standard library only, so it runs before anything else is known to be installed.
"""
from __future__ import annotations

import re
import sys
from importlib import metadata
from pathlib import Path

LOCK = Path(__file__).resolve().parent / "lock.txt"
PROJECT = "bfr"


def normalize(name: str) -> str:
    """PEP 503 name normalization (``Jinja2`` and ``jinja2``, ``typing_extensions`` and ``typing-extensions``)."""
    return re.sub(r"[-_.]+", "-", name).lower()


def read_lock(path: Path) -> dict[str, str]:
    """``{normalized name: version}`` of a lock file's ``name==version`` lines (comments and blanks skipped)."""
    pins: dict[str, str] = {}
    for number, line in enumerate(path.read_text().splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        match = re.fullmatch(r"([A-Za-z0-9][A-Za-z0-9._-]*)==(\S+)", line)
        if match is None:
            raise SystemExit(f"{path}:{number}: not a 'name==version' line: {line!r}")
        pins[normalize(match[1])] = match[2]
    return pins


def installed() -> dict[str, str]:
    """``{normalized name: version}`` of every distribution on ``sys.path``."""
    return {normalize(d.metadata["Name"]): d.version for d in metadata.distributions()}


def drift(lock: dict[str, str], have: dict[str, str]) -> list[str]:
    """One line per difference between the lock and the installed distributions."""
    lines = [f"{name}: locked {version}, installed {have[name]}" for name, version in sorted(lock.items())
             if name in have and have[name] != version]
    lines += [f"{name}: locked {version}, not installed" for name, version in sorted(lock.items()) if name not in have]
    lines += [f"{name}: installed {version}, not in the lock" for name, version in sorted(have.items())
              if name not in lock and name != PROJECT]
    return lines


def main(argv: list[str]) -> int:
    path = Path(argv[0]) if argv else LOCK
    lines = drift(read_lock(path), installed())
    for line in lines:
        print(f"{path}: {line}", file=sys.stderr)
    if lines:
        print(f"the environment differs from {path}: run `make clean` and `make test` to rebuild it, "
              "or `make lock` to take a new lock", file=sys.stderr)
    return 1 if lines else 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
