"""Spherical range images of a spinning LiDAR: the image geometry and the projection of points into it
(RangeNet++, Milioto et al. 2019), read by BFR-L's range route (``LidarRepairConfig.range_image``)."""
from __future__ import annotations

import dataclasses
import math
from typing import Any

import torch

from bfr.cli_fields import check_fields


@dataclasses.dataclass(frozen=True)
class RangeImageSpec:
    """Spherical range image: ``beams`` rows over elevations ``fov_deg`` (down, up), ``azimuth_bins`` columns.

    The default is a 32-beam sensor with a -30..+10 degree vertical field of view (nuScenes' HDL-32E
    spans about -30.7..+10.7; KITTI's HDL-64E about -24.9..+2.0).
    """

    beams: int = dataclasses.field(default=32, metadata={"min": 1, "max": 1024})
    azimuth_bins: int = dataclasses.field(default=512, metadata={"min": 1, "max": 16384})
    fov_deg: tuple[float, float] = (-30.0, 10.0)

    def __post_init__(self) -> None:
        check_fields(self)
        if not self.fov_deg[1] > self.fov_deg[0]:
            raise ValueError(f"RangeImageSpec.fov_deg: need down < up, got {self.fov_deg}")

    @classmethod
    def from_dict(cls, spec: "dict[str, Any] | RangeImageSpec | None", field: str = "range_image") -> "RangeImageSpec":
        """From ``{"beams", "azimuth_bins", "fov_deg"}`` (missing keys, or None: the defaults)."""
        if isinstance(spec, RangeImageSpec):
            return spec
        spec = dict(spec or {})
        unknown = set(spec) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ValueError(f"{field}: unknown keys {sorted(unknown)} (expected beams, azimuth_bins, fov_deg)")
        try:
            return cls(**spec)
        except (TypeError, ValueError) as e:
            raise ValueError(f"{field}: {e}") from None


def spherical_projection(pts: torch.Tensor, spec: RangeImageSpec) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Pixel of each point in the range image (RangeNet++ projection, Milioto et al. 2019).

    u = 0.5 (1 - atan2(y, x) / pi) * W and v = (1 - (asin(z / r) - fov_down) / fov) * H, clamped to the
    image (points above / below the field of view land on the first / last row).

    Args:
        pts: (N, >=3) x, y, z, ...

    Returns:
        row (N,) long, col (N,) long, range r (N,).
    """
    r = torch.linalg.vector_norm(pts[:, :3], dim=1)
    azimuth = torch.atan2(pts[:, 1], pts[:, 0])
    elevation = torch.asin((pts[:, 2] / r.clamp_min(1e-6)).clamp(-1.0, 1.0))
    down, up = (math.radians(a) for a in spec.fov_deg)
    col = torch.floor(0.5 * (1.0 - azimuth / math.pi) * spec.azimuth_bins).long().clamp(0, spec.azimuth_bins - 1)
    row = torch.floor((1.0 - (elevation - down) / (up - down)) * spec.beams).long().clamp(0, spec.beams - 1)
    return row, col, r
