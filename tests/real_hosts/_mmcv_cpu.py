"""Pure-torch CPU versions of the mmcv 2.1.0 kernels that MVX-Net's modules call and mmcv does not build for a
CPU: ``dynamic_point_to_voxel_forward`` / ``_backward`` (``DynamicScatter``, used by ``DynamicVFE``'s
``vfe_scatter`` and ``cluster_scatter``), for which mmcv 2.1.0 registers CUDA and MLU implementations only
(``mmcv/ops/csrc/pytorch/cuda/cudabind.cpp``; no ``cpu/scatter_points.cpp``).

They follow the CUDA launcher ``DynamicPointToVoxelForwardCUDAKernelLauncher`` /
``...BackwardCUDAKernelLauncher`` (``mmcv/ops/csrc/pytorch/cuda/scatter_points_cuda.cu``): points with a
negative coordinate are dropped, voxels come out in ``torch.unique`` order, ``max`` sends each gradient to the
lowest-index point holding the maximum. Only the kernel is supplied: mmcv's ``DynamicScatter`` module and its
autograd function, and every mmdet3d module, stay the packages' own.
"""
from __future__ import annotations

import contextlib
from typing import Any, Iterator

import torch

#: The mmcv / mmdet3d modules whose ``ext_module`` binds the scatter kernels.
SCATTER_MODULES = ("mmcv.ops.scatter_points", "mmdet3d.models.data_preprocessors.voxelize")


def dynamic_point_to_voxel_forward(feats: torch.Tensor, coors: torch.Tensor, reduce_type: str) -> list[torch.Tensor]:
    """``(voxel_feats, voxel_coors, point2voxel_map, voxel_points_count)`` of points ``feats`` (N, C) at
    integer voxel coordinates ``coors`` (N, D), reduced by ``reduce_type`` (``max``, ``sum`` or ``mean``)."""
    if feats.shape[0] == 0:
        empty = coors.new_empty((0,), dtype=torch.int32)
        return [feats.clone(), coors.clone(), empty, empty.clone()]
    clean = coors.masked_fill((coors < 0).any(-1, keepdim=True), -1)
    out_coors, coors_map, count = torch.unique(clean, sorted=True, return_inverse=True, return_counts=True, dim=0)
    if out_coors[0, 0] < 0:  # the (-1, ..., -1) row of the dropped points
        out_coors, count, coors_map = out_coors[1:], count[1:], coors_map - 1
    valid = coors_map >= 0
    index = coors_map[valid].long()
    src = feats[valid]
    if reduce_type == "max":
        reduced = feats.new_full((out_coors.shape[0], feats.shape[1]), float("-inf"))
        reduced = reduced.scatter_reduce(0, index[:, None].expand_as(src), src, "amax", include_self=True)
    elif reduce_type in ("sum", "mean"):
        reduced = feats.new_zeros((out_coors.shape[0], feats.shape[1])).index_add_(0, index, src)
        if reduce_type == "mean":
            reduced = reduced / count[:, None].to(reduced.dtype)
    else:
        raise ValueError(f"reduce_type {reduce_type!r}: expected 'max', 'sum' or 'mean'")
    return [reduced, out_coors, coors_map.int(), count.int()]


def dynamic_point_to_voxel_backward(grad_feats: torch.Tensor, grad_reduced: torch.Tensor, feats: torch.Tensor,
                                    reduced: torch.Tensor, coors_map: torch.Tensor, count: torch.Tensor,
                                    reduce_type: str) -> None:
    """Write the gradient of the points into ``grad_feats`` (in place, as the kernel does)."""
    grad_feats.zero_()
    if feats.shape[0] == 0 or reduced.shape[0] == 0:
        return
    valid = coors_map >= 0
    target = coors_map.long().clamp(min=0)
    if reduce_type in ("sum", "mean"):
        grad = grad_reduced[target]
        if reduce_type == "mean":
            grad = grad / count.long()[target, None].to(grad.dtype)
        grad_feats[valid] = grad[valid]
        return
    n = feats.shape[0]
    rows = torch.arange(n, device=feats.device)[:, None].expand_as(feats)
    hits = (feats == reduced[target]) & valid[:, None]
    first = torch.full_like(reduced, n, dtype=torch.long).scatter_reduce(
        0, target[:, None].expand_as(feats), torch.where(hits, rows, n), "amin", include_self=True)
    voxel, channel = torch.nonzero(first < n, as_tuple=True)
    grad_feats[first[voxel, channel], channel] = grad_reduced[voxel, channel]


class _Kernels:
    """An ``ext_module`` that answers the scatter kernels itself and everything else from the compiled one."""

    def __init__(self, compiled: Any) -> None:
        self._compiled = compiled

    dynamic_point_to_voxel_forward = staticmethod(dynamic_point_to_voxel_forward)
    dynamic_point_to_voxel_backward = staticmethod(dynamic_point_to_voxel_backward)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._compiled, name)


@contextlib.contextmanager
def scatter_on_cpu() -> Iterator[None]:
    """Bind the pure-torch scatter kernels into mmcv's and mmdet3d's ``ext_module`` while the block runs."""
    import importlib

    modules = [importlib.import_module(name) for name in SCATTER_MODULES]
    before = [m.ext_module for m in modules]
    for m in modules:
        m.ext_module = _Kernels(m.ext_module)
    try:
        yield
    finally:
        for m, ext in zip(modules, before):
            m.ext_module = ext
