"""Centre-based detection head (CenterPoint, Yin, Zhou & Krähenbühl, CVPR 2021; built on
CenterNet, Zhou et al., "Objects as Points", 2019): a class heatmap plus, at each object's centre
cell, the sub-cell offset, z, log size and yaw (sin, cos), and optionally the BEV velocity (vx, vy)
(CenterPoint's nuScenes head). Targets, the penalty-reduced focal loss (CornerNet, Law & Deng, ECCV
2018, eq. 1), decoding and circle NMS are pure torch.

Box convention: (M, 7) x, y, z, l, w, h, yaw in the LiDAR frame, z at the geometric centre
(``bfr.data.boxes.Boxes3D``).
"""
from __future__ import annotations

import math
from typing import Sequence

import torch
from torch import nn
import torch.nn.functional as F

from bfr.geometry import BevGrid
from bfr.models.layers import conv_bn_relu

#: Regression channels: dx, dy (sub-cell offset), z, log l, log w, log h, sin yaw, cos yaw.
REG_CHANNELS = 8
#: CenterNet / CenterPoint heatmap bias init: sigmoid(-2.19) = 0.1 prior.
HEATMAP_PRIOR_BIAS = -2.19
#: CenterPoint: Gaussian radius with min_overlap 0.1 and at least 2 cells; regression weight 0.25.
MIN_OVERLAP = 0.1
MIN_RADIUS = 2
REG_WEIGHT = 0.25
#: Velocity channels (vx, vy, m/s, the boxes' frame) and their weight relative to the box regression
#: (CenterPoint's nuScenes ``code_weights``: 0.2 for vx, vy against 1.0 for the box terms).
VEL_CHANNELS = 2
VEL_WEIGHT = 0.2


class CenterHead(nn.Module):
    """``forward(x (B, C, H, W)) -> {"heatmap": (B, K, H, W) logits, "reg": (B, 8, H, W)}``, plus
    ``"vel"`` (B, 2, H, W) when built with ``velocity=True``."""

    def __init__(self, in_channels: int, num_classes: int, hidden: int = 64, branch: int = 32,
                 velocity: bool = False):
        super().__init__()
        self.shared = conv_bn_relu(in_channels, hidden)
        self.heatmap = nn.Sequential(conv_bn_relu(hidden, branch), nn.Conv2d(branch, num_classes, 1))
        self.reg = nn.Sequential(conv_bn_relu(hidden, branch), nn.Conv2d(branch, REG_CHANNELS, 1))
        nn.init.constant_(self.heatmap[-1].bias, HEATMAP_PRIOR_BIAS)
        if velocity:
            self.vel = nn.Sequential(conv_bn_relu(hidden, branch), nn.Conv2d(branch, VEL_CHANNELS, 1))

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        x = self.shared(x)
        out = {"heatmap": self.heatmap(x), "reg": self.reg(x)}
        if hasattr(self, "vel"):
            out["vel"] = self.vel(x)
        return out


def gaussian_radius(height: torch.Tensor, width: torch.Tensor, min_overlap: float = MIN_OVERLAP) -> torch.Tensor:
    """Largest radius (cells) at which a corner-shifted box keeps IoU >= min_overlap with the true
    one: the minimum of the three quadratic cases of CornerNet §3.1, as CenterNet computes them."""
    a1, b1 = 1.0, height + width
    c1 = width * height * (1 - min_overlap) / (1 + min_overlap)
    r1 = (b1 + torch.sqrt(b1 ** 2 - 4 * a1 * c1)) / 2
    a2, b2 = 4.0, 2 * (height + width)
    c2 = (1 - min_overlap) * width * height
    r2 = (b2 + torch.sqrt(b2 ** 2 - 4 * a2 * c2)) / 2
    a3, b3 = 4 * min_overlap, -2 * min_overlap * (height + width)
    c3 = (min_overlap - 1) * width * height
    r3 = (b3 + torch.sqrt(b3 ** 2 - 4 * a3 * c3)) / 2
    return torch.minimum(torch.minimum(r1, r2), r3)


