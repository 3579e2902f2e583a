"""Auxiliary repair losses of paper §3.4; each returns a named scalar the trainer logs.

None of them is computed at inference: the trainer calls them only in training mode.
"""
from __future__ import annotations

import torch

from bfr.config import LidarRepairConfig

# --- BFR-C ------------------------------------------------------------------------------------


def camera_residual_loss(
    deltas: list[torch.Tensor], camera_clean: torch.Tensor, weight: float,
    energies: list[torch.Tensor] | None = None,
) -> torch.Tensor:
    """lambda_C * m_C * sum_l ||delta_l||^2 / |delta_l| (eq. 8), averaged over the batch.

    Args:
        deltas: per level (B * V, C_l, H_l, W_l), the residuals ``CameraRepair.deltas`` (V views per sample).
        camera_clean: (B,) bool, m_C: True where the sample's camera input is clean.
        weight: lambda_C.
        energies: per level (B * V,), the host features' mean(C_l^2) (``CameraRepair.energies``), for
            ``residual_norm="relative"``: each view's term is divided by its level's energy. None: eq. 8.
    Returns:
        A scalar: the batch mean over samples of m_C(b) * sum_l mean(delta_l(b) ** 2) (each view's
        mean divided by its energy when ``energies`` is given).
    """
    b = camera_clean.shape[0]
    per_sample = torch.zeros(b, device=camera_clean.device)
    for l, delta in enumerate(deltas):
        if delta.shape[0] % b:
            raise ValueError(f"residual batch {delta.shape[0]} is not a multiple of {b} samples")
        per_view = delta.flatten(1).pow(2).mean(dim=1)  # (B * V,)
        if energies is not None:
            per_view = per_view / energies[l].clamp_min(torch.finfo(per_view.dtype).tiny)
        per_sample = per_sample + per_view.reshape(b, -1).mean(dim=1)
    return weight * (camera_clean.to(per_sample.dtype) * per_sample).mean()


# --- BFR-L ------------------------------------------------------------------------------------
# Paper §3.4. The terms read ``LidarRepair.aux`` (filled in training mode only): ``weights`` w
# (E+1, N, *S), ``candidates`` B_e (E, N, C, *S), ``anchor`` B_0 (N, C, *S), ``mix`` with
# B' - B_0 = gamma * mix, ``occupancy`` (dense) and ``batch`` (sparse). Dense tensors have N = B
# samples and S = (H, W); sparse ones N sites and S = ().

#: Weight of the prior-KL term inside the load-balancing loss (paper §3.4).
PRIOR_KL_WEIGHT = 0.05


def lidar_candidate_teacher(candidates: torch.Tensor, anchor: torch.Tensor, occupancy: torch.Tensor) -> torch.Tensor:
    """Candidate teacher: sum_e 0.5 [SmoothL1(B_e, sg(B_0)) + 0.5 (1 - cos(B_e, sg(B_0)))] on occupied cells.

    Args:
        candidates: (E, B, C, H, W) aligned candidates; anchor: (B, C, H, W); occupancy: (B, 1, H, W) bool.
    Returns:
        A scalar; SmoothL1 (beta 1) averages over channels and occupied cells, the cosine (over
        channels) over occupied cells; 0 when no cell is occupied.
    """
    target = anchor.detach()
    occ = occupancy[:, 0]  # (B, H, W)
    if not bool(occ.any()):
        return candidates.sum() * 0.0
    cand = candidates.movedim(2, -1)[:, occ]  # (E, M, C)
    tgt = target.movedim(1, -1)[occ].expand_as(cand)
    smooth = torch.nn.functional.smooth_l1_loss(cand, tgt, reduction="none").mean(dim=(1, 2))
    cosine = torch.nn.functional.cosine_similarity(cand, tgt, dim=-1).mean(dim=1)
    return (0.5 * (smooth + 0.5 * (1.0 - cosine))).sum()


