"""bfr: Boundary Feature Repair for frozen camera-LiDAR 3D detectors.

    import bfr
    repaired = bfr.attach(host, bfr.recipe("mvxnet", "c"))  # or bfr.RepairConfig(camera=...)
    repaired.print_trainable_parameters()

The public names below load their module (and with it torch) on first use (PEP 562), so
``import bfr`` and the commands that only read and score files (``bfr eval kitti``) stay torch-free.
"""
from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version
from typing import TYPE_CHECKING

from bfr._lazy import lazy_exports

try:
    __version__ = version("bfr")  # pyproject.toml's, the one source of the version
except PackageNotFoundError:  # a source tree on sys.path that was never installed
    __version__ = "0+unknown"

#: public name -> the module that defines it.
_EXPORTS = {
    "Branch": "bfr.attach",
    "IdentityError": "bfr.attach",
    "IdentityReport": "bfr.attach",
    "NondeterministicHostError": "bfr.attach",
    "RepairCheckpointError": "bfr.attach",
    "RepairedHost": "bfr.attach",
    "attach": "bfr.attach",
    "load_repair": "bfr.attach",
    "CameraRepairConfig": "bfr.config",
    "LidarRepairConfig": "bfr.config",
    "RepairConfig": "bfr.config",
    "BevGrid": "bfr.geometry",
    "recipe": "bfr.host.recipes",
    "recipe_for_host": "bfr.host.recipes",
    "Selector": "bfr.host.selectors",
    "SelectorError": "bfr.host.selectors",
    "load_host": "bfr.models.checkpoint",
    "CameraRepair": "bfr.repair",
    "InnovationRouter": "bfr.repair",
    "LidarRepair": "bfr.repair",
    "model_folder": "bfr.zoo",
    "shipped_models": "bfr.zoo",
}

__all__ = sorted(_EXPORTS)

if TYPE_CHECKING:
    from bfr.attach import (Branch, IdentityError, IdentityReport, NondeterministicHostError, RepairCheckpointError,
                            RepairedHost, attach, load_repair)
    from bfr.config import CameraRepairConfig, LidarRepairConfig, RepairConfig
    from bfr.geometry import BevGrid
    from bfr.host.recipes import recipe, recipe_for_host
    from bfr.host.selectors import Selector, SelectorError
    from bfr.models.checkpoint import load_host
    from bfr.repair import CameraRepair, InnovationRouter, LidarRepair
    from bfr.zoo import model_folder, shipped_models


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