def build_targets(boxes: list[torch.Tensor], classes: list[torch.Tensor], num_classes: int,
                  grid: BevGrid, shape: tuple[int, int], max_objects: int = 64,
                  velocities: list[torch.Tensor] | None = None) -> dict[str, torch.Tensor]:
    """CenterPoint training targets on a (H, W) output map covering ``grid``.

    Args:
        boxes: per sample (M_i, 7) LiDAR boxes. classes: per sample (M_i,) long class ids.
        velocities: per sample (M_i, 2) vx, vy (NaN where unknown), or None.
    Returns:
        heatmap (B, K, H, W) in [0, 1] (1 at each centre cell, Gaussian splats, max over objects),
        index (B, max_objects) long flat cell index, mask (B, max_objects) bool,
        reg (B, max_objects, 8) regression targets; with ``velocities`` also vel (B, max_objects, 2)
        (0 where unknown) and vel_mask (B, max_objects) bool (a centre with a finite velocity).
    """
    h, w = shape
    bsz = len(boxes)
    sx = (grid.x_range[1] - grid.x_range[0]) / w
    sy = (grid.y_range[1] - grid.y_range[0]) / h
    heatmap = torch.zeros(bsz, num_classes, h, w)
    index = torch.zeros(bsz, max_objects, dtype=torch.long)
    mask = torch.zeros(bsz, max_objects, dtype=torch.bool)
    reg = torch.zeros(bsz, max_objects, REG_CHANNELS)
    vel = torch.zeros(bsz, max_objects, VEL_CHANNELS)
    vel_mask = torch.zeros(bsz, max_objects, dtype=torch.bool)
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32),
                            indexing="ij")
    for b, (bx, cls) in enumerate(zip(boxes, classes)):
        bx = bx.float()
        cx = (bx[:, 0] - grid.x_range[0]) / sx
        cy = (bx[:, 1] - grid.y_range[0]) / sy
        inside = (cx >= 0) & (cx < w) & (cy >= 0) & (cy < h) & (bx[:, 3] > 0) & (bx[:, 4] > 0)
        bx, cls = bx[inside][:max_objects], cls[inside][:max_objects]
        cx, cy = cx[inside][:max_objects], cy[inside][:max_objects]
        m = bx.shape[0]
        if m == 0:
            continue
        if velocities is not None:
            v = velocities[b].float()[inside][:max_objects]
            known = torch.isfinite(v).all(dim=1)
            vel[b, :m] = torch.where(known[:, None], v, torch.zeros_like(v))
            vel_mask[b, :m] = known
        ix, iy = cx.floor(), cy.floor()
        radius = gaussian_radius(bx[:, 4] / sy, bx[:, 3] / sx).floor().clamp(min=MIN_RADIUS)
        sigma = (2 * radius + 1) / 6
        dx2 = (xs[None] - ix[:, None, None]) ** 2
        dy2 = (ys[None] - iy[:, None, None]) ** 2
        window = (dx2 <= radius[:, None, None] ** 2) & (dy2 <= radius[:, None, None] ** 2)
        splat = torch.exp(-(dx2 + dy2) / (2 * sigma[:, None, None] ** 2)) * window
        onehot = F.one_hot(cls.long(), num_classes).float()
        heatmap[b] = torch.einsum("mk,mhw->mkhw", onehot, splat).amax(dim=0)
        index[b, :m] = (iy * w + ix).long()
        mask[b, :m] = True
        reg[b, :m] = torch.stack([
            cx - ix, cy - iy, bx[:, 2], bx[:, 3].log(), bx[:, 4].log(), bx[:, 5].log(),
            torch.sin(bx[:, 6]), torch.cos(bx[:, 6]),
        ], dim=1)
    targets = {"heatmap": heatmap, "index": index, "mask": mask, "reg": reg}
    if velocities is not None:
        targets.update(vel=vel, vel_mask=vel_mask)
    return targets


def focal_loss(logits: torch.Tensor, target: torch.Tensor, alpha: float = 2.0, beta: float = 4.0) -> torch.Tensor:
    """Penalty-reduced pixel-wise focal loss of CornerNet eq. 1, normalized by the number of
    centres: positives ``-(1-p)^a log p`` where target == 1, negatives
    ``-(1-y)^b p^a log(1-p)`` elsewhere."""
    logp = F.logsigmoid(logits)
    log1mp = F.logsigmoid(-logits)
    p = logp.exp()
    pos = target.eq(1).to(logits.dtype)
    pos_loss = -((1 - p) ** alpha) * logp * pos
    neg_loss = -((1 - target) ** beta) * (p ** alpha) * log1mp * (1 - pos)
    return (pos_loss.sum() + neg_loss.sum()) / pos.sum().clamp(min=1)


