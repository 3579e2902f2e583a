"""Sensor geometry every layer shares: the BEV grid and the range-image geometry of a spinning LiDAR.

* :class:`BevGrid`, the BEV grid: one geometry carried from the data into every model stage and repair
  route. As OpenPCDet's ``POINT_CLOUD_RANGE`` + ``VOXEL_SIZE``: the LiDAR-frame extent (x forward, y left,
  metres) and the cell size. A BEV map on the grid is (B, C, ny, nx): rows along y, columns along x, cell
  (iy, ix) has centre (x0 + (ix + 0.5) dx, y0 + (iy + 0.5) dy). Hosts read it from their
  ``HostConfig.grid``, BFR-L's point / range routes from ``LidarRepairConfig.grid``.
* :class:`RangeImageSpec` and :func:`spherical_projection`: spherical range images and the projection of
  points into them (RangeNet++, Milioto et al. 2019), read by BFR-L's range route
  (``LidarRepairConfig.range_image``).

A leaf: it imports nothing of bfr but :mod:`bfr.cli_fields` (``check_fields``), so every layer (the data,
the configs, the repairs, the hosts, the synthetic world) may import it.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any, Sequence

import torch

from bfr.cli_fields import check_fields


# ----- the BEV grid ---------------------------------------------------------------------------------

#: The most cells a grid has along x or y (a 0.05 m grid over 200 m has 4000): a finer one is a typo
#: that would allocate a BEV map of terabytes.
MAX_CELLS_PER_SIDE = 4096


@dataclasses.dataclass(frozen=True)
class BevGrid:
    """A BEV grid: ``x_range`` / ``y_range`` (lo, hi) in metres, ``z_range`` (lo, hi) or None (no
    height limit), ``cell`` the cell size in metres, one number (square cells) or (dx, dy).

    The default covers the front camera's view out to 51.2 m: KITTI's moderate difficulty needs a
    2D box at least 25 px tall, which a 1.5 m car (f = 721 px) stops being at about 43 m.
    """

    x_range: tuple[float, float] = (0.0, 51.2)
    y_range: tuple[float, float] = (-32.0, 32.0)
    z_range: tuple[float, float] | None = (-3.0, 1.0)
    cell: float | tuple[float, float] = 0.4

    def __post_init__(self) -> None:
        def pair(name: str, v: Any) -> tuple[float, float]:
            try:
                lo, hi = (float(x) for x in v)
            except (TypeError, ValueError):
                raise ValueError(f"BevGrid.{name}: expected [lo, hi], got {v!r}") from None
            if not (math.isfinite(lo) and math.isfinite(hi)):
                raise ValueError(f"BevGrid.{name}: need finite numbers, got {v!r}")
            if not hi > lo:
                raise ValueError(f"BevGrid.{name}: need hi > lo, got {v!r}")
            return lo, hi

        object.__setattr__(self, "x_range", pair("x_range", self.x_range))
        object.__setattr__(self, "y_range", pair("y_range", self.y_range))
        if self.z_range is not None:
            object.__setattr__(self, "z_range", pair("z_range", self.z_range))
        cell = self.cell
        if isinstance(cell, (list, tuple)):
            if len(cell) != 2:
                raise ValueError(f"BevGrid.cell: expected a size or [dx, dy], got {cell!r}")
            cell = (float(cell[0]), float(cell[1]))
            sizes = cell
        else:
            cell = float(cell)
            sizes = (cell, cell)
        if not all(s > 0 for s in sizes):
            raise ValueError(f"BevGrid.cell: cell sizes must be positive, got {self.cell!r}")
        object.__setattr__(self, "cell", cell)
        if max(self.nx, self.ny) > MAX_CELLS_PER_SIDE:
            raise ValueError(f"BevGrid.cell: {self.cell!r} m gives {self.ny} x {self.nx} cells, more than "
                             f"{MAX_CELLS_PER_SIDE} along a side")

    # ----- geometry -----------------------------------------------------------------------------
    @property
    def nx(self) -> int:
        """Cells along x (the map's width)."""
        return max(1, int(round((self.x_range[1] - self.x_range[0]) / self._cell_xy[0])))

    @property
    def ny(self) -> int:
        """Cells along y (the map's height)."""
        return max(1, int(round((self.y_range[1] - self.y_range[0]) / self._cell_xy[1])))

    @property
    def shape(self) -> tuple[int, int]:
        """(ny, nx)."""
        return self.ny, self.nx

    @property
    def cell_size(self) -> tuple[float, float]:
        """(dx, dy) of the ``ny`` x ``nx`` cells that tile the extent exactly."""
        return (self.x_range[1] - self.x_range[0]) / self.nx, (self.y_range[1] - self.y_range[0]) / self.ny

    @property
    def _cell_xy(self) -> tuple[float, float]:
        return self.cell if isinstance(self.cell, tuple) else (self.cell, self.cell)

    def with_shape(self, shape: Sequence[int]) -> "BevGrid":
        """The same extent divided into ``shape`` (ny, nx) cells (e.g. a feature map's resolution)."""
        ny, nx = int(shape[0]), int(shape[1])
        return dataclasses.replace(self, cell=((self.x_range[1] - self.x_range[0]) / nx,
                                               (self.y_range[1] - self.y_range[0]) / ny))

    def in_range(self, xyz: torch.Tensor) -> torch.Tensor:
        """(N,) bool: points (N, 3) inside the x, y (and z, when limited) ranges (half-open)."""
        if self.z_range is None:
            return self.locate(xyz[:, :2])[2]
        lo = xyz.new_tensor([self.x_range[0], self.y_range[0], self.z_range[0]])
        hi = xyz.new_tensor([self.x_range[1], self.y_range[1], self.z_range[1]])
        return ((xyz >= lo) & (xyz < hi)).all(dim=1)

    def locate(self, xy: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Cells of (N, 2) x, y: (iy, ix) long and ``inside`` bool (N,) (half-open extent)."""
        (dx, dy), x0, y0 = self.cell_size, self.x_range[0], self.y_range[0]
        ix = torch.floor((xy[:, 0] - x0) / dx).long()
        iy = torch.floor((xy[:, 1] - y0) / dy).long()
        inside = (ix >= 0) & (ix < self.nx) & (iy >= 0) & (iy < self.ny)
        return iy, ix, inside

    def cell_of(self, xy: torch.Tensor) -> torch.Tensor:
        """(N, 2) long [iy, ix] of in-range points (clamped to the grid)."""
        iy, ix, _ = self.locate(xy)
        return torch.stack([iy.clamp(0, self.ny - 1), ix.clamp(0, self.nx - 1)], dim=1)

    def centres(self, iy: torch.Tensor, ix: torch.Tensor) -> torch.Tensor:
        """(N, 2) x, y metric centres of cells (iy, ix)."""
        (dx, dy), x0, y0 = self.cell_size, self.x_range[0], self.y_range[0]
        return torch.stack([x0 + (ix + 0.5) * dx, y0 + (iy + 0.5) * dy], dim=1)

    def cell_centres(self, ny: int | None = None, nx: int | None = None) -> torch.Tensor:
        """(ny, nx, 2) float32 x, y of the cell centres of this extent divided into ny x nx cells."""
        ny, nx = ny or self.ny, nx or self.nx
        x0, x1 = self.x_range
        y0, y1 = self.y_range
        xs = x0 + (torch.arange(nx, dtype=torch.float32) + 0.5) * (x1 - x0) / nx
        ys = y0 + (torch.arange(ny, dtype=torch.float32) + 0.5) * (y1 - y0) / ny
        gy, gx = torch.meshgrid(ys, xs, indexing="ij")
        return torch.stack([gx, gy], dim=-1)

    # ----- serialization ------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """``{"x_range": [..], "y_range": [..], "z_range": [..] | None, "cell": c | [dx, dy]}``."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, d: "dict[str, Any] | BevGrid", field: str = "grid") -> "BevGrid":
        """From :meth:`to_dict`'s form, or ``{"range": [x0, y0, x1, y1], "cell": [dx, dy]}`` (no z limit)."""
        if isinstance(d, BevGrid):
            return d
        if not isinstance(d, dict):
            raise ValueError(f"{field}: expected a BEV grid {{\"x_range\", \"y_range\", \"z_range\", \"cell\"}}, "
                             f"got {d!r}")
        if "range" in d:
            if set(d) != {"range", "cell"} or len(d["range"]) != 4:
                raise ValueError(f'{field}: expected {{"range": [x0, y0, x1, y1], "cell": [dx, dy]}}, got {d!r}')
            x0, y0, x1, y1 = d["range"]
            d = {"x_range": (x0, x1), "y_range": (y0, y1), "z_range": None, "cell": d["cell"]}
        known = {f.name for f in dataclasses.fields(cls)}
        if set(d) - known or "cell" not in d:
            raise ValueError(f"{field}: unknown or missing keys in {d!r}; valid: {sorted(known)} ('cell' required)")
        try:
            return cls(**d)
        except ValueError as e:
            raise ValueError(f"{field}: {e}") from None


# ----- range images ---------------------------------------------------------------------------------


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
