"""The host classes by model name (``HostConfig.model``): each host class registers itself here
(``@register_host("pointfusion")``); ``HostConfig.for_model`` and the checkpoints (``build_host``,
``load_host``) look it up.

It imports no host, so the hosts' shared module (``bfr.models.base``) and the checkpoint module both
import it. ``bfr.models`` imports every host module, so the table is complete once any module of the
package is imported, in the order ``bfr.models`` imports them.
"""
from __future__ import annotations

from typing import Callable, TypeVar

#: Model name -> host class (a ``bfr.models.base.FusionHost`` subclass).
HOSTS: dict[str, type] = {}

_Host = TypeVar("_Host", bound=type)


def register_host(name: str) -> Callable[[_Host], _Host]:
    """Class decorator: make the class the host of model ``name`` (``HostConfig.model``)."""

    def add(cls: _Host) -> _Host:
        known = HOSTS.get(name)
        if known is not None and known.__qualname__ != cls.__qualname__:
            raise ValueError(f"host model {name!r}: {known.__qualname__} is registered already, not {cls.__qualname__}")
        HOSTS[name] = cls
        return cls

    return add
