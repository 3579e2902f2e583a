"""Pillars on a BEV grid (PointPillars, Lang et al., CVPR 2019): point decoration,
the pillar feature stage (optionally fused with image features sampled at each point's calibrated
projection, as in MVX-Net's PointFusion, Sindagi et al., ICRA 2019) and scatter-max to pillars
(:class:`PillarMaxPool`, a submodule so that the per-point features it reads are a selectable
boundary: ``"pillar_stage.pool:input[0]"``).

Scatter operations are pure PyTorch (``torch.unique`` + ``scatter_reduce``); no compiled ops.
"""
from __future__ import annotations

import torch
from torch import nn

from bfr.geometry import BevGrid
from bfr.models.projection import sample_levels
from bfr.sparse import SparseTensor


def linear_bn_relu(c_in: int, c_out: int) -> nn.Sequential:
    """Per-point Linear (no bias) -> BatchNorm1d -> ReLU (the PointPillars PFN layer)."""
    return nn.Sequential(nn.Linear(c_in, c_out, bias=False), nn.BatchNorm1d(c_out), nn.ReLU(inplace=True))


#: Decorated point features: x, y, z, intensity, offset to the pillar's point mean (3), offset to
#: the pillar centre (2) (PointPillars §2.1).
POINT_FEATURES = 9
#: How the stage reads the intensity channel: ``"raw"`` as stored, or ``"tanh"``, bounded to (-1, 1)
#: as OpenPCDet's Waymo loader does (``WaymoDataset.get_lidar``). In [0, 1] tanh is nearly the
#: identity; a corrupted return with intensity 9 (Crosstalk adds N(0, 3^2) to every channel) cannot
#: dominate its pillar's max-pool. The x, y, z features are bounded by the grid's range filter.
POINT_INTENSITY = ("raw", "tanh")


class PillarMaxPool(nn.Module):
    """Max-pool per-point features to their pillars (PointPillars §2.1), no parameters.

    ``forward(points) -> pillars``: ``points`` is a :class:`SparseTensor` with one row per point,
    features (N, C) and int32 indices (N, 3) [batch, iy, ix] of the point's pillar (rows may share an
    index); the result has one row per occupied pillar, in ascending (batch, iy, ix) order, with the
    channel-wise max of its points.
    """

    def forward(self, points: SparseTensor) -> SparseTensor:
        ny, nx = points.spatial_shape
        idx = points.indices.long()
        flat = (idx[:, 0] * ny + idx[:, 1]) * nx + idx[:, 2]
        uniq, inverse = torch.unique(flat, return_inverse=True)
        feats = points.features
        pooled = feats.new_zeros((uniq.shape[0], feats.shape[1])).scatter_reduce(
            0, inverse[:, None].expand_as(feats), feats, reduce="amax", include_self=False)
        indices = torch.stack([uniq // (nx * ny), (uniq // nx) % ny, uniq % nx], dim=1).to(torch.int32)
        return SparseTensor(features=pooled, indices=indices, spatial_shape=(ny, nx), batch_size=points.batch_size)


class PillarStage(nn.Module):
    """Pillar feature stage: decorate points, encode them, optionally fuse image features sampled at
    every point's calibrated projection from every FPN level, and max-pool per occupied pillar.

    ``forward(points, img_feats=None, lidar2img=None, image_size=None) -> SparseTensor`` with
    features (P, out_channels) per occupied pillar and int32 indices (P, 3) [batch, iy, ix].

    Args:
        points: list of B (N_i, >=4) tensors (x, y, z, intensity, ...) in the LiDAR frame.
        img_feats: tuple of (B, C_l, h_l, w_l) camera levels (the BFR-C boundary), or None for a
            LiDAR-only stage.
        lidar2img: (B, 3, 4) projection to the input image. image_size: (H, W) of that image.
        point_intensity: how the intensity channel is read (``POINT_INTENSITY``).
    """

    def __init__(self, grid: BevGrid, out_channels: int = 64, point_channels: int = 32,
                 image_channels: int = 0, fused_image_channels: int = 32, point_intensity: str = "tanh"):
        super().__init__()
        if point_intensity not in POINT_INTENSITY:
            raise ValueError(f"point_intensity {point_intensity!r}: expected one of {POINT_INTENSITY}")
        self.grid = grid
        self.point_intensity = point_intensity
        self.out_channels = out_channels
        self.point_mlp = linear_bn_relu(POINT_FEATURES, point_channels)
        self.use_image = image_channels > 0
        fused = point_channels
        if self.use_image:
            self.image_mlp = linear_bn_relu(image_channels, fused_image_channels)
            fused += fused_image_channels
        self.fuse = linear_bn_relu(fused, out_channels)
        self.pool = PillarMaxPool()

    def forward(self, points: list[torch.Tensor], img_feats: tuple[torch.Tensor, ...] | None = None,
                lidar2img: torch.Tensor | None = None,
                image_size: tuple[int, int] | None = None) -> SparseTensor:
        grid = self.grid
        ref = points[0] if points else torch.zeros(0, 4)
        xyz_all = torch.cat([p[:, :3] for p in points]) if points else ref.new_zeros((0, 3))
        inten_all = torch.cat([p[:, 3] for p in points]) if points else ref.new_zeros((0,))
        batch_all = torch.cat([torch.full((p.shape[0],), i, dtype=torch.long) for i, p in enumerate(points)]
                              ) if points else torch.zeros(0, dtype=torch.long)
        keep = grid.in_range(xyz_all)
        xyz, inten, bidx = xyz_all[keep], inten_all[keep], batch_all[keep]
        if self.point_intensity == "tanh":
            inten = torch.tanh(inten)
        cell = grid.cell_of(xyz)
        flat = (bidx * grid.ny + cell[:, 0]) * grid.nx + cell[:, 1]
        uniq, inverse = torch.unique(flat, return_inverse=True)
        n_pillars = uniq.shape[0]

        counts = torch.zeros(n_pillars, dtype=xyz.dtype).index_add_(0, inverse, torch.ones_like(inten))
        mean = torch.zeros(n_pillars, 3, dtype=xyz.dtype).index_add_(0, inverse, xyz) / counts.clamp(min=1)[:, None]
        centre = torch.stack([
            grid.x_range[0] + (cell[:, 1].to(xyz.dtype) + 0.5) * grid.cell,
            grid.y_range[0] + (cell[:, 0].to(xyz.dtype) + 0.5) * grid.cell,
        ], dim=1)
        decorated = torch.cat([xyz, inten[:, None], xyz - mean[inverse], xyz[:, :2] - centre], dim=1)
        feats = self.point_mlp(decorated)
        if self.use_image:
            if img_feats is None or lidar2img is None or image_size is None:
                raise ValueError("PillarStage built with image_channels > 0 needs img_feats, lidar2img, image_size")
            # points stay in sample order (concatenated per sample, masked in place)
            per_sample = xyz.split(torch.bincount(bidx, minlength=len(points)).tolist())
            sampled = sample_levels(img_feats, list(per_sample), lidar2img, image_size)
            feats = torch.cat([feats, self.image_mlp(sampled)], dim=1)
        feats = self.fuse(feats)

        point_sites = torch.stack([bidx, cell[:, 0], cell[:, 1]], dim=1).to(torch.int32)
        return self.pool(SparseTensor(features=feats, indices=point_sites, spatial_shape=(grid.ny, grid.nx),
                                      batch_size=len(points)))
