"""A minimal sparse-tensor container (the project's stand-in for spconv's ``SparseConvTensor``), and the
one compatibility step real spconv needs to train on a CPU-only torch.

Repairs and hosts only rely on the duck-typed interface shared with spconv: ``.features``,
``.indices`` and ``.replace_feature(new_features)``, which keeps the support (indices, shape)
exactly and swaps the features.
"""
from __future__ import annotations

import dataclasses
import sys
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
        """Scatter to a dense (B, C, *spatial_shape) tensor (zeros at inactive sites), channels last in
        memory (``torch.channels_last`` for a 2D grid): the features are scattered as rows of C, and CPU
        convolutions (oneDNN) run faster on that layout than on a copy to (B, C, H, W) order."""
        b, c = self.batch_size, self.features.shape[1]
        out = self.features.new_zeros((b, *self.spatial_shape, c))
        idx = self.indices.long()
        out[tuple(idx.unbind(1))] = self.features
        return out.movedim(-1, 1)


def _no_stream() -> int:
    """The null CUDA stream handle spconv's CPU kernels ignore."""
    return 0


def spconv_cpu_backward() -> bool:
    """Let spconv 2.x run its backward pass on a torch without CUDA (returns True when it changed anything).

    spconv's autograd functions ask ``torch.cuda.current_stream()`` for a stream handle before dispatching,
    also for CPU tensors (``spconv/pytorch/ops.py`` ``indice_conv_backward``, ``hash.py``, through
    ``cppcore.get_current_stream``), which raises "Torch not compiled with CUDA enabled" on a CPU-only
    torch (traveller59/spconv#366); the forward pass does not ask. This points every spconv module's
    ``get_current_stream`` at the null stream, which the CPU kernels ignore. It does nothing when CUDA is
    available, and is idempotent. Call it once before training through spconv layers on a CPU.
    """
    if torch.cuda.is_available():
        return False
    import spconv.pytorch  # noqa: F401 - loads cppcore, ops and hash, the modules that bind the name
    from spconv.pytorch import cppcore

    original = cppcore.get_current_stream
    if original is _no_stream:
        return False
    for name, module in list(sys.modules.items()):
        if (name == "spconv" or name.startswith("spconv.")) and getattr(module, "get_current_stream", None) is original:
            module.get_current_stream = _no_stream
    return True
