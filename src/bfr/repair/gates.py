"""BFR-L innovation routing (paper §3.3, eqs. 6-7) and its gate kernels (Table 4).

At every site u of a LiDAR boundary the frozen anchor B_0 and E aligned candidates B_1..B_E are
each projected to z_e = W_e B_e + b_e (d dims) and scored against a learned centre alpha_e:

    a_e = beta_e + k(||z_e - alpha_e||_2),        w = softmax_e(a),
    B'  = B_0 + gamma_L * sum_e w_e (B_e - B_0),

with the anchor's innovation zero by definition, so only e >= 1 enters the sum while w_0 still
takes its share of the softmax. gamma_L is per channel and starts at exactly zero, which makes
the repair an exact identity at initialization (see :func:`zero_scale_writeback`).

Tensors use "channels at dim 1": a dense BEV map is (B, C, H, W), the features of N sparse
sites are (N, C); the router is written once for both as (N, C, *S).
"""
from __future__ import annotations

import math
from typing import Callable, NamedTuple, Sequence

import torch
from torch import nn

__all__ = [
    "GATE_KERNELS",
    "InnovationRouter",
    "constant_kernel",
    "gaussian_kernel",
    "laplace_kernel",
    "normalized_entropy",
    "polynomial_tail",
    "zero_scale_writeback",
]


def polynomial_tail(d: torch.Tensor) -> torch.Tensor:
    """Polynomial-tail score term -log(1 + d) (paper eq. 6; the default gate)."""
    return -torch.log1p(d)


def laplace_kernel(d: torch.Tensor) -> torch.Tensor:
    """Laplace (exponential) kernel, score term -d, i.e. weight ∝ e^{beta - d} (Table 4)."""
    return -d


def gaussian_kernel(d: torch.Tensor) -> torch.Tensor:
    """Gaussian-distance softmax, score term -d^2, i.e. weight ∝ e^{beta - d^2} (Table 4)."""
    return -d.square()


def constant_kernel(d: torch.Tensor) -> torch.Tensor:
    """Constant mixture: no distance term, weight ∝ e^{beta} (Table 4)."""
    return torch.zeros_like(d)


#: Gate kernels selectable by ``LidarRepairConfig.gate``: the score is ``beta + kernel(d)``.
GATE_KERNELS: dict[str, Callable[[torch.Tensor], torch.Tensor]] = {
    "polynomial": polynomial_tail,
    "laplace": laplace_kernel,
    "gaussian": gaussian_kernel,
    "constant": constant_kernel,
}


class _ZeroScaleWriteBack(torch.autograd.Function):
    """out = anchor + gamma * mix, but exactly ``anchor`` wherever gamma == 0.

    IEEE addition turns -0.0 + 0.0 into +0.0 and 0 * inf into NaN, so the plain expression is not
    bitwise the anchor at gamma = 0. The backward pass is that of the plain expression, so gamma
    still receives its gradient sum(g * mix) at initialization.
    """

    @staticmethod
    def forward(ctx, anchor, gamma, mix):  # noqa: D102 (autograd signature)
        ctx.save_for_backward(gamma, mix)
        if not bool(gamma.any()):  # the state at initialization: skip the arithmetic
            return anchor.clone()
        return torch.where(gamma == 0, anchor, anchor + gamma * mix)

    @staticmethod
    def backward(ctx, grad):  # noqa: D102
        gamma, mix = ctx.saved_tensors
        return grad, (grad * mix).sum_to_size(gamma.shape), grad * gamma


def zero_scale_writeback(anchor: torch.Tensor, gamma: torch.Tensor, mix: torch.Tensor) -> torch.Tensor:
    """anchor + gamma * mix, bitwise ``anchor`` at gamma == 0; gamma broadcasts against ``anchor``."""
    return _ZeroScaleWriteBack.apply(anchor, gamma, mix)


def normalized_entropy(w: torch.Tensor, dim: int = 0) -> torch.Tensor:
    """Shannon entropy of the distributions ``w`` along ``dim`` divided by log(K), in [0, 1].

    K is the number of sources along ``dim``; with a single source the entropy is 0. Zero weights
    (masked sources) contribute 0 (x log x -> 0).
    """
    k = w.shape[dim]
    if k < 2:
        return torch.zeros_like(w.select(dim, 0))
    h = -torch.special.xlogy(w, w).sum(dim)
    # Rounding can push a uniform distribution a few ulp past log(K).
    return (h / math.log(k)).clamp(0.0, 1.0)


class Routing(NamedTuple):
    """What :class:`InnovationRouter` returns (a tuple, also addressable by field)."""

    out: torch.Tensor  #: B' (N, C, *S), bitwise the anchor while gamma == 0
    weights: torch.Tensor  #: w (E+1, N, *S), softmax over sources, anchor first
    mix: torch.Tensor  #: sum_{e>=1} w_e (B_e - B_0), (N, C, *S), so that B' - B_0 = gamma * mix
    rho: torch.Tensor  #: (N, 2, *S) = [normalized entropy of w, w_0]


