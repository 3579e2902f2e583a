"""BFR-L candidate builders and the boundary-alignment operator A_{e->s} (paper §3.3, eq. 5).

Dense BEV boundary (the MoME route), each candidate ends with :class:`BoundaryAlign`:
  - :class:`AdapterCandidate`: a small conv stack on the anchor itself;
  - :class:`PointCandidate`: a shared MLP on raw points, scatter-max into a BEV grid (PointNet's
    shared MLP + max pooling, Qi et al. 2017; pillar-style cell-offset decoration, Lang et al. 2019);
  - :class:`RangeCandidate`: spherical projection to a range image (RangeNet++, Milioto et al.
    2019), a compact encoder-decoder, per-point gather, scatter-max into BEV.
Sparse boundary (the Focals Conv-F route), candidates on the anchor's own support:
  - :class:`NeighbourCandidate`: submanifold-style depthwise aggregation over the 3^D neighbours
    of each active site (submanifold sparse convolution, Graham et al. 2018), neighbours found by
    hashing the indices to linear keys (a direct-address table, or sorted keys + ``searchsorted``
    for huge grids), then a feature MLP;
  - :class:`FeatureMLPCandidate`: a per-site MLP on the features.

BEV convention (OpenPCDet / mmdet3d): a map is (B, C, ny, nx) on a :class:`bfr.geometry.BevGrid`,
rows along y, columns along x.
All scatters are ``Tensor.scatter_reduce`` (pure PyTorch). Empty point clouds give all-zero maps.
"""
from __future__ import annotations

import itertools
import math
from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from bfr.geometry import BevGrid, RangeImageSpec, spherical_projection

__all__ = [
    "AdapterCandidate",
    "BoundaryAlign",
    "FeatureMLPCandidate",
    "NeighbourCandidate",
    "PointCandidate",
    "RangeCandidate",
    "bev_occupancy",
    "neighbour_pairs",
    "scatter_max_bev",
    "sparse_neighbours",
    "stack_points",
]

#: Point columns the routes read: x, y, z, intensity, time (time is 0 when a cloud has 4 columns).
POINT_COLUMNS = 5


