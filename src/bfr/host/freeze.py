"""Freezing a host and fingerprinting it.

A frozen host has every parameter at ``requires_grad=False`` and keeps its normalization layers
with running statistics (and its dropout) in eval mode whatever mode the wrapper is in, so neither
a gradient step nor a forward pass in training mode can change a host byte (paper §3.5).
"""
from __future__ import annotations

import hashlib

import torch
from torch import nn
from torch.nn.modules.batchnorm import _NormBase

_DROPOUT = (nn.Dropout, nn.Dropout1d, nn.Dropout2d, nn.Dropout3d, nn.AlphaDropout, nn.FeatureAlphaDropout)


def is_stateful_norm(m: nn.Module) -> bool:
    """BatchNorm / SyncBatchNorm / InstanceNorm that track running statistics."""
    return isinstance(m, _NormBase) and m.track_running_stats


def freeze(host: nn.Module) -> dict[str, bool]:
    """Set every host parameter to ``requires_grad=False``; returns the previous flags by name."""
    before = {n: p.requires_grad for n, p in host.named_parameters()}
    for p in host.parameters():
        p.requires_grad_(False)
    return before


def set_host_mode(host: nn.Module, training: bool) -> None:
    """``host.train(training)`` but with stateful norms and dropout always in eval mode."""
    host.train(training)
    for m in host.modules():
        if is_stateful_norm(m) or isinstance(m, _DROPOUT):
            m.eval()


def fingerprint(host: nn.Module) -> str:
    """SHA-256 over the host's parameter and buffer names, shapes, dtypes and values."""
    h = hashlib.sha256()
    for name, t in _host_tensors(host):
        h.update(f"{name}|{tuple(t.shape)}|{t.dtype}|".encode())
        h.update(t.detach().cpu().reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def tensor_signature(host: nn.Module) -> dict[str, list[int]]:
    """Name -> shape of every parameter and buffer (stored beside the fingerprint to explain a mismatch)."""
    return {name: list(t.shape) for name, t in _host_tensors(host)}


def _host_tensors(host: nn.Module):
    seen: set[str] = set()
    for name, t in list(host.named_parameters()) + list(host.named_buffers()):
        if name not in seen:
            seen.add(name)
            yield name, t
