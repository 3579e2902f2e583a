"""Tent: test-time adaptation of a host's normalization layers without labels.

Re-implemented from the paper's description (Wang, Shelhamer, Liu, Olshausen & Darrell, "Tent: Fully
Test-Time Adaptation by Entropy Minimization", ICLR 2021, §3): on each test batch, the normalization
layers normalize with the batch's own statistics, and only their affine parameters (scale gamma and
shift beta) are updated, by one optimizer step that minimizes the entropy of the model's predictions
on that batch. The update is online: the adapted parameters carry over to the next batch.

For a centre-heatmap 3D detector the prediction whose entropy is minimized is the class heatmap
(:func:`heatmap_entropy`). The reference hosts (``bfr.models``) normalize with BatchNorm (1-D in the
pillar encoder, 2-D everywhere else); Tent adapts the affine parameters of every normalization layer a
host has (BatchNorm, GroupNorm, LayerNorm, InstanceNorm: :func:`norm_layers`), and for BatchNorm drops
the running statistics so that the batch statistics are used (GroupNorm / LayerNorm already normalize
with the sample's own statistics).

Choices (the paper's where it has one):

* Adam, learning rate 1e-3, betas (0.9, 0.999), no weight decay: the paper's CIFAR setting (§4,
  "Adam ... lr 0.001"; its ImageNet setting is SGD 2.5e-4 with momentum at batch 64, far larger
  batches than a 3D detector's). One step per batch.
* The batch's predictions are decoded from the same forward pass whose entropy gives the update (the
  paper's online protocol: one forward and one backward per batch; normalization with the batch's
  statistics acts on this batch, the parameter update from the next batch on).
* :meth:`Tent.reset` restores the host's affine parameters and a fresh optimizer; the grid calls it at
  the start of every (corruption, severity) cell, so each cell is adapted from the host's weights.
"""
from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import nn
import torch.nn.functional as F

from bfr.attach import RepairedHost

#: Adam learning rate of the paper's CIFAR experiments.
TENT_LR = 1e-3
#: Normalization layers whose affine parameters Tent adapts.
NORM_TYPES = (nn.modules.batchnorm._BatchNorm, nn.GroupNorm, nn.LayerNorm, nn.modules.instancenorm._InstanceNorm)


def heatmap_entropy(logits: torch.Tensor) -> torch.Tensor:
    """Mean binary entropy (nats) of a sigmoid heatmap, the quantity Tent minimizes.

    ``logits`` (B, K, H, W) heatmap logits z; with p = sigmoid(z) each cell and class is a Bernoulli
    "object centre here" prediction of entropy -p log p - (1 - p) log(1 - p) = p softplus(-z) +
    (1 - p) softplus(z) (the stable form); the mean over batch, classes and cells is returned.
    """
    p = torch.sigmoid(logits)
    return (p * F.softplus(-logits) + (1 - p) * F.softplus(logits)).mean()


def norm_layers(model: nn.Module) -> list[nn.Module]:
    """The normalization layers of ``model`` that have affine parameters, in module order."""
    return [m for m in model.modules() if isinstance(m, NORM_TYPES) and getattr(m, "weight", None) is not None]


class Tent:
    """A host adapted by Tent while it is scored; ``preprocess`` / ``predict`` as a host's.

    ``predict(batch)`` runs the host on the batch with batch-statistics normalization, takes one Adam
    step on the normalization layers' affine parameters against :func:`heatmap_entropy` of the
    heatmap, and returns the KITTI-format detections of that forward (see the module docstring).
    The host is changed in place (its BatchNorm running statistics are dropped); give Tent its own copy.

    ``host`` may be a repaired host (``bfr.RepairedHost``): Tent then adapts the normalization layers of
    its frozen host only, at test time, and the repair runs as trained (its own normalization layers keep
    their statistics): the repair and Tent act on different parameters, so the two combine.
    """

    def __init__(self, host: nn.Module, lr: float = TENT_LR) -> None:
        self.host, self.lr = host.eval(), lr
        for p in host.parameters():
            p.requires_grad_(False)
        self.norms = norm_layers(host.host if isinstance(host, RepairedHost) else host)
        for m in self.norms:
            if isinstance(m, nn.modules.batchnorm._BatchNorm):
                m.track_running_stats, m.running_mean, m.running_var = False, None, None
        self.params = [p for m in self.norms for p in (m.weight, m.bias) if p is not None]
        for p in self.params:
            p.requires_grad_(True)
        self.initial = [p.detach().clone() for p in self.params]
        self.reset()

    def reset(self) -> None:
        """Back to the host's affine parameters, with a fresh optimizer (start of a new stream)."""
        with torch.no_grad():
            for p, p0 in zip(self.params, self.initial):
                p.copy_(p0)
        self.optimizer = torch.optim.Adam(self.params, lr=self.lr, betas=(0.9, 0.999), weight_decay=0.0)

    def preprocess(self, frames: list[Any]) -> dict[str, Any]:
        return self.host.preprocess(frames)

    def adapt(self, batch: dict[str, Any]) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """One Tent step on ``batch``: (the forward's head outputs, detached; its heatmap entropy)."""
        with torch.enable_grad():
            out = self.host(batch)
            entropy = heatmap_entropy(out["heatmap"])
            self.optimizer.zero_grad(set_to_none=True)
            entropy.backward()
            self.optimizer.step()
        return {k: v.detach() for k, v in out.items()}, entropy.detach()

    def predict(self, batch: dict[str, Any], score_threshold: float = 0.1) -> list[dict[str, np.ndarray]]:
        out, _ = self.adapt(batch)
        return self.host.detections(out, batch, score_threshold)

    def parameter_counts(self) -> tuple[int, int]:
        """(adapted, all) parameter counts: the normalization layers' affine parameters, the host's."""
        return sum(p.numel() for p in self.params), sum(p.numel() for p in self.host.parameters())