def stack_points(points: Sequence[torch.Tensor], dtype: torch.dtype,
                 device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """Concatenate a batch of clouds.

    Args:
        points: B tensors (N_b, >=4): x, y, z, intensity[, time, ...]; extra columns are ignored.

    Returns:
        pts: (sum N_b, 5) x, y, z, intensity, time; batch: (sum N_b,) long sample index.
    """
    rows, batch = [], []
    for b, p in enumerate(points):
        if p.dim() != 2 or p.shape[1] < 4:
            raise ValueError(f"points[{b}]: expected (N, 4 or 5) x, y, z, intensity[, time], "
                             f"got shape {tuple(p.shape)}")
        p = p[:, :POINT_COLUMNS].to(device=device, dtype=dtype)
        rows.append(F.pad(p, (0, POINT_COLUMNS - p.shape[1])))
        batch.append(torch.full((p.shape[0],), b, dtype=torch.long, device=device))
    if not rows:
        return (torch.zeros(0, POINT_COLUMNS, dtype=dtype, device=device),
                torch.zeros(0, dtype=torch.long, device=device))
    return torch.cat(rows), torch.cat(batch)


def scatter_max_bev(feats: torch.Tensor, batch: torch.Tensor, iy: torch.Tensor, ix: torch.Tensor,
                    grid: BevGrid, batch_size: int) -> torch.Tensor:
    """Max-pool per-point features into BEV cells: (N, F) -> (B, F, ny, nx); empty cells are 0.

    ``iy``/``ix`` must be inside the grid (see :meth:`BevGrid.locate`).
    """
    ny, nx = grid.shape
    flat = (batch * ny + iy) * nx + ix
    out = feats.new_zeros(batch_size * ny * nx, feats.shape[1])
    out = out.scatter_reduce(0, flat.unsqueeze(1).expand_as(feats), feats, reduce="amax", include_self=False)
    return out.view(batch_size, ny, nx, -1).permute(0, 3, 1, 2)


def bev_occupancy(pts: torch.Tensor, batch: torch.Tensor, grid: BevGrid, batch_size: int) -> torch.Tensor:
    """(B, 1, ny, nx) bool: cells holding at least one point of ``pts`` (N, >=2)."""
    iy, ix, inside = grid.locate(pts[:, :2])
    ny, nx = grid.shape
    occ = torch.zeros(batch_size * ny * nx, dtype=torch.bool, device=pts.device)
    occ[((batch * ny + iy) * nx + ix)[inside]] = True
    return occ.view(batch_size, 1, ny, nx)


class BoundaryAlign(nn.Module):
    """A_{e->s} (paper eq. 5): 1x1 channel projection, then bilinear resampling to the anchor grid.

    (B, C_in, h, w) -> (B, C_out, H, W); resampling is skipped when (h, w) == (H, W).
    """

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(in_channels, out_channels, 1)

    def forward(self, x: torch.Tensor, size: Sequence[int]) -> torch.Tensor:
        x = self.proj(x)
        if tuple(x.shape[-2:]) != tuple(size):
            x = F.interpolate(x, size=tuple(size), mode="bilinear", align_corners=False)
        return x


def _conv_block(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    """3x3 conv + GroupNorm + ReLU (repair-local normalization, paper §3.5)."""
    groups = math.gcd(8, cout)
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.GroupNorm(groups, cout),
                         nn.ReLU(inplace=True))


class AdapterCandidate(nn.Module):
    """Adapter route: two 3x3 conv blocks on the anchor (B, C, H, W) -> (B, C, H, W)."""

    needs_points = False

    def __init__(self, channels: int, hidden: int) -> None:
        super().__init__()
        self.body = nn.Sequential(_conv_block(channels, hidden), _conv_block(hidden, hidden))
        self.align = BoundaryAlign(hidden, channels)

    def forward(self, anchor: torch.Tensor, pts: torch.Tensor, batch: torch.Tensor) -> torch.Tensor:
        return self.align(self.body(anchor), anchor.shape[-2:])


def _point_mlp(cin: int, hidden: int) -> nn.Sequential:
    """Shared per-point MLP (N, cin) -> (N, hidden)."""
    return nn.Sequential(nn.Linear(cin, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, hidden),
                         nn.ReLU(inplace=True))


class PointCandidate(nn.Module):
    """Point route: shared MLP on (x, y, z, i, t, x - x_c, y - y_c), scatter-max into ``grid``, align.

    (x_c, y_c) is the centre of the point's cell. Points outside the grid are ignored.
    """

    needs_points = True

    def __init__(self, channels: int, hidden: int, grid: BevGrid) -> None:
        super().__init__()
        self.grid = grid
        self.mlp = _point_mlp(POINT_COLUMNS + 2, hidden)
        self.align = BoundaryAlign(hidden, channels)

    def forward(self, anchor: torch.Tensor, pts: torch.Tensor, batch: torch.Tensor) -> torch.Tensor:
        iy, ix, inside = self.grid.locate(pts[:, :2])
        pts, batch, iy, ix = pts[inside], batch[inside], iy[inside], ix[inside]
        offsets = pts[:, :2] - self.grid.centres(iy, ix).to(pts.dtype)
        feats = self.mlp(torch.cat([pts, offsets], dim=1))
        bev = scatter_max_bev(feats, batch, iy, ix, self.grid, anchor.shape[0])
        return self.align(bev, anchor.shape[-2:])


class RangeCandidate(nn.Module):
    """Range route: range image -> encoder-decoder -> per-point gather -> scatter-max to BEV -> align.

    The image has channels (r, x, y, z, intensity, time, occupied); each pixel keeps its nearest
    point (ties: the later point). Every point, also one hidden behind a nearer one, then reads the
    decoded feature of its pixel. Points at the origin (r < 1 mm) and outside the BEV grid are skipped.
    """

    needs_points = True
    image_channels = POINT_COLUMNS + 2

    def __init__(self, channels: int, hidden: int, grid: BevGrid, spec: RangeImageSpec) -> None:
        super().__init__()
        self.grid, self.spec = grid, spec
        self.enc1 = _conv_block(self.image_channels, hidden)
        self.enc2 = nn.Sequential(_conv_block(hidden, 2 * hidden, stride=2), _conv_block(2 * hidden, 2 * hidden))
        self.dec = _conv_block(3 * hidden, hidden)
        self.align = BoundaryAlign(hidden, channels)

    def range_image(self, pts: torch.Tensor, batch: torch.Tensor, batch_size: int) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, 7, beams, W) image and the (N,) flat pixel index of each point."""
        h, w = self.spec.beams, self.spec.azimuth_bins
        row, col, r = spherical_projection(pts, self.spec)
        pixel = (batch * h + row) * w + col
        n_pix = batch_size * h * w
        nearest = torch.full((n_pix,), float("inf"), dtype=r.dtype, device=r.device)
        nearest = nearest.scatter_reduce(0, pixel, r, reduce="amin")
        order = torch.arange(r.shape[0], device=r.device)
        winner = torch.full((n_pix,), -1, dtype=torch.long, device=r.device)
        winner = winner.scatter_reduce(0, pixel, torch.where(r == nearest[pixel], order, -1), reduce="amax")
        hit = winner >= 0
        image = pts.new_zeros(n_pix, self.image_channels)
        image[hit] = torch.cat([r.unsqueeze(1), pts, torch.ones_like(r).unsqueeze(1)], dim=1)[winner[hit]]
        return image.view(batch_size, h, w, -1).permute(0, 3, 1, 2), pixel

    def forward(self, anchor: torch.Tensor, pts: torch.Tensor, batch: torch.Tensor) -> torch.Tensor:
        batch_size = anchor.shape[0]
        keep = torch.linalg.vector_norm(pts[:, :3], dim=1) > 1e-3
        pts, batch = pts[keep], batch[keep]
        image, pixel = self.range_image(pts, batch, batch_size)
        skip = self.enc1(image)
        deep = F.interpolate(self.enc2(skip), size=skip.shape[-2:], mode="bilinear", align_corners=False)
        decoded = self.dec(torch.cat([deep, skip], dim=1))
        point_feats = decoded.permute(0, 2, 3, 1).reshape(-1, decoded.shape[1])[pixel]
        iy, ix, inside = self.grid.locate(pts[:, :2])
        bev = scatter_max_bev(point_feats[inside], batch[inside], iy[inside], ix[inside], self.grid, batch_size)
        return self.align(bev, anchor.shape[-2:])


def _site_mlp(channels: int, hidden: int) -> nn.Sequential:
    """Per-site MLP (N, C) -> (N, C)."""
    return nn.Sequential(nn.Linear(channels, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, channels))


def _spatial_shape(indices: torch.Tensor, spatial_shape: Sequence[int] | None) -> list[int]:
    """The grid size per spatial dim; from the indices (max + 1) when the container has none."""
    if spatial_shape is not None:
        return [int(s) for s in spatial_shape]
    if indices.shape[0] == 0:
        return [1] * (indices.shape[1] - 1)
    return (indices[:, 1:].amax(0) + 1).tolist()


#: Grids up to this many cells (batch x padded grid) use a direct-address table for the lookup.
DIRECT_TABLE_CELLS = 1 << 24


def sparse_neighbours(indices: torch.Tensor, spatial_shape: Sequence[int] | None = None) -> torch.Tensor:
    """Row of each site's neighbour at every offset in {-1, 0, 1}^D, or -1 where that site is inactive.

    Sites are hashed to linear keys in the grid padded by one cell on every side, so a neighbour's
    key is the site's key plus a constant per offset and no offset can wrap into another row or
    sample. Lookup: a direct-address table when the padded grid has at most
    :data:`DIRECT_TABLE_CELLS` cells, else the sorted key array with ``searchsorted``.

    Args:
        indices: (N, 1 + D) integer [batch, *coords]; spatial_shape: (D,) grid size.

    Returns:
        (3^D, N) long; offset k = 3^D // 2 is the site itself.
    """
    idx = indices.long()
    n, dims = idx.shape[0], idx.shape[1] - 1
    dev = idx.device
    shape = torch.tensor(_spatial_shape(indices, spatial_shape), dtype=torch.long, device=dev)
    offsets = torch.tensor(list(itertools.product((-1, 0, 1), repeat=dims)), dtype=torch.long, device=dev)
    if n == 0:
        return torch.full((offsets.shape[0], 0), -1, dtype=torch.long, device=dev)
    coords = idx[:, 1:]
    if bool(((coords < 0) | (coords >= shape)).any()) or bool((idx[:, 0] < 0).any()):
        raise ValueError(f"sparse indices: coordinates outside the spatial shape {shape.tolist()} "
                         "(or a negative batch index)")
    padded = shape + 2
    strides = torch.ones(dims, dtype=torch.long, device=dev)
    for d in range(dims - 2, -1, -1):
        strides[d] = strides[d + 1] * padded[d + 1]
    cells = int(torch.prod(padded))
    key = idx[:, 0] * cells + ((coords + 1) * strides).sum(1)
    query = key.unsqueeze(0) + (offsets * strides).sum(1, keepdim=True)  # (K, N)
    total = (int(idx[:, 0].max()) + 1) * cells
    if total <= DIRECT_TABLE_CELLS:
        table = torch.full((total,), -1, dtype=torch.long, device=dev)
        table[key] = torch.arange(n, device=dev)
        return table[query]
    sorted_keys, order = torch.sort(key)
    pos = torch.searchsorted(sorted_keys, query).clamp_max(n - 1)
    return torch.where(sorted_keys[pos] == query, order[pos], -1)


def neighbour_pairs(nbr: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Per offset k, the (site, neighbour) rows of the active pairs in ``nbr`` (3^D, N) (-1 = inactive)."""
    k_idx, site = (nbr >= 0).nonzero(as_tuple=True)  # offset-major
    counts = torch.bincount(k_idx, minlength=nbr.shape[0]).tolist()
    return list(zip(site.split(counts), nbr[k_idx, site].split(counts)))


