"""A small fusion host with every boundary type real hosts produce (MVX-Net, Focals Conv-F, MoME).

It is for tests, benchmarks and the demo of the attach API, not for detection quality:

* ``img_neck`` returns a **tuple** of FPN levels (MVX-Net's ``img_neck``), read by calibrated point sampling;
* ``backbone_3d.semseg`` returns a **dict** with ``'layer1_feat2d'`` (Focals Conv-F);
* ``backbone_3d.conv3`` returns a ``(SparseTensor, extra)`` **tuple** (OpenPCDet's spconv stages);
* ``pts_bbox_head.transformer`` takes the BEV map and a camera level as **positional inputs** (MoME);
* BatchNorm throughout, so the freezing contract is exercised.

``forward(batch)`` takes ``{"images": (B, 3, H, W), "points": [(N_b, 4)], "lidar2img": (B, 3, 4)}``
and returns ``{"heatmap": (B, 1, Hb, Wb), "box": (B, 7, Hb, Wb)}``.
"""
from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from bfr.sparse import SparseTensor


def conv_bn(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU())


class ToyFPN(nn.Module):
    """Lateral 1x1 convs + top-down sum; returns a tuple of levels (fine to coarse)."""

    def __init__(self, in_channels: list[int], out_channels: list[int]) -> None:
        super().__init__()
        self.lateral = nn.ModuleList(nn.Conv2d(ci, out_channels[0], 1) for ci in in_channels)
        self.out = nn.ModuleList(conv_bn(out_channels[0], co) for co in out_channels)

    def forward(self, feats: list[torch.Tensor]) -> tuple[torch.Tensor, ...]:
        lat = [l(f) for l, f in zip(self.lateral, feats)]
        for i in range(len(lat) - 2, -1, -1):
            lat[i] = lat[i] + F.interpolate(lat[i + 1], size=lat[i].shape[-2:], mode="nearest")
        return tuple(o(x) for o, x in zip(self.out, lat))


class ToyImageBackbone(nn.Module):
    """A plain strided conv stack: ``levels`` stages of ``depth`` conv-BN-ReLU blocks, channels doubling."""

    def __init__(self, width: int, levels: int, depth: int = 1) -> None:
        super().__init__()
        chans = [width * 2**i for i in range(levels)]
        self.stem = conv_bn(3, width, 2)
        self.stages = nn.ModuleList(
            nn.Sequential(conv_bn(c_in, c_out, 2), *(conv_bn(c_out, c_out) for _ in range(depth - 1)))
            for c_in, c_out in zip([width] + chans[:-1], chans))
        self.channels = chans

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = self.stem(x)
        out = []
        for s in self.stages:
            x = s(x)
            out.append(x)
        return out


class SemSeg(nn.Module):
    """Focals' PyramidFeat2D analogue: returns ``{'layer1_feat2d': (B, C, H/4, W/4)}``."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.body = nn.Sequential(conv_bn(3, channels, 2), conv_bn(channels, channels, 2))

    def forward(self, images: torch.Tensor) -> dict[str, torch.Tensor]:
        return {"layer1_feat2d": self.body(images), "stride": torch.tensor(4)}


class SparseStage(nn.Module):
    """A per-site linear + BatchNorm1d on a sparse tensor; returns ``(sparse, extra)`` like spconv stages."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.lin = nn.Linear(channels, channels, bias=False)
        self.bn = nn.BatchNorm1d(channels)

    def forward(self, x: SparseTensor, extra: dict[str, Any]) -> tuple[SparseTensor, dict[str, Any]]:
        return x.replace_feature(torch.relu(self.bn(self.lin(x.features)))), extra


class Backbone3D(nn.Module):
    def __init__(self, image_channels: int, point_channels: int) -> None:
        super().__init__()
        self.semseg = SemSeg(image_channels)
        self.conv3 = SparseStage(point_channels)


