"""BFR-C: the camera boundary repair (paper §3.2, eqs. 3-4).

For every camera level l the host consumes, an independent project-spatial-restore residual

    R_l = 1x1 conv (c_l -> b) -> GN -> ReLU -> 3x3 conv (b -> b) -> GN -> ReLU -> 1x1 conv (b -> c_l)

is added through a per-channel, zero-initialized scale: ``C'_l = C_l + gamma_l * R_l(C_l)``. Because
every gamma_l starts at exactly zero, the repaired pyramid equals the host's bit for bit before
training. Inputs are (B * N_views, C, H, W), so one module serves every camera view.

While training, each level's C_l + gamma_l * R_l(C_l) is recomputed in the backward pass instead of being kept
(activation checkpointing, Chen et al., "Training Deep Nets with Sublinear Memory Cost", 2016): BFR-C
reads the levels at full resolution, so its two bottleneck maps per level would otherwise be a large
share of what repair training holds, while recomputing them costs one extra repair forward (a few
per cent of the host's). The values and gradients are the same either way.
"""
from __future__ import annotations

import torch
from torch import nn
from torch.utils.checkpoint import checkpoint

from bfr.config import CameraRepairConfig


class CameraResidual(nn.Module):
    """R_l of eq. 4 for one level with ``channels`` channels and a ``bottleneck``-wide middle."""

    def __init__(self, channels: int, bottleneck: int, groups: int) -> None:
        super().__init__()
        if bottleneck % groups:
            raise ValueError(f"bottleneck {bottleneck} is not divisible by {groups} GroupNorm groups")
        self.project = nn.Conv2d(channels, bottleneck, 1)
        self.norm1 = nn.GroupNorm(groups, bottleneck)
        self.spatial = nn.Conv2d(bottleneck, bottleneck, 3, padding=1)
        self.norm2 = nn.GroupNorm(groups, bottleneck)
        self.restore = nn.Conv2d(bottleneck, channels, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(N, C, H, W) -> (N, C, H, W)."""
        x = torch.relu(self.norm1(self.project(x)))
        x = torch.relu(self.norm2(self.spatial(x)))
        return self.restore(x)


class CameraRepair(nn.Module):
    """BFR-C over L camera levels (channels may differ per level).

    After a forward, ``self.deltas`` holds delta_l = C'_l - C_l for each level, (N, C_l, H_l, W_l),
    and ``self.energies`` each level's per-view feature energy mean(C_l^2), (N,), detached;
    :func:`bfr.repair.losses.camera_residual_loss` turns them into the clean-camera term of eq. 8.
    """

    def __init__(self, channels: list[int], bottleneck: int = 64, groups: int = 8) -> None:
        super().__init__()
        self.channels = list(channels)
        self.residuals = nn.ModuleList(CameraResidual(c, bottleneck, groups) for c in self.channels)
        self.gammas = nn.ParameterList(nn.Parameter(torch.zeros(c)) for c in self.channels)
        self.deltas: list[torch.Tensor] = []
        self.energies: list[torch.Tensor] = []

    @classmethod
    def from_config(cls, cfg: CameraRepairConfig) -> "CameraRepair":
        return cls(cfg.channels, cfg.bottleneck, cfg.groups)

    def forward(self, levels: list[torch.Tensor]) -> list[torch.Tensor]:
        """Levels [(N, C_l, H_l, W_l)] -> repaired levels of the same shapes."""
        if len(levels) != len(self.channels):
            raise ValueError(
                f"CameraRepair was configured for {len(self.channels)} level(s) with channels "
                f"{self.channels}, but the boundary provides {len(levels)} level(s) with channels "
                f"{[int(x.shape[1]) for x in levels]}"
            )
        out, self.deltas, self.energies = [], [], []
        recompute = torch.is_grad_enabled() and self.training
        for l, (x, residual, gamma) in enumerate(zip(levels, self.residuals, self.gammas)):
            if x.dim() != 4 or x.shape[1] != gamma.numel():
                raise ValueError(
                    f"CameraRepair level {l}: expected (N, {gamma.numel()}, H, W), got {tuple(x.shape)}"
                )
            repaired = (checkpoint(_add_residual, x, residual, gamma, use_reentrant=False) if recompute
                        else _add_residual(x, residual, gamma))
            self.deltas.append(repaired - x)
            self.energies.append(x.detach().flatten(1).square().mean(1))
            out.append(repaired)
        return out


def _add_residual(x: torch.Tensor, residual: CameraResidual, gamma: torch.Tensor) -> torch.Tensor:
    """Eq. 3 for one level: C_l + gamma_l * R_l(C_l), (N, C, H, W)."""
    return x + gamma.view(1, -1, 1, 1) * residual(x)