class NeighbourCandidate(nn.Module):
    """Sparse neighbour route: y_u = MLP(b + sum_k w_k * x_{u+k}) over the active 3^D neighbours.

    w_k (3^D, C) are per-offset depthwise weights (a depthwise submanifold convolution: the output
    lives on the input's support, inactive neighbours count as zeros). (N, C) -> (N, C).
    """

    def __init__(self, channels: int, hidden: int, dims: int = 3) -> None:
        super().__init__()
        k = 3 ** dims
        bound = 1.0 / math.sqrt(k)  # depthwise conv default init: fan_in = kernel volume
        self.weight = nn.Parameter(torch.empty(k, channels).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.zeros(channels))
        self.mlp = _site_mlp(channels, hidden)

    def aggregate(self, features: torch.Tensor, nbr: torch.Tensor) -> torch.Tensor:
        """b + sum_k w_k * x_{nbr[k]}: features (N, C), nbr (3^D, N) from :func:`sparse_neighbours`."""
        agg = self.bias.expand_as(features).clone()
        # One index_add per offset: a site has at most one neighbour per offset, so no two rows of an
        # index_add collide and the sum order is fixed (deterministic on every device).
        for k, (site, other) in enumerate(neighbour_pairs(nbr)):
            if len(site):
                agg.index_add_(0, site, self.weight[k] * features.index_select(0, other))
        return agg

    def forward(self, features: torch.Tensor, indices: torch.Tensor,
                spatial_shape: Sequence[int] | None) -> torch.Tensor:
        nbr = sparse_neighbours(indices, spatial_shape)
        if nbr.shape[0] != self.weight.shape[0]:
            raise ValueError(f"NeighbourCandidate: built for {self.weight.shape[0]} offsets, the indices have "
                             f"{indices.shape[1] - 1} spatial dims ({nbr.shape[0]} offsets)")
        return self.mlp(self.aggregate(features, nbr))


class FeatureMLPCandidate(nn.Module):
    """Sparse feature route: a per-site MLP (N, C) -> (N, C)."""

    def __init__(self, channels: int, hidden: int) -> None:
        super().__init__()
        self.mlp = _site_mlp(channels, hidden)

    def forward(self, features: torch.Tensor, indices: torch.Tensor,
                spatial_shape: Sequence[int] | None) -> torch.Tensor:
        return self.mlp(features)