def lidar_load_balance(weights: torch.Tensor, prior: torch.Tensor,
                       prior_kl_weight: float = PRIOR_KL_WEIGHT) -> torch.Tensor:
    """Load balancing over the routing weights plus a prior-KL term.

    With p = w averaged over sites (E+1,) and q = the candidates' share p_{1:E} / sum p_{1:E}:
    ``E * sum_e q_e^2 - 1`` (0 when the candidates share equally; the soft-routing balance loss of
    Switch Transformers, Fedus et al. 2022) ``+ prior_kl_weight * KL(p || prior)``, where ``prior``
    is the routing at initialization (softmax of the initial logits), which keeps the anchor's share.

    Args:
        weights: (E+1, N, *S) routing weights, anchor first; prior: (E+1,).
    """
    p = weights.flatten(1).mean(1)
    kl = torch.special.xlogy(p, p).sum() - (p * prior.log()).sum()
    e = p.shape[0] - 1
    if e < 2:
        return prior_kl_weight * kl
    q = p[1:] / p[1:].sum().clamp_min(torch.finfo(p.dtype).tiny)
    return e * q.square().sum() - 1.0 + prior_kl_weight * kl


def lidar_layerscale(gamma: torch.Tensor) -> torch.Tensor:
    """LayerScale regularization of gamma_L: mean(gamma^2) over channels."""
    return gamma.square().mean()


def lidar_clean_residual(mix: torch.Tensor, gamma: torch.Tensor, lidar_clean: torch.Tensor,
                         batch: torch.Tensor | None = None) -> torch.Tensor:
    """Clean-LiDAR residual: batch mean of m_L(b) * mean(delta(b)^2), delta = B' - B_0 = gamma * mix.

    Args:
        mix: (B, C, H, W) dense or (N, C) sparse; gamma: (C,); lidar_clean: (B,) bool, m_L.
        batch: (N,) sample index of each sparse site (None for dense maps).
    """
    shape = (1, -1) + (1,) * (mix.dim() - 2)
    sq = (gamma.view(shape) * mix).square()
    b = lidar_clean.shape[0]
    mask = lidar_clean.to(sq.dtype)
    if batch is None:
        per_sample = sq.reshape(b, -1).mean(1)
    else:
        site = sq.mean(1)
        total = site.new_zeros(b).index_add(0, batch, site)
        count = torch.bincount(batch, minlength=b).to(sq.dtype).clamp_min(1.0)
        per_sample = total / count
    return (mask * per_sample).mean()


def lidar_losses(module: torch.nn.Module, cfg: LidarRepairConfig, lidar_clean: torch.Tensor) -> dict[str, torch.Tensor]:
    """The weighted BFR-L auxiliary terms of one :class:`~bfr.repair.lidar.LidarRepair` after a forward.

    Returns ``{"lidar_teacher", "lidar_balance", "lidar_layerscale", "lidar_residual"}`` (each already
    multiplied by its ``cfg`` weight; the teacher only for ``kind="dense"``; terms of weight 0 are
    omitted), and ``{}`` in eval mode, where nothing is computed.
    """
    aux = module.aux
    if not module.training or not aux:
        return {}
    gamma = module.router.gamma
    terms = {
        "lidar_balance": (cfg.balance_weight, lambda: lidar_load_balance(aux["weights"], module.router.prior)),
        "lidar_layerscale": (cfg.layerscale_weight, lambda: lidar_layerscale(gamma)),
        "lidar_residual": (cfg.residual_weight,
                           lambda: lidar_clean_residual(aux["mix"], gamma, lidar_clean.to(gamma.device), aux["batch"])),
    }
    if cfg.kind == "dense" and aux["candidates"].shape[0]:
        terms["lidar_teacher"] = (cfg.teacher_weight,
                                  lambda: lidar_candidate_teacher(aux["candidates"], aux["anchor"], aux["occupancy"]))
    return {name: weight * fn() for name, (weight, fn) in terms.items() if weight}
