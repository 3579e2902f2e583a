"""BFR-L: LiDAR boundary repair (paper §3.3, eqs. 5-7), dense BEV and sparse routes.

``build_lidar_repair(cfg)`` returns a :class:`LidarRepair` for one boundary. Its forward takes the
frozen anchor B_0 at that boundary and, for the dense point / range routes, the raw points, builds
the aligned candidates, routes their innovations with :class:`~bfr.repair.gates.InnovationRouter`
and writes them back through the zero-initialized gamma_L, so a fresh module is an exact identity.

- ``kind="dense"``: anchor (B, C, H, W), candidates ``adapter``, ``point``, ``range``. The point and
  range routes only vote at BEV cells that hold at least one point (elsewhere their weight is 0),
  so an empty or tiny cloud degrades them to nothing and the output to the anchor's own routing.
- ``kind="sparse"``: anchor with ``.features`` (N, C), ``.indices`` (N, 1 + D) and
  ``.replace_feature`` (``bfr.sparse.SparseTensor`` or spconv's ``SparseConvTensor``), candidates
  ``neighbour`` and ``mlp``; the support and the indices object are returned untouched.

After every forward ``module.rho`` holds [normalized entropy, w_0] per site ((B, 2, H, W) dense,
(N, 2) sparse). In training mode ``module.aux`` also holds what :func:`bfr.repair.losses.lidar_losses`
needs; in eval mode it is empty.
"""
from __future__ import annotations

import logging
from typing import Any, Sequence

import torch
from torch import nn

from bfr.config import LidarRepairConfig
from bfr.repair.candidates import (
    AdapterCandidate,
    FeatureMLPCandidate,
    NeighbourCandidate,
    PointCandidate,
    RangeCandidate,
    bev_occupancy,
    stack_points,
)
from bfr.repair.gates import InnovationRouter
from bfr.sparse import is_sparse

__all__ = ["LidarRepair", "build_lidar_repair"]

log = logging.getLogger(__name__)

#: Default candidate width: dense routes use 64, sparse candidates the anchor's channels.
DENSE_HIDDEN = 64