class InnovationRouter(nn.Module):
    """Anchor-relative innovation routing with a learned-centre gate (paper eqs. 6-7).

    Args:
        channels: C, channels of the anchor and of every aligned candidate.
        num_candidates: E, number of aligned candidates (the anchor is source 0 on top of these).
        hidden: d, width of the per-source projections z_e (16 in the Focals sparse instance).
        gate: key of :data:`GATE_KERNELS`.
        anchor_logit: initial beta_0 (paper §4.1: 2); candidate logits start at 0.

    Parameters: ``proj_weight`` (E+1, d, C) and ``proj_bias`` (E+1, d) (one linear projection per
    source, nn.Linear's default init), ``alpha`` (E+1, d) centres (zeros), ``beta`` (E+1,) logits,
    ``gamma`` (C,) write-back scale (zeros). Buffer ``prior`` (E+1,) = softmax of the initial logits,
    the reference of the load-balancing prior-KL term.
    """

    def __init__(self, channels: int, num_candidates: int, hidden: int = 16, gate: str = "polynomial",
                 anchor_logit: float = 2.0) -> None:
        super().__init__()
        if gate not in GATE_KERNELS:
            raise ValueError(f"gate: unknown gate kernel {gate!r}; choose one of {sorted(GATE_KERNELS)}")
        if channels < 1 or hidden < 1 or num_candidates < 0:
            raise ValueError(f"InnovationRouter: need channels >= 1, hidden >= 1, num_candidates >= 0 "
                             f"(got {channels}, {hidden}, {num_candidates})")
        sources = num_candidates + 1
        self.channels, self.hidden, self.gate = channels, hidden, gate
        self.kernel = GATE_KERNELS[gate]
        bound = 1.0 / math.sqrt(channels)  # nn.Linear's default init: U(-1/sqrt(fan_in), 1/sqrt(fan_in))
        self.proj_weight = nn.Parameter(torch.empty(sources, hidden, channels).uniform_(-bound, bound))
        self.proj_bias = nn.Parameter(torch.empty(sources, hidden).uniform_(-bound, bound))
        self.alpha = nn.Parameter(torch.zeros(sources, hidden))
        logits = torch.zeros(sources)
        logits[0] = anchor_logit
        self.beta = nn.Parameter(logits.clone())
        self.gamma = nn.Parameter(torch.zeros(channels))
        self.register_buffer("prior", torch.softmax(logits, 0))

    @property
    def num_sources(self) -> int:
        return self.beta.shape[0]

    def score(self, e: int, x: torch.Tensor) -> torch.Tensor:
        """Gate score of source e, a_e = beta_e + k(||W_e x + b_e - alpha_e||_2): (N, C, *S) -> (N, *S)."""
        flat = x.reshape(x.shape[0], x.shape[1], math.prod(x.shape[2:]))  # (N, C, M), a view if contiguous
        z = torch.matmul(self.proj_weight[e], flat) + (self.proj_bias[e] - self.alpha[e]).unsqueeze(1)
        dist = torch.linalg.vector_norm(z, dim=1).view(x.shape[:1] + x.shape[2:])
        return self.beta[e] + self.kernel(dist)

    def forward(self, anchor: torch.Tensor, candidates: Sequence[torch.Tensor],
                valid: torch.Tensor | None = None) -> Routing:
        """Route the candidates' innovations into the anchor.

        Args:
            anchor: B_0, (N, C, *S).
            candidates: B_1..B_E, each (N, C, *S), aligned to the anchor's sites and channels.
            valid: optional (E, N, *S) bool; a candidate without evidence at a site gets weight 0 there.

        Returns:
            :class:`Routing` ``(out, weights, mix, rho)``.
        """
        if len(candidates) != self.num_sources - 1 or any(c.shape != anchor.shape for c in candidates):
            raise ValueError(f"InnovationRouter: candidates {[tuple(c.shape) for c in candidates]} do not match "
                             f"{self.num_sources - 1} x anchor {tuple(anchor.shape)}")
        if anchor.shape[1] != self.channels:
            raise ValueError(f"InnovationRouter: anchor has {anchor.shape[1]} channels, router built "
                             f"for {self.channels}")
        a = torch.stack([self.score(e, x) for e, x in enumerate([anchor, *candidates])])
        if valid is not None:
            a = torch.cat([a[:1], a[1:].masked_fill(~valid, float("-inf"))])
        w = torch.softmax(a, dim=0)
        mix = torch.zeros_like(anchor) if len(candidates) == 0 else None
        for e, c in enumerate(candidates, start=1):  # E <= 3 whole-tensor steps, no (E, ...) temporaries
            term = w[e].unsqueeze(1) * (c - anchor)  # (addcmul broadcasts w slowly on CPU)
            mix = term if mix is None else mix + term
        gamma = self.gamma.view(1, -1, *(1,) * (anchor.dim() - 2))
        out = zero_scale_writeback(anchor, gamma, mix)
        rho = torch.stack([normalized_entropy(w, 0), w[0]], dim=1)
        return Routing(out, w, mix, rho)