def masked_l1(pred: torch.Tensor, index: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean L1 between ``pred`` (B, C, H, W) gathered at flat cells ``index`` (B, M) and ``target``
    (B, M, C), over the entries where ``mask`` (B, M) is True (each entry weighs its C channels)."""
    gathered = pred.flatten(2).transpose(1, 2).gather(1, index.unsqueeze(-1).expand(-1, -1, pred.shape[1]))
    m = mask.unsqueeze(-1).to(pred.dtype)
    return (F.l1_loss(gathered, target, reduction="none") * m).sum() / m.sum().clamp(min=1)


def head_loss(out: dict[str, torch.Tensor], targets: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """CenterPoint loss terms: ``heatmap`` (focal), ``reg`` (L1 at centre cells, weight 0.25) and,
    when the head predicts and the targets hold velocities, ``vel`` (L1 at centres with a known
    velocity, weight 0.25 * 0.2)."""
    l1 = masked_l1(out["reg"], targets["index"], targets["reg"], targets["mask"])
    terms = {"heatmap": focal_loss(out["heatmap"], targets["heatmap"]), "reg": REG_WEIGHT * l1}
    if "vel" in out and "vel" in targets:
        terms["vel"] = REG_WEIGHT * VEL_WEIGHT * masked_l1(out["vel"], targets["index"], targets["vel"],
                                                            targets["vel_mask"])
    return terms


def circle_nms(centres: torch.Tensor, scores: torch.Tensor, radius: float) -> torch.Tensor:
    """CenterPoint's circle NMS: greedily keep the highest score, drop others whose BEV centre lies
    within ``radius`` metres. centres (M, 2), scores (M,) -> kept indices sorted by score."""
    order = scores.argsort(descending=True)
    c = centres[order]
    close = torch.cdist(c, c) < radius
    keep = torch.ones(len(order), dtype=torch.bool)
    for i in range(len(order)):  # over detections (<= top-k), not points
        if keep[i]:
            later = close[i].clone()
            later[: i + 1] = False
            keep &= ~later
    return order[keep]


def decode(out: dict[str, torch.Tensor], grid: BevGrid, top_k: int = 100, score_threshold: float = 0.1,
           nms_radius: float | Sequence[float] = 1.2) -> list[dict[str, torch.Tensor]]:
    """Boxes from head outputs: 3x3 max-pool peaks of the sigmoid heatmap (CenterNet), top-k, score
    threshold, then circle NMS per class (``nms_radius`` metres, one for all classes or one per class).
    Returns per sample {"boxes": (M, 7), "scores": (M,), "labels": (M,)}, plus "velocity" (M, 2)
    when ``out`` has ``"vel"``."""
    heat = out["heatmap"].sigmoid()
    bsz, k, h, w = heat.shape
    peaks = heat * (F.max_pool2d(heat, 3, stride=1, padding=1) == heat)
    scores, flat = peaks.flatten(1).topk(min(top_k, k * h * w), dim=1)
    labels, cell = flat // (h * w), flat % (h * w)
    iy, ix = (cell // w).float(), (cell % w).float()
    reg = out["reg"].flatten(2).gather(2, cell.unsqueeze(1).expand(-1, REG_CHANNELS, -1))  # (B, 8, k)
    sx = (grid.x_range[1] - grid.x_range[0]) / w
    sy = (grid.y_range[1] - grid.y_range[0]) / h
    x = grid.x_range[0] + (ix + reg[:, 0]) * sx
    y = grid.y_range[0] + (iy + reg[:, 1]) * sy
    size = reg[:, 3:6].clamp(max=math.log(50.0)).exp()
    yaw = torch.atan2(reg[:, 6], reg[:, 7])
    boxes = torch.stack([x, y, reg[:, 2], size[:, 0], size[:, 1], size[:, 2], yaw], dim=-1)
    vel = out["vel"].flatten(2).gather(2, cell.unsqueeze(1).expand(-1, VEL_CHANNELS, -1)).transpose(1, 2) \
        if "vel" in out else None  # (B, k, 2)
    radii = [nms_radius] * k if isinstance(nms_radius, (int, float)) else list(nms_radius)
    if len(radii) != k:
        raise ValueError(f"decode: {len(radii)} NMS radii for {k} classes")
    results = []
    for b in range(bsz):
        sel = scores[b] > score_threshold
        bx, sc, lb = boxes[b][sel], scores[b][sel], labels[b][sel]
        keep = torch.cat([
            torch.nonzero(lb == c, as_tuple=True)[0][circle_nms(bx[lb == c, :2], sc[lb == c], radii[c])]
            for c in range(k)
        ]) if sel.any() else torch.zeros(0, dtype=torch.long)
        keep = keep[sc[keep].argsort(descending=True)]
        det = {"boxes": bx[keep], "scores": sc[keep], "labels": lb[keep]}
        if vel is not None:
            det["velocity"] = vel[b][sel][keep]
        results.append(det)
    return results
