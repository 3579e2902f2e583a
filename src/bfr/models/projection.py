"""Calibrated projection of LiDAR points into the (resized) camera image and bilinear sampling of
image feature maps there: the consumer that BFR-C repairs in the point-fusion host.

The projection matrix ``lidar2img`` (3, 4) maps homogeneous LiDAR coordinates to homogeneous pixel
coordinates of the network's input image (KITTI: ``P2 @ R0_rect @ Tr_velo_to_cam``, scaled to the
resized image and composed with the inverse of any global 3D augmentation, the way mmdet3d's
``point_sample`` undoes flip / rotation / scaling before projecting).
"""
from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F

#: Points closer than this to the camera plane (metres) are treated as not visible.
MIN_DEPTH = 0.1


def project(xyz: torch.Tensor, lidar2img: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Pixel coordinates of LiDAR points.

    Args:
        xyz: (N, 3) LiDAR-frame points. lidar2img: (3, 4).
    Returns:
        uv (N, 2) pixel coordinates (u right, v down; pixel centres at integers) and depth (N,).
    """
    hom = xyz @ lidar2img[:, :3].T + lidar2img[:, 3]
    depth = hom[:, 2]
    uv = hom[:, :2] / depth.clamp(min=MIN_DEPTH).unsqueeze(1)
    return uv, depth


def sample_at(maps: Sequence[torch.Tensor], uv: torch.Tensor, image_size: tuple[int, int],
              padding_mode: str = "zeros") -> torch.Tensor:
    """Bilinearly sample (C_l, h_l, w_l) maps at pixel coordinates of the (H, W) input image.

    Each map covers the image exactly (stride H / h), so pixel u maps to normalized
    ``2 (u + 0.5) / W - 1`` with ``align_corners=False``. Outside a map's pixel centres:
    ``padding_mode`` of ``grid_sample`` (``"zeros"``: blends towards zero within half a map pixel of the
    border and reads zero beyond; ``"border"``: the nearest border value). Returns (N, sum C_l), the
    maps' channels side by side: a transposed view of a contiguous (sum C_l, N) tensor, the layout
    ``grid_sample`` writes (a ``Linear`` reads the view without a copy).
    """
    out = maps[0].new_empty((sum(m.shape[0] for m in maps), uv.shape[0]))
    _sample_into(out, maps, uv, image_size, padding_mode)
    return out.T


def _sample_into(out: torch.Tensor, maps: Sequence[torch.Tensor], uv: torch.Tensor, image_size: tuple[int, int],
                 padding_mode: str = "zeros", weight: torch.Tensor | None = None) -> None:
    """Write :func:`sample_at`'s samples, channels first, into ``out`` (sum C_l, N), times ``weight`` (N,)
    when given. Slice assignment keeps autograd's graph and avoids ``torch.cat`` along the points, which
    is several times slower than a row copy on a CPU."""
    h_img, w_img = image_size
    grid = torch.stack([2 * (uv[:, 0] + 0.5) / w_img - 1, 2 * (uv[:, 1] + 0.5) / h_img - 1], dim=-1).view(1, 1, -1, 2)
    c0 = 0
    for m in maps:
        sampled = F.grid_sample(m.unsqueeze(0), grid, mode="bilinear", padding_mode=padding_mode,
                                align_corners=False)[0, :, 0]
        out[c0:c0 + m.shape[0]] = sampled if weight is None else sampled * weight
        c0 += m.shape[0]


def sample_levels(levels: tuple[torch.Tensor, ...], xyz: list[torch.Tensor], lidar2img: torch.Tensor,
                  image_size: tuple[int, int]) -> torch.Tensor:
    """Image features of every level at each point's calibrated projection, concatenated.

    Args:
        levels: tuple of (B, C_l, h_l, w_l) maps. xyz: B tensors (N_b, 3), sample by sample.
        lidar2img: (B, 3, 4). image_size: (H, W) of the input image.
    Returns:
        (sum N_b, sum C_l) in the order of ``xyz`` (a transposed view, as :func:`sample_at`); rows of
        points behind the camera or outside the image are zero.
    """
    out = levels[0].new_empty((sum(f.shape[1] for f in levels), sum(p.shape[0] for p in xyz)))
    start = 0
    for b, pts in enumerate(xyz):
        uv, depth = project(pts, lidar2img[b])
        end = start + pts.shape[0]
        _sample_into(out[:, start:end], [f[b] for f in levels], uv, image_size,
                     weight=(depth > MIN_DEPTH).to(out.dtype))
        start = end
    return out.T


def in_view(xyz: torch.Tensor, lidar2img: torch.Tensor, image_size: tuple[int, int]) -> torch.Tensor:
    """(N,) bool: points in front of the camera that project inside the (H, W) image (OpenPCDet's
    ``get_fov_flag`` on the network's input image)."""
    return visible(*project(xyz, lidar2img), image_size)


def visible(uv: torch.Tensor, depth: torch.Tensor, image_size: tuple[int, int]) -> torch.Tensor:
    """(N,) bool: projections (``project``'s uv (N, 2), depth (N,)) in front of the camera and inside
    the (H, W) image."""
    h, w = image_size
    return ((depth > MIN_DEPTH) & (uv[:, 0] >= -0.5) & (uv[:, 0] < w - 0.5)
            & (uv[:, 1] >= -0.5) & (uv[:, 1] < h - 0.5))
