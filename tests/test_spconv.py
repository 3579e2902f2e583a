"""BFR-L's sparse route on real spconv ``SparseConvTensor``s, in a host shaped like Focals Conv-F's
``VoxelBackBone8xFocal``: stages ``backbone_3d.conv3`` / ``conv4`` return a tuple whose first element is the sparse
tensor, ``(x, batch_dict)`` as in the authors' dvlab-research/FocalsConv or ``(x, batch_dict, loss)`` as in OpenPCDet
(tests/real_hosts/test_openpcdet_focalsconv.py runs OpenPCDet's own).
The recipe is the paper's ``recipe("focalsconv", "l")``; the CPU backward needs ``bfr.sparse.spconv_cpu_backward``."""
from __future__ import annotations

import subprocess
import sys

import pytest
import torch
from torch import nn

spconv = pytest.importorskip("spconv.pytorch", reason="spconv is in the test extra ([dev]) of the lock")

import bfr  # noqa: E402
from bfr.sparse import spconv_cpu_backward  # noqa: E402

SHAPE = [20, 20, 12]


class Stage(nn.Module):
    """A submanifold conv-BN-ReLU block returning a tuple of ``length``."""

    def __init__(self, cin: int, cout: int, key: str, length: int) -> None:
        super().__init__()
        conv = spconv.SubMConv3d(cin, cout, 3, padding=1, bias=False, indice_key=key)
        self.block = spconv.SparseSequential(conv, nn.BatchNorm1d(cout), nn.ReLU())
        self.length = length

    def forward(self, x, batch_dict):
        y = self.block(x)
        return (y, batch_dict) if self.length == 2 else (y, batch_dict, y.features.new_zeros(()))


class Backbone3D(nn.Module):
    def __init__(self, length: int) -> None:
        super().__init__()
        self.conv1 = Stage(4, 64, "subm1", length)
        self.conv3 = Stage(64, 64, "subm3", length)
        # submanifold: its output sites are its input sites. A strided SparseConv3d orders its output sites by a
        # hash table, which on a CPU can differ between two runs on one input (a host that differs from itself).
        self.conv4 = Stage(64, 64, "subm4", length)

    def forward(self, x):
        batch_dict = {}
        x = self.conv1(x, batch_dict)[0]
        x = self.conv3(x, batch_dict)[0]
        return self.conv4(x, batch_dict)[0]


class SpconvHost(nn.Module):
    def __init__(self, length: int) -> None:
        super().__init__()
        self.backbone_3d = Backbone3D(length)
        self.head = nn.Linear(64, 2)

    def forward(self, batch):
        x = spconv.SparseConvTensor(batch["features"], batch["indices"], SHAPE, batch["batch_size"])
        out = self.backbone_3d(x)
        return {"scores": self.head(out.features), "indices": out.indices}


def voxel_batch(seed: int = 0, n: int = 400) -> dict:
    g = torch.Generator().manual_seed(seed)
    batch = torch.randint(0, 2, (n, 1), generator=g)  # drawn first, then the cells
    cells = torch.stack([torch.randint(0, s, (n,), generator=g) for s in SHAPE], 1)
    coords = torch.unique(torch.cat([batch, cells], 1), dim=0)
    return {"features": torch.randn(len(coords), 4, generator=g), "indices": coords.int(), "batch_size": 2}


def trained_host(length: int) -> SpconvHost:
    torch.manual_seed(0)
    host = SpconvHost(length).train()
    with torch.no_grad():  # BatchNorm running statistics a trained host has
        for s in range(3):
            host(voxel_batch(10 + s))
    return host.eval()


@pytest.mark.parametrize("length", [2, 3])
def test_bfr_l_on_real_spconv_tensors(length):
    spconv_cpu_backward()
    host = trained_host(length)
    batch = voxel_batch()
    with torch.no_grad():
        ref = host(batch)
    # spconv's CPU sparse convolutions are not bitwise repeatable run to run (~1e-3 on these scores, which the
    # identity check reports as NondeterministicHostError), so the identity is checked up to that, well under
    # what a repair that is not an identity changes (the moved repair below moves the scores by ~1e-1).
    repaired = bfr.attach(host, bfr.recipe("focalsconv", "l"))
    with torch.no_grad():
        start = repaired(batch)
    assert torch.equal(start["indices"], ref["indices"])
    assert (start["scores"] - ref["scores"]).abs().max() < 1e-2
    assert [b.config.boundary for b in repaired.branches] == ["backbone_3d.conv3[0]", "backbone_3d.conv4[0]"]
    # a repair that moved still keeps every index: only features change
    with torch.no_grad():
        for p in repaired.trainable_parameters():
            p.add_(0.05 * torch.randn_like(p))
    out = repaired(batch)
    assert torch.equal(out["indices"], ref["indices"]) and not torch.equal(out["scores"], ref["scores"])
    # one training step reaches the repair and nothing of the host
    before = {k: v.clone() for k, v in host.state_dict().items()}
    repaired.train()
    opt = torch.optim.AdamW(repaired.trainable_parameters(), lr=1e-3)
    loss = repaired(batch)["scores"].pow(2).mean()
    loss.backward()
    grads = [p.grad for p in repaired.trainable_parameters()]
    assert all(g is not None for g in grads) and any(g.abs().sum() > 0 for g in grads)
    opt.step()
    assert all(p.grad is None for p in host.parameters())
    assert all(torch.equal(before[k], v) for k, v in host.state_dict().items())


def test_the_cpu_backward_needs_the_stream_workaround():
    """Without ``spconv_cpu_backward`` spconv's backward asks torch for a CUDA stream and fails on a
    CPU-only torch (traveller59/spconv#366); with it the gradient matches a finite difference."""
    if torch.cuda.is_available():
        pytest.skip("torch has CUDA here: spconv's backward finds its stream and the workaround does nothing")
    script = (
        "import torch, spconv.pytorch as spconv\n"
        "idx = torch.tensor([[0, 1, 1, 1], [0, 1, 2, 1], [0, 2, 2, 2]], dtype=torch.int32)\n"
        "x = spconv.SparseConvTensor(torch.ones(3, 2, requires_grad=True), idx, [4, 4, 4], 1)\n"
        "spconv.SubMConv3d(2, 2, 3, bias=False, indice_key='k')(x).features.sum().backward()\n")
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert done.returncode != 0 and "CUDA" in done.stderr
    assert spconv_cpu_backward() in (True, False)  # patched here or by an earlier test of this process
    assert spconv_cpu_backward() is False  # idempotent
    torch.manual_seed(0)
    conv = spconv.SubMConv3d(2, 3, 3, bias=False, indice_key="k").double()
    idx = torch.tensor([[0, 1, 1, 1], [0, 1, 2, 1], [0, 2, 2, 2]], dtype=torch.int32)
    feats = torch.randn(3, 2, dtype=torch.double, requires_grad=True)
    f = lambda v: conv(spconv.SparseConvTensor(v, idx, [4, 4, 4], 1)).features.pow(2).sum()  # noqa: E731
    f(feats).backward()
    eps, numeric = 1e-6, torch.zeros_like(feats)
    for i in range(3):
        for j in range(2):
            d = torch.zeros_like(feats)
            d[i, j] = eps
            numeric[i, j] = (f(feats.detach() + d) - f(feats.detach() - d)) / (2 * eps)
    assert torch.allclose(feats.grad, numeric, atol=1e-6)