class Transformer(nn.Module):
    """MoME's MultiExpert stand-in: fuses the BEV map with a pooled camera level (positional inputs)."""

    def __init__(self, bev_channels: int, image_channels: int) -> None:
        super().__init__()
        self.img_proj = nn.Linear(image_channels, bev_channels)
        self.mix = conv_bn(bev_channels, bev_channels)

    def forward(self, bev: torch.Tensor, img: torch.Tensor) -> torch.Tensor:
        b = bev.shape[0]
        ctx = self.img_proj(img.mean(dim=(2, 3)).view(b, -1, img.shape[1]).mean(1))
        return self.mix(bev + ctx[:, :, None, None])


class Head(nn.Module):
    def __init__(self, channels: int) -> None:
        super().__init__()
        self.shared_conv = conv_bn(channels, channels)
        self.transformer: Transformer
        self.heatmap = nn.Conv2d(channels, 1, 1)
        self.box = nn.Conv2d(channels, 7, 1)


class ToyFusionHost(nn.Module):
    """A point-sampling fusion detector in miniature (see the module docstring).

    Args:
        width: base image width (channels of the finest backbone stage).
        levels: number of FPN levels returned by ``img_neck``.
        depth: conv blocks per image backbone stage.
        fpn_channels: channels per FPN level (levels may differ); default all ``2 * width``.
        bev: (H, W) cells of the BEV grid; ``bev_range`` the (x0, y0, x1, y1) metres it covers.
    """

    def __init__(
        self,
        width: int = 8,
        levels: int = 3,
        depth: int = 1,
        fpn_channels: list[int] | None = None,
        point_channels: int = 32,
        bev: tuple[int, int] = (32, 32),
        bev_range: tuple[float, float, float, float] = (0.0, -20.0, 40.0, 20.0),
    ) -> None:
        super().__init__()
        fpn_channels = fpn_channels or [2 * width] * levels
        self.bev, self.bev_range = bev, bev_range
        self.img_backbone = ToyImageBackbone(width, levels, depth)
        self.img_neck = ToyFPN(self.img_backbone.channels, fpn_channels)
        self.backbone_3d = Backbone3D(width, point_channels)
        in_point = 4 + sum(fpn_channels) + width
        self.point_mlp = nn.Sequential(nn.Linear(in_point, point_channels, bias=False),
                                       nn.BatchNorm1d(point_channels), nn.ReLU())
        self.bev_backbone = nn.Sequential(conv_bn(point_channels, point_channels),
                                          conv_bn(point_channels, point_channels))
        self.pts_bbox_head = Head(point_channels)
        self.pts_bbox_head.transformer = Transformer(point_channels, fpn_channels[0])

    # -- pieces ----------------------------------------------------------------------------------
    @staticmethod
    def sample_levels(levels: list[torch.Tensor], points: list[torch.Tensor], lidar2img: torch.Tensor,
                      image_hw: tuple[int, int]) -> list[torch.Tensor]:
        """Calibrated point sampling: per sample, (N_b, sum C_l) bilinear image features at each point."""
        out = []
        h, w = image_hw
        for b, pts in enumerate(points):
            xyz1 = torch.cat([pts[:, :3], torch.ones_like(pts[:, :1])], dim=1)
            uvw = xyz1 @ lidar2img[b].T
            depth = uvw[:, 2:3].clamp(min=1e-3)
            uv = uvw[:, :2] / depth
            grid = torch.stack([uv[:, 0] / (w - 1) * 2 - 1, uv[:, 1] / (h - 1) * 2 - 1], dim=-1)
            feats = [F.grid_sample(lvl[b:b + 1], grid.view(1, 1, -1, 2), align_corners=True)[0, :, 0].T
                     for lvl in levels]
            out.append(torch.cat(feats, dim=1))
        return out

    def pillars(self, feats: list[torch.Tensor], points: list[torch.Tensor]) -> SparseTensor:
        """Mean-pool point features into occupied BEV cells -> SparseTensor with [batch, y, x] indices."""
        hb, wb = self.bev
        x0, y0, x1, y1 = self.bev_range
        rows, keys = [], []
        for b, (f, pts) in enumerate(zip(feats, points)):
            ix = ((pts[:, 0] - x0) / (x1 - x0) * wb).long().clamp(0, wb - 1)
            iy = ((pts[:, 1] - y0) / (y1 - y0) * hb).long().clamp(0, hb - 1)
            keys.append((b * hb + iy) * wb + ix)
            rows.append(f)
        key = torch.cat(keys)
        feat = torch.cat(rows)
        uniq, inv = torch.unique(key, return_inverse=True)
        pooled = feat.new_zeros(len(uniq), feat.shape[1]).index_add_(0, inv, feat)
        pooled = pooled / torch.bincount(inv, minlength=len(uniq)).unsqueeze(1).to(feat.dtype)
        idx = torch.stack([uniq // (hb * wb), (uniq // wb) % hb, uniq % wb], dim=1).int()
        return SparseTensor(pooled, idx, (hb, wb), len(points))

    def forward(self, batch: dict[str, Any]) -> dict[str, torch.Tensor]:
        images, points = batch["images"], batch["points"]
        levels = list(self.img_neck(self.img_backbone(images)))
        semseg = self.backbone_3d.semseg(images)["layer1_feat2d"]
        sampled = self.sample_levels(levels + [semseg], points, batch["lidar2img"], images.shape[-2:])
        point_feats = self.point_mlp(torch.cat([torch.cat(points), torch.cat(sampled)], dim=1))
        split = point_feats.split([len(p) for p in points])
        sparse, _ = self.backbone_3d.conv3(self.pillars(list(split), points), {"stage": 3})
        bev = self.pts_bbox_head.shared_conv(self.bev_backbone(sparse.dense()))
        bev = self.pts_bbox_head.transformer(bev, levels[0])
        return {"heatmap": self.pts_bbox_head.heatmap(bev), "box": self.pts_bbox_head.box(bev)}

    def loss(self, batch: dict[str, Any]) -> torch.Tensor:
        """A detection-like loss against ``batch["heatmap_target"]`` (B, 1, Hb, Wb) and ``batch["box_target"]``."""
        out = self(batch)
        return F.binary_cross_entropy_with_logits(out["heatmap"], batch["heatmap_target"]) + F.l1_loss(
            out["box"], batch["box_target"])


def toy_batch(host: ToyFusionHost, batch_size: int = 2, image_hw: tuple[int, int] = (64, 128),
              points_per_sample: int = 500, seed: int = 0) -> dict[str, Any]:
    """A random but well-formed batch for :class:`ToyFusionHost` (points in front of a pinhole camera)."""
    g = torch.Generator().manual_seed(seed)
    h, w = image_hw
    x0, y0, x1, y1 = host.bev_range
    points = []
    for _ in range(batch_size):
        n = points_per_sample
        x = x0 + 2 + (x1 - x0 - 2) * torch.rand(n, generator=g)
        y = (y0 + (y1 - y0) * torch.rand(n, generator=g)) * 0.9
        z = -1.5 + 2 * torch.rand(n, generator=g)
        points.append(torch.stack([x, y, z, torch.rand(n, generator=g)], dim=1))
    f = float(w)
    # LiDAR (x forward, y left, z up) -> camera (x right, y down, z forward) -> pixels.
    lidar2cam = torch.tensor([[0.0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0]])
    k = torch.tensor([[f / 2, 0, w / 2], [0, f / 2, h / 2], [0, 0, 1]])
    hb, wb = host.bev
    return {
        "images": torch.rand(batch_size, 3, h, w, generator=g),
        "points": points,
        "lidar2img": (k @ lidar2cam).expand(batch_size, 3, 4).clone(),
        "heatmap_target": (torch.rand(batch_size, 1, hb, wb, generator=g) > 0.95).float(),
        "box_target": torch.randn(batch_size, 7, hb, wb, generator=g),
    }
