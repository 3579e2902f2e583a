"""Lazy public names of a package (PEP 562): ``from bfr._lazy import lazy_exports``.

    __getattr__, __dir__ = lazy_exports(__name__, {"Frame": "bfr.data.frame", ...})

A name's module is imported on its first use and the value cached in the package, so importing the
package costs nothing until a name is used (torch loads only with what needs it). A public name that is
also a submodule's (``bfr.attach``, the function, defined in ``bfr.attach``, the module) stays the public
object: the import system's binding of the submodule onto the package is ignored for such names.
"""
from __future__ import annotations

import importlib
import sys
import types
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

    class _Package(types.ModuleType):
        def __setattr__(self, name: str, value: Any) -> None:
            if name in exports and isinstance(value, types.ModuleType) and value.__name__ == f"{package}.{name}":
                return  # ``import package.name`` must not shadow the public ``name``
            super().__setattr__(name, value)

    sys.modules[package].__class__ = _Package
    return __getattr__, __dir__
