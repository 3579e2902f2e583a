"""bfr: Boundary Feature Repair for frozen camera-LiDAR 3D detectors.

    import bfr
    repaired = bfr.attach(host, bfr.recipe("mvxnet", "c"))  # or bfr.RepairConfig(camera=...)
    repaired.print_trainable_parameters()
"""
from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("bfr")  # pyproject.toml's, the one source of the version
except PackageNotFoundError:  # a source tree on sys.path that was never installed
    __version__ = "0+unknown"

from bfr.attach import (  # noqa: E402
    Branch,
    IdentityError,
    IdentityReport,
    RepairCheckpointError,
    RepairedHost,
    attach,
    load_repair,
)
from bfr.config import CameraRepairConfig, LidarRepairConfig, RepairConfig  # noqa: E402
from bfr.data.bev import BevGrid  # noqa: E402
from bfr.host.recipes import recipe, recipe_for_host  # noqa: E402
from bfr.host.selectors import Selector, SelectorError  # noqa: E402
from bfr.repair import CameraRepair, InnovationRouter, LidarRepair  # noqa: E402

__all__ = [
    "BevGrid",
    "Branch",
    "CameraRepair",
    "CameraRepairConfig",
    "IdentityError",
    "IdentityReport",
    "InnovationRouter",
    "LidarRepair",
    "LidarRepairConfig",
    "RepairCheckpointError",
    "RepairConfig",
    "RepairedHost",
    "Selector",
    "SelectorError",
    "attach",
    "load_repair",
    "recipe",
    "recipe_for_host",
]
