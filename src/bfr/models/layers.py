"""Small building blocks shared by the reference hosts: conv-BN-ReLU stacks, the image backbone
with its FPN, and the 2D BEV backbone.

Everything is plain ``nn.Module`` code with BatchNorm (the real hosts have it, and the freezing
contract of ``bfr.attach`` is tested against it).
"""
from __future__ import annotations

import torch
from torch import nn
import torch.nn.functional as F


def conv_bn_relu(c_in: int, c_out: int, stride: int = 1, kernel: int = 3) -> nn.Sequential:
    """kxk convolution (no bias) -> BatchNorm2d -> ReLU."""
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, kernel, stride=stride, padding=kernel // 2, bias=False),
        nn.BatchNorm2d(c_out),
        nn.ReLU(inplace=True),
    )


def stage(c_in: int, c_out: int, depth: int, stride: int = 2) -> nn.Sequential:
    """One strided conv followed by ``depth - 1`` stride-1 convs (the VGG/SECOND block pattern)."""
    layers = [conv_bn_relu(c_in, c_out, stride)]
    layers += [conv_bn_relu(c_out, c_out) for _ in range(depth - 1)]
    return nn.Sequential(*layers)


class ImageBackbone(nn.Module):
    """A compact strided CNN returning the feature maps of its last stages.

    ``forward(images (B, 3, H, W)) -> tuple`` of (B, channels[i], H / 2^(i+1), W / 2^(i+1)) maps for
    the stages listed in ``out_stages`` (stage i has stride 2^(i+1)).
    """

    def __init__(self, channels: tuple[int, ...] = (16, 32, 64, 96), depth: int = 2,
                 out_stages: tuple[int, ...] = (1, 2, 3)):
        super().__init__()
        c_prev, stages = 3, []
        for i, c in enumerate(channels):
            stages.append(stage(c_prev, c, 1 if i == 0 else depth))
            c_prev = c
        self.stages = nn.ModuleList(stages)
        self.out_stages = tuple(out_stages)
        self.out_channels = tuple(channels[i] for i in out_stages)
        self.strides = tuple(2 ** (i + 1) for i in out_stages)

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, ...]:
        outs, x = [], images
        for i, s in enumerate(self.stages):
            x = s(x)
            if i in self.out_stages:
                outs.append(x)
        return tuple(outs)


class FPN(nn.Module):
    """Feature pyramid network (Lin et al., CVPR 2017): 1x1 laterals, top-down nearest upsampling
    and addition, then a 3x3 output conv per level.

    ``forward(feats: tuple of (B, c_i, H_i, W_i), fine to coarse) -> tuple`` of (B, out, H_i, W_i),
    one per input level (the host's camera boundary, like mmdet's FPN returning a tuple).
    """

    def __init__(self, in_channels: tuple[int, ...], out_channels: int):
        super().__init__()
        self.lateral = nn.ModuleList(nn.Conv2d(c, out_channels, 1) for c in in_channels)
        self.output = nn.ModuleList(conv_bn_relu(out_channels, out_channels) for _ in in_channels)

    def forward(self, feats: tuple[torch.Tensor, ...]) -> tuple[torch.Tensor, ...]:
        lat = [conv(f) for conv, f in zip(self.lateral, feats)]
        for i in range(len(lat) - 2, -1, -1):
            lat[i] = lat[i] + F.interpolate(lat[i + 1], size=lat[i].shape[-2:], mode="nearest")
        return tuple(conv(x) for conv, x in zip(self.output, lat))


class BEVBackbone(nn.Module):
    """SECOND-style 2D BEV backbone (Yan et al., Sensors 2018; PointPillars, Lang et al., CVPR 2019):
    two strided blocks, each upsampled to the first block's resolution and concatenated.

    ``forward(bev (B, c_in, H, W)) -> (B, 2 * up, H / 2, W / 2)``.
    """

    def __init__(self, c_in: int, channels: tuple[int, int] = (64, 128), depth: int = 3, up: int = 64):
        super().__init__()
        self.block1 = stage(c_in, channels[0], depth)
        self.block2 = stage(channels[0], channels[1], depth)
        self.up1 = conv_bn_relu(channels[0], up, kernel=1)
        self.up2 = nn.Sequential(
            nn.ConvTranspose2d(channels[1], up, 2, stride=2, bias=False),
            nn.BatchNorm2d(up),
            nn.ReLU(inplace=True),
        )
        self.out_channels = 2 * up
        self.stride = 2

    def forward(self, bev: torch.Tensor) -> torch.Tensor:
        x1 = self.block1(bev)
        x2 = self.block2(x1)
        return torch.cat([self.up1(x1), self.up2(x2)], dim=1)