class LidarRepair(nn.Module):
    """BFR-L at one boundary: candidates -> alignment -> innovation routing -> zero-scale write-back.

    Attributes:
        cfg: the :class:`~bfr.config.LidarRepairConfig` it was built from.
        candidates: ``nn.ModuleDict`` of the builders, in ``cfg.candidates`` order (sources 1..E).
        router: the :class:`~bfr.repair.gates.InnovationRouter` (holds alpha, beta, gamma).
        rho: [normalized entropy, w_0] per site of the last forward.
        aux: training-mode tensors for the losses (empty in eval mode): ``weights`` (E+1, N, *S),
            ``candidates`` (E, N, C, *S), ``anchor`` (N, C, *S), ``mix`` (N, C, *S) with
            B' - B_0 = gamma * mix, ``valid`` (E, N, *S) bool or None, ``occupancy`` (dense:
            (B, 1, H, W) bool occupied cells), ``batch`` (sparse: (N,) sample of each site), ``batch_size``.
    """

    def __init__(self, cfg: LidarRepairConfig) -> None:
        super().__init__()
        if cfg.needs_grid and cfg.grid is None:
            raise ValueError(f"LidarRepairConfig.grid: the point and range routes {list(cfg.candidates)} need a "
                             "BEV grid, got None")
        self.cfg = cfg
        c = int(cfg.channels)
        if cfg.kind == "dense":
            hidden = cfg.candidate_hidden or DENSE_HIDDEN
            self.grid = cfg.grid
            builders = {
                "adapter": lambda: AdapterCandidate(c, hidden),
                "point": lambda: PointCandidate(c, hidden, self.grid),
                "range": lambda: RangeCandidate(c, hidden, self.grid, cfg.range_image),
            }
        else:
            hidden = cfg.candidate_hidden or c
            self.grid = None
            builders = {
                "neighbour": lambda: NeighbourCandidate(c, hidden, cfg.sparse_dims),
                "mlp": lambda: FeatureMLPCandidate(c, hidden),
            }
        self.candidates = nn.ModuleDict({name: builders[name]() for name in cfg.candidates})
        self.router = InnovationRouter(c, len(self.candidates), int(cfg.hidden), cfg.gate, float(cfg.anchor_logit))
        self.rho: torch.Tensor | None = None
        self.aux: dict[str, Any] = {}
        log.debug("BFR-L at %s: kind=%s candidates=%s gate=%s params=%d", cfg.boundary, cfg.kind,
                  list(cfg.candidates), cfg.gate, sum(p.numel() for p in self.parameters()))

    @property
    def gamma(self) -> nn.Parameter:
        """gamma_L (C,), the zero-initialized write-back scale."""
        return self.router.gamma

    @property
    def needs_points(self) -> bool:
        """Whether a forward needs the raw points (dense point / range routes)."""
        return any(getattr(m, "needs_points", False) for m in self.candidates.values())

    def forward(self, anchor: Any, points: Sequence[torch.Tensor] | None = None) -> Any:
        """Repair the anchor: dense (B, C, H, W) tensor or sparse container; returns the same type.

        Args:
            anchor: B_0 at the boundary.
            points: B raw clouds (N_b, 4 or 5) x, y, z, intensity[, time], or None (dense point /
                range routes need them; the sparse route ignores them).
        """
        if isinstance(anchor, torch.Tensor):
            if self.cfg.kind != "dense":
                raise TypeError(f"LidarRepair({self.cfg.boundary}): kind='sparse' got a dense tensor "
                                f"{tuple(anchor.shape)}")
            return self._forward_dense(anchor, points)
        if is_sparse(anchor):
            if self.cfg.kind != "sparse":
                raise TypeError(f"LidarRepair({self.cfg.boundary}): kind='dense' got a sparse anchor")
            return self._forward_sparse(anchor)
        raise TypeError(f"LidarRepair({self.cfg.boundary}): anchor must be a (B, C, H, W) tensor or expose "
                        f".features/.indices/.replace_feature, got {type(anchor).__name__}")

    def _route(self, anchor: torch.Tensor, candidates: list[torch.Tensor], valid: torch.Tensor | None,
               **aux: Any) -> torch.Tensor:
        """Route (N, C, *S) anchor and candidates; record rho and (training) aux.

        Where ``valid`` is False a candidate gets weight 0, so its (finite) value there cannot reach
        the output; the recorded candidates are zeroed there as well.
        """
        out, weights, mix, rho = self.router(anchor, candidates, valid)
        self.rho = rho
        if self.training:
            stacked = torch.stack(candidates) if candidates else anchor.new_zeros(0, *anchor.shape)
            if valid is not None:
                stacked = stacked * valid.unsqueeze(2)
            self.aux = dict(weights=weights, candidates=stacked, anchor=anchor.detach(), mix=mix, valid=valid, **aux)
        else:
            self.aux = {}
        return out

    def _forward_dense(self, anchor: torch.Tensor, points: Sequence[torch.Tensor] | None) -> torch.Tensor:
        if anchor.dim() != 4 or anchor.shape[1] != self.cfg.channels:
            raise ValueError(f"LidarRepair({self.cfg.boundary}): dense anchor must be (B, {self.cfg.channels}, H, W), "
                             f"got {tuple(anchor.shape)}")
        b = anchor.shape[0]
        occupancy = valid = None
        if points is not None and len(points) != b:
            raise ValueError(f"LidarRepair({self.cfg.boundary}): {len(points)} point clouds for a batch of {b}")
        if self.needs_points and points is None:
            raise ValueError(f"LidarRepair({self.cfg.boundary}): candidates {list(self.cfg.candidates)} read raw "
                             f"points, but forward got points=None (attached: set LidarRepairConfig.points)")
        pts, batch = stack_points(points or [], anchor.dtype, anchor.device)
        if points is not None and self.grid is not None:
            occupancy = bev_occupancy(pts, batch, self.grid.with_shape(anchor.shape[-2:]), b)
        feats = [m(anchor, pts, batch) for m in self.candidates.values()]
        if self.needs_points:
            valid = torch.stack([occupancy[:, 0] if m.needs_points else torch.ones_like(occupancy[:, 0])
                                 for m in self.candidates.values()])
        if occupancy is None and self.training:  # for the teacher: no points, so the anchor's active cells
            occupancy = (anchor != 0).any(1, keepdim=True)
        return self._route(anchor, feats, valid, occupancy=occupancy, batch=None, batch_size=b)

    def _forward_sparse(self, anchor: Any) -> Any:
        x, idx = anchor.features, anchor.indices
        if x.dim() != 2 or x.shape[1] != self.cfg.channels or idx.shape[0] != x.shape[0]:
            raise ValueError(f"LidarRepair({self.cfg.boundary}): sparse features must be (N, {self.cfg.channels}) "
                             f"with N index rows, got features {tuple(x.shape)}, indices {tuple(idx.shape)}")
        shape = getattr(anchor, "spatial_shape", None)
        feats = [m(x, idx, shape) for m in self.candidates.values()]
        batch_size = int(getattr(anchor, "batch_size", 0) or (int(idx[:, 0].max()) + 1 if len(idx) else 1))
        out = self._route(x, feats, None, occupancy=None, batch=idx[:, 0].long(), batch_size=batch_size)
        return anchor.replace_feature(out)


def build_lidar_repair(cfg: LidarRepairConfig) -> LidarRepair:
    """The BFR-L module for one boundary described by ``cfg`` (validated; exact identity at init)."""
    return LidarRepair(cfg)
