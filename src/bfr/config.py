"""Repair configurations: typed dataclasses that check themselves, JSON round-trippable.

``RepairConfig(camera=CameraRepairConfig(...), lidar=LidarRepairConfig(...))`` describes BFR-C,
BFR-L or their composition BFR-CL. Boundary selectors are strings over the host's module paths
(see :mod:`bfr.host.selectors`). Every config validates (and normalizes) its fields in
``__post_init__``, so a bad value fails where it is written, with an error naming the field;
``dataclasses.replace`` checks again.
"""
from __future__ import annotations

import dataclasses
import json
from typing import Any

from bfr.cli_fields import check_fields
from bfr.geometry import BevGrid, RangeImageSpec

#: Candidate builders of BFR-L per boundary kind (``LidarRepairConfig.candidates``); the first is
#: the default of its kind.
CANDIDATES = {"dense": ("adapter", "point", "range"), "sparse": ("neighbour", "mlp")}
#: Gate kernels of the innovation router (``bfr.repair.gates.GATE_KERNELS``).
GATES = ("polynomial", "laplace", "gaussian", "constant")


def _check(ok: bool, where: str, message: str) -> None:
    if not ok:
        raise ValueError(f"{where}: {message}")


#: How eq. 8's clean-camera residual is scaled (see ``CameraRepairConfig.residual_norm``).
RESIDUAL_NORMS = ("absolute", "relative")


@dataclasses.dataclass
class CameraRepairConfig:
    """BFR-C (paper §3.2, eqs. 3-4).

    Attributes:
        boundary: selector of the camera features the host consumes, e.g. ``"img_neck"``.
        channels: channels c_l of each level, in the order of the selected levels.
        bottleneck: bottleneck width b of R_l (64 for MoME / MVX-Net and the Focals 16 -> 64 instance).
        groups: GroupNorm groups in the bottleneck.
        residual_weight: lambda_C of the clean-camera residual term (eq. 8); 0 disables it.
        residual_norm: ``"absolute"`` (eq. 8 as the paper writes it: the mean of delta_l^2) or
            ``"relative"`` (an option beyond the paper: each level's mean delta_l^2 divided by that
            sample's mean C_l^2, so lambda_C weighs the residual's share of the feature energy and
            does not depend on the host's feature scale).
        lr: learning rate of this branch (paper §4.1: 4.63e-4 on Focals Conv-F).
    """

    boundary: str
    channels: list[int] = dataclasses.field(metadata={"min": 1})
    bottleneck: int = dataclasses.field(default=64, metadata={"min": 1})
    groups: int = dataclasses.field(default=8, metadata={"min": 1})
    residual_weight: float = dataclasses.field(default=0.0, metadata={"min": 0})
    residual_norm: str = "absolute"
    lr: float = dataclasses.field(default=4.63e-4, metadata={"above": 0})

    def __post_init__(self) -> None:
        where = "CameraRepairConfig"
        check_fields(self)
        _check(bool(self.boundary), f"{where}.boundary", f"a non-empty selector string, got {self.boundary!r}")
        _check(len(self.channels) > 0, f"{where}.channels", f"one channel count per level, got {self.channels!r}")
        _check(self.bottleneck % self.groups == 0, f"{where}.groups",
               f"bottleneck {self.bottleneck} is not divisible by {self.groups} GroupNorm groups")
        _check(self.residual_norm in RESIDUAL_NORMS, f"{where}.residual_norm",
               f"{self.residual_norm!r} is not one of {RESIDUAL_NORMS}")


