"""A minimal sparse-tensor container (the project's stand-in for spconv's ``SparseConvTensor``).

Repairs and hosts only rely on the duck-typed interface shared with spconv: ``.features``,
``.indices`` and ``.replace_feature(new_features)``, which keeps the support (indices, shape)
exactly and swaps the features.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import torch


def is_sparse(x: Any) -> bool:
    """True for sparse containers: this module's :class:`SparseTensor` or spconv's
    ``SparseConvTensor`` (duck-typed on ``.features``, ``.indices`` and ``.replace_feature``)."""
    return hasattr(x, "features") and hasattr(x, "indices") and callable(getattr(x, "replace_feature", None))


@dataclasses.dataclass
class SparseTensor:
    """Active sites of a sparse grid.

    Attributes:
        features: (N, C) float features of the N active sites.
        indices: (N, 1 + D) int32, ``[batch, *coords]`` with coords in the order of ``spatial_shape``.
        spatial_shape: the grid size per spatial dimension, e.g. (H, W) for a BEV pillar grid.
        batch_size: number of samples the sites belong to.
    """

    features: torch.Tensor
    indices: torch.Tensor
    spatial_shape: tuple[int, ...]
    batch_size: int

    def replace_feature(self, features: torch.Tensor) -> "SparseTensor":
        """The same support with new (N, C') features (spconv's ``replace_feature``)."""
        if features.shape[0] != self.features.shape[0]:
            raise ValueError(
                f"replace_feature: {features.shape[0]} feature rows for {self.features.shape[0]} sites"
            )
        return dataclasses.replace(self, features=features)

    def dense(self) -> torch.Tensor:
        """Scatter to a dense (B, C, *spatial_shape) tensor (zeros at inactive sites)."""
        b, c = self.batch_size, self.features.shape[1]
        out = self.features.new_zeros((b, *self.spatial_shape, c))
        idx = self.indices.long()
        out[tuple(idx.unbind(1))] = self.features
        return out.movedim(-1, 1).contiguous()
