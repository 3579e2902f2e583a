"""bfr: Boundary Feature Repair for frozen camera-LiDAR 3D detectors.

    import bfr
    repaired = bfr.attach(host, bfr.RepairConfig(camera=bfr.CameraRepairConfig("img_neck", [256] * 5)))
    repaired.print_trainable_parameters()
"""
__version__ = "0.1.0"

from bfr.attach import (  # noqa: E402
    IdentityError,
    IdentityReport,
    RepairCheckpointError,
    RepairedHost,
    attach,
    load_repair,
)
from bfr.config import CameraRepairConfig, LidarRepairConfig, RepairConfig  # noqa: E402
from bfr.host.selectors import Selector, SelectorError  # noqa: E402
from bfr.repair import CameraRepair, InnovationRouter, LidarRepair  # noqa: E402

__all__ = [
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
]
