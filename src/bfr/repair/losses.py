"""Auxiliary repair losses of paper §3.4; each returns a named scalar the trainer logs.

None of them is computed at inference: the trainer calls them only in training mode.
"""
from __future__ import annotations

import torch

# --- BFR-C ------------------------------------------------------------------------------------


def camera_residual_loss(
    deltas: list[torch.Tensor], camera_clean: torch.Tensor, weight: float
) -> torch.Tensor:
    """lambda_C * m_C * sum_l ||delta_l||^2 / |delta_l| (eq. 8), averaged over the batch.

    Args:
        deltas: per level (B * V, C_l, H_l, W_l), the residuals ``CameraRepair.deltas`` (V views per sample).
        camera_clean: (B,) bool, m_C: True where the sample's camera input is clean.
        weight: lambda_C.
    Returns:
        A scalar: the batch mean over samples of m_C(b) * sum_l mean(delta_l(b) ** 2).
    """
    b = camera_clean.shape[0]
    per_sample = torch.zeros(b, device=camera_clean.device)
    for delta in deltas:
        if delta.shape[0] % b:
            raise ValueError(f"residual batch {delta.shape[0]} is not a multiple of {b} samples")
        per_sample = per_sample + delta.reshape(b, -1).pow(2).mean(dim=1)
    return weight * (camera_clean.to(per_sample.dtype) * per_sample).mean()
