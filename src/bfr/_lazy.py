"""Lazy public names of a package (PEP 562): ``from bfr._lazy import lazy_exports``.

    __getattr__, __dir__ = lazy_exports(__name__, {"Frame": "bfr.data.frame", ...})

A name's module is imported on its first use and the value cached in the package, so importing the
package costs nothing until a name is used (torch loads only with what needs it).
"""
from __future__ import annotations

import importlib
import sys
from typing import Any, Callable, Mapping


def lazy_exports(package: str, exports: Mapping[str, str]) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """The module-level ``__getattr__`` and ``__dir__`` of ``package`` for ``exports`` (name -> module)."""

    def __getattr__(name: str) -> Any:
        if name not in exports:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(exports[name]), name)
        setattr(sys.modules[package], name, value)
        return value

    def __dir__() -> list[str]:
        return sorted(set(vars(sys.modules[package])) | set(exports))

    return __getattr__, __dir__
