"""Repair configurations: plain dataclasses, JSON round-trippable.

``RepairConfig(camera=CameraRepairConfig(...), lidar=LidarRepairConfig(...))`` describes BFR-C,
BFR-L or their composition BFR-CL. Boundary selectors are strings over the host's module paths
(see :mod:`bfr.host.selectors`).
"""
from __future__ import annotations

import dataclasses
import json
from typing import Any

from bfr.data.bev import BevGrid


@dataclasses.dataclass
class CameraRepairConfig:
    """BFR-C (paper §3.2, eqs. 3-4).

    Attributes:
        boundary: selector of the camera features the host consumes, e.g. ``"img_neck"``.
        channels: channels c_l of each level, in the order of the selected levels.
        bottleneck: bottleneck width b of R_l (64 for MoME / MVX-Net and the Focals 16 -> 64 instance).
        groups: GroupNorm groups in the bottleneck.
        residual_weight: lambda_C of the clean-camera residual term (eq. 8); 0 disables it.
        lr: learning rate of this branch (paper §4.1: 4.63e-4 on Focals Conv-F).
    """

    boundary: str
    channels: list[int]
    bottleneck: int = 64
    groups: int = 8
    residual_weight: float = 0.0
    lr: float = 4.63e-4


@dataclasses.dataclass
class LidarRepairConfig:
    """BFR-L (paper §3.3, eqs. 5-7) at one LiDAR boundary.

    Attributes:
        boundary: selector of the LiDAR boundary, e.g. ``"pts_backbone"`` or ``"backbone_3d.conv3[0]"``.
        channels: channels c_s of the anchor at the boundary.
        kind: ``"dense"`` (BEV map, B x C x H x W) or ``"sparse"`` (features N x C at active sites).
        candidates: candidate builders; dense: ``adapter``, ``point``, ``range``; sparse: ``neighbour``, ``mlp``.
        gate: gate kernel: ``polynomial`` (default), ``laplace``, ``gaussian`` or ``constant``.
        anchor_logit: initial beta_0 (candidate logits start at 0).
        hidden: projection width d of the router (16 in the sparse instance).
        points: selector of the raw points the point / range routes read (None when unused).
        grid: the BEV grid the point / range routes scatter into (a :class:`~bfr.data.bev.BevGrid`;
            dicts in its ``to_dict()`` form or ``{"range": [x0, y0, x1, y1], "cell": [dx, dy]}`` are
            converted), None when those routes are unused.
        lr: learning rate of this branch (paper §4.1: 2e-4).
        candidate_hidden: width of the candidate builders (None: 64 for the dense routes, ``channels``
            for the sparse candidates).
        range_image: range route geometry ``{"beams": 32, "azimuth_bins": 512, "fov_deg": [-30, 10]}``
            (None: those defaults).
        sparse_dims: spatial dims D of the sparse indices (N, 1 + D) (3 for voxels, 2 for pillars).
        balance_weight, layerscale_weight, residual_weight, teacher_weight: auxiliary loss weights
            (paper §3.4: 0.01, 0.01, 1.0; the candidate teacher is on for the dense route only).
    """

    boundary: str
    channels: int
    kind: str = "dense"
    candidates: list[str] = dataclasses.field(default_factory=lambda: ["adapter", "point", "range"])
    gate: str = "polynomial"
    anchor_logit: float = 2.0
    hidden: int = 16
    points: str | None = None
    grid: BevGrid | None = None
    lr: float = 2e-4
    candidate_hidden: int | None = None
    range_image: dict[str, Any] | None = None
    sparse_dims: int = 3
    balance_weight: float = 0.01
    layerscale_weight: float = 0.01
    residual_weight: float = 1.0
    teacher_weight: float = 1.0

    def __post_init__(self) -> None:
        if self.grid is not None:
            self.grid = BevGrid.from_dict(self.grid, "LidarRepairConfig.grid")


@dataclasses.dataclass
class RepairConfig:
    """A complete repair: BFR-C, BFR-L (one or more boundaries) or both (BFR-CL)."""

    camera: CameraRepairConfig | None = None
    lidar: list[LidarRepairConfig] = dataclasses.field(default_factory=list)

    def __post_init__(self) -> None:
        if isinstance(self.lidar, LidarRepairConfig):
            self.lidar = [self.lidar]
        if self.camera is None and not self.lidar:
            raise ValueError("RepairConfig needs a camera repair, a LiDAR repair, or both")

    @property
    def variant(self) -> str:
        """``"c"``, ``"l"`` or ``"cl"``."""
        return ("c" if self.camera else "") + ("l" if self.lidar else "")

    def to_dict(self) -> dict[str, Any]:
        return {
            "camera": dataclasses.asdict(self.camera) if self.camera else None,
            "lidar": [dataclasses.asdict(c) for c in self.lidar],
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "RepairConfig":
        return cls(
            camera=CameraRepairConfig(**d["camera"]) if d.get("camera") else None,
            lidar=[LidarRepairConfig(**c) for c in d.get("lidar", [])],
        )

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> "RepairConfig":
        return cls.from_dict(json.loads(text))
