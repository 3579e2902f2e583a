"""The corruption registry: one entry per corruption, its modality and severity table in one place.

A corruption is a pure function ``fn(frame, severity, rng) -> Frame`` that never mutates its input.
It is registered with :func:`register`, which records the suites it belongs to, its modality
(``"lidar"``, ``"camera"``, ``"both"`` or ``"calibration"``), the table of parameters per severity
and the reference it re-implements. :func:`apply` derives the random generator from one seed so
that the same (seed, frame id, name, severity) gives the same realization in any process and in any
order of frames.
"""
from __future__ import annotations

import dataclasses
import difflib
import hashlib
from typing import Any, Callable, Mapping

import numpy as np

from bfr.data.errors import UnknownNameError

MODALITIES = ("lidar", "camera", "both", "calibration")


@dataclasses.dataclass(frozen=True)
class CorruptionInfo:
    """What a corruption is: its name, modality, severity parameters and the source it follows."""

    name: str
    fn: Callable[..., Any]
    modality: str
    suites: tuple[str, ...]
    severities: Mapping[int, Any]
    reference: str
    doc: str = ""


_REGISTRY: dict[str, CorruptionInfo] = {}


def register(
    name: str,
    *,
    modality: str,
    suites: tuple[str, ...],
    severities: Mapping[int, Any],
    reference: str,
) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """Decorator: add ``fn(frame, severity, rng) -> Frame`` to the registry under ``name``."""
    if modality not in MODALITIES:
        raise ValueError(f"corruption {name!r}: modality {modality!r} is not one of {MODALITIES}")

    def deco(fn: Callable[..., Any]) -> Callable[..., Any]:
        if name in _REGISTRY:
            raise ValueError(f"corruption {name!r} is registered twice")
        _REGISTRY[name] = CorruptionInfo(
            name, fn, modality, tuple(suites), dict(severities), reference, (fn.__doc__ or "").strip()
        )
        return fn

    return deco


def names(suite: str | None = None) -> list[str]:
    """The corruption names of ``suite`` (all when ``None``), in registration order."""
    out = [n for n, i in _REGISTRY.items() if suite is None or suite in i.suites]
    if suite is not None and not out:
        known = sorted({s for i in _REGISTRY.values() for s in i.suites})
        raise UnknownNameError(f"unknown suite {suite!r}; known suites: {', '.join(known)}")
    return out


def info(name: str) -> CorruptionInfo:
    """The registry entry of ``name``; an unknown name is answered with the closest known ones."""
    try:
        return _REGISTRY[name]
    except KeyError:
        close = difflib.get_close_matches(str(name).lower(), list(_REGISTRY), n=3, cutoff=0.6)
        hint = f"did you mean {' or '.join(repr(c) for c in close)}?" if close else \
            f"none is close; {len(_REGISTRY)} are known (bfr.corrupt.names() lists them)"
        raise UnknownNameError(f"unknown corruption {name!r}; {hint}") from None


def check_severity(severity: Any) -> int:
    """``severity`` as an int: integral numbers (``3``, ``3.0``, ``numpy.int64(3)``) give the same
    realization; anything else (``2.5``, ``True``, ``"3"``) is refused."""
    if isinstance(severity, (bool, np.bool_)) or not isinstance(severity, (int, float, np.integer, np.floating)):
        raise ValueError(f"severity must be an integer, got {severity!r}")
    if not float(severity).is_integer():
        raise ValueError(f"severity must be an integer, got {severity!r}")
    return int(severity)


def parse_severities(text: str) -> tuple[int, ...]:
    """The CLI's severity syntax, sorted: ``"1-5"`` -> (1, 2, 3, 4, 5), ``"2"`` -> (2,), ``"1,3,5"`` ->
    (1, 3, 5), ``"1-2,5"`` -> (1, 2, 5). A range that runs backwards (``"5-1"``), or text that selects
    no severity, is a ``ValueError``."""
    out: set[int] = set()
    for piece in text.split(","):
        lo, dash, hi = piece.strip().partition("-")
        try:
            first, last = int(lo), int(hi if dash else lo)
        except ValueError:
            raise ValueError(f"severities {text!r}: expected a range like 1-5 or a list like 1,3") from None
        if last < first:
            raise ValueError(f"severities {text!r}: the range {piece.strip()} selects nothing (write it low-high, "
                             f"e.g. {last}-{first})")
        out.update(range(first, last + 1))
    return tuple(sorted(out))


def rng_for(seed: int, frame_id: str, name: str, severity: int, modality: str = "") -> np.random.Generator:
    """One generator per (seed, frame id, corruption, severity, modality), stable across processes."""
    key = f"{seed}|{frame_id}|{name}|{severity}|{modality}".encode()
    digest = hashlib.sha256(key).digest()
    return np.random.default_rng(np.frombuffer(digest[:16], dtype=np.uint64).tolist())


def apply(frame: Any, name: str, severity: int, seed: int = 0) -> Any:
    """Return ``frame`` corrupted by ``name`` at ``severity`` (the input is not modified)."""
    entry = info(name)
    severity = check_severity(severity)
    if severity not in entry.severities:
        raise ValueError(
            f"corruption {name!r} has severities {sorted(entry.severities)}, not {severity}"
        )
    rng = rng_for(seed, str(frame.frame_id), name, severity, entry.modality)
    return entry.fn(frame, severity, rng)
