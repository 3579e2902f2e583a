"""Calibrated projection of LiDAR points into the (resized) camera image and bilinear sampling of
image feature maps there: the consumer that BFR-C repairs in the point-fusion host.

The projection matrix ``lidar2img`` (3, 4) maps homogeneous LiDAR coordinates to homogeneous pixel
coordinates of the network's input image (KITTI: ``P2 @ R0_rect @ Tr_velo_to_cam``, scaled to the
resized image and composed with the inverse of any global 3D augmentation, the way mmdet3d's
``point_sample`` undoes flip / rotation / scaling before projecting).
"""
from __future__ import annotations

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


def sample_at(feature: torch.Tensor, uv: torch.Tensor, image_size: tuple[int, int],
              padding_mode: str = "zeros") -> torch.Tensor:
    """Bilinearly sample a (C, h, w) map at pixel coordinates of the (H, W) input image.

    The map covers the image exactly (stride H / h), so pixel u maps to normalized
    ``2 (u + 0.5) / W - 1`` with ``align_corners=False``. Outside the map's pixel centres:
    ``padding_mode`` of ``grid_sample`` (``"zeros"``: blends towards zero within half a map pixel of the
    border and reads zero beyond; ``"border"``: the nearest border value). Returns (N, C).
    """
    h_img, w_img = image_size
    grid = torch.stack([2 * (uv[:, 0] + 0.5) / w_img - 1, 2 * (uv[:, 1] + 0.5) / h_img - 1], dim=-1)
    out = F.grid_sample(feature.unsqueeze(0), grid.view(1, 1, -1, 2), mode="bilinear",
                        padding_mode=padding_mode, align_corners=False)
    return out[0, :, 0].T


def sample_levels(levels: tuple[torch.Tensor, ...], xyz: list[torch.Tensor], lidar2img: torch.Tensor,
                  image_size: tuple[int, int]) -> torch.Tensor:
    """Image features of every level at each point's calibrated projection, concatenated.

    Args:
        levels: tuple of (B, C_l, h_l, w_l) maps. xyz: B tensors (N_b, 3), sample by sample.
        lidar2img: (B, 3, 4). image_size: (H, W) of the input image.
    Returns:
        (sum N_b, sum C_l) in the order of ``xyz``; rows of points behind the camera or outside the
        image are zero.
    """
    out = []
    for b, pts in enumerate(xyz):
        uv, depth = project(pts, lidar2img[b])
        feats = torch.cat([sample_at(f[b], uv, image_size) for f in levels], dim=1)
        out.append(feats * (depth > MIN_DEPTH).unsqueeze(1).to(feats.dtype))
    return torch.cat(out)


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