@dataclasses.dataclass
class LidarRepairConfig:
    """BFR-L (paper §3.3, eqs. 5-7) at one LiDAR boundary.

    Attributes:
        boundary: selector of the LiDAR boundary, e.g. ``"pts_backbone"`` or ``"backbone_3d.conv3[0]"``.
        channels: channels c_s of the anchor at the boundary.
        kind: ``"dense"`` (BEV map, B x C x H x W) or ``"sparse"`` (features N x C at active sites).
        candidates: candidate builders; dense: ``adapter``, ``point``, ``range``; sparse: ``neighbour``,
            ``mlp`` (None: every candidate of the kind, :data:`CANDIDATES`).
        gate: gate kernel: ``polynomial`` (default), ``laplace``, ``gaussian`` or ``constant``.
        anchor_logit: initial beta_0 (candidate logits start at 0).
        hidden: projection width d of the router (16 in the sparse instance).
        points: selector of the raw points the point / range routes read (None when unused).
        grid: the BEV grid the point / range routes scatter into (a :class:`~bfr.geometry.BevGrid`;
            dicts in its ``to_dict()`` form or ``{"range": [x0, y0, x1, y1], "cell": [dx, dy]}`` are
            converted), None when those routes are unused.
        lr: learning rate of this branch (paper §4.1: 2e-4).
        candidate_hidden: width of the candidate builders (None: 64 for the dense routes, ``channels``
            for the sparse candidates).
        range_image: range route geometry (a :class:`~bfr.geometry.RangeImageSpec`; a dict of
            its fields or None is converted, missing fields take its defaults).
        sparse_dims: spatial dims D of the sparse indices (N, 1 + D) (3 for voxels, 2 for pillars).
        balance_weight, layerscale_weight, residual_weight, teacher_weight: auxiliary loss weights
            (paper §3.4: 0.01, 0.01, 1.0; the candidate teacher is on for the dense route only).
    """

    boundary: str
    channels: int = dataclasses.field(metadata={"min": 1})
    kind: str = "dense"
    candidates: list[str] | None = None
    gate: str = "polynomial"
    anchor_logit: float = 2.0
    hidden: int = dataclasses.field(default=16, metadata={"min": 1})
    points: str | None = None
    grid: BevGrid | None = None
    lr: float = dataclasses.field(default=2e-4, metadata={"above": 0})
    candidate_hidden: int | None = dataclasses.field(default=None, metadata={"min": 1})
    range_image: RangeImageSpec = dataclasses.field(default_factory=RangeImageSpec)
    sparse_dims: int = dataclasses.field(default=3, metadata={"min": 1})
    balance_weight: float = dataclasses.field(default=0.01, metadata={"min": 0})
    layerscale_weight: float = dataclasses.field(default=0.01, metadata={"min": 0})
    residual_weight: float = dataclasses.field(default=1.0, metadata={"min": 0})
    teacher_weight: float = dataclasses.field(default=1.0, metadata={"min": 0})

    def __post_init__(self) -> None:
        where = "LidarRepairConfig"
        check_fields(self)
        _check(self.kind in CANDIDATES, f"{where}.kind", f"{self.kind!r} is not 'dense' or 'sparse'")
        allowed = CANDIDATES[self.kind]
        self.candidates = list(allowed if self.candidates is None else self.candidates)
        _check(all(c in allowed for c in self.candidates) and len(set(self.candidates)) == len(self.candidates),
               f"{where}.candidates", f"{self.candidates} must be distinct names from {list(allowed)} "
               f"for kind={self.kind!r}")
        _check(self.gate in GATES, f"{where}.gate", f"{self.gate!r} is not one of {sorted(GATES)}")
        if self.grid is not None:
            self.grid = BevGrid.from_dict(self.grid, f"{where}.grid")
        self.range_image = RangeImageSpec.from_dict(self.range_image, f"{where}.range_image")

    @property
    def needs_grid(self) -> bool:
        """Whether the candidates include a dense route that scatters into ``grid`` (point, range)."""
        return self.kind == "dense" and bool({"point", "range"} & set(self.candidates))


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
        """From :meth:`to_dict`'s form; an unknown key is an error naming it."""
        unknown = set(d) - {"camera", "lidar"}
        _check(not unknown, "RepairConfig", f"unknown key(s) {sorted(unknown)}; valid: camera, lidar")
        return cls(
            camera=_from_fields(CameraRepairConfig, d["camera"], "camera") if d.get("camera") else None,
            lidar=[_from_fields(LidarRepairConfig, c, f"lidar[{i}]") for i, c in enumerate(d.get("lidar", []))],
        )

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> "RepairConfig":
        return cls.from_dict(json.loads(text))


def _from_fields(cls: type, d: dict[str, Any], where: str) -> Any:
    fields = {f.name for f in dataclasses.fields(cls)}
    unknown = set(d) - fields
    _check(not unknown, f"RepairConfig.{where}", f"unknown field(s) {sorted(unknown)} of {cls.__name__}")
    return cls(**d)
