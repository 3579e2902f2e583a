"""Checks shared by the real-host tests (mmdetection3d MVX-Net, OpenPCDet Focals Conv-F): one training step that
reaches the repair and nothing of the host, and a save / load round trip that reproduces the repaired outputs.

These tests need packages the project's own environment does not have: ``make test-real-hosts`` builds theirs
(``requirements/real-hosts.lock.txt``), ``make test-openpcdet`` runs against a checkout of OpenPCDet
(``docs/real-host-mvxnet.md``, ``docs/real-host-focalsconv.md``).
"""
from __future__ import annotations

from typing import Any, Callable

import pytest
import torch

import bfr
from bfr.attach import compare_outputs
from bfr.host.freeze import fingerprint


@pytest.fixture(scope="session")
def calibrate_norms():
    """``calibrate_norms(host, run)``: the running statistics a trained host has, for a randomly initialised one.
    Every BatchNorm's statistics are reset and set to the plain average of one ``run(host)`` in training mode
    (no grad), then the host goes back to eval mode. With the initial statistics (mean 0, variance 1) the
    activations of a deep random host shrink towards zero, and its outputs stop depending on its inputs at
    float precision; no trained host is like that."""
    from torch.nn.modules.batchnorm import _BatchNorm

    def calibrate(host: torch.nn.Module, run: Callable[[torch.nn.Module], Any]) -> None:
        norms = [m for m in host.modules() if isinstance(m, _BatchNorm) and m.track_running_stats]
        momenta = [m.momentum for m in norms]
        for m in norms:
            m.reset_running_stats()
            m.momentum = None
        host.train()
        with torch.no_grad():
            run(host)
        for m, momentum in zip(norms, momenta):
            m.momentum = momentum
        host.eval()

    return calibrate


def _host_bytes(host: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in host.state_dict().items()}


@pytest.fixture
def training_step():
    """``training_step(repaired, loss_of) -> float``: one AdamW step of the repair on ``loss_of(repaired)`` (a
    scalar), with the repairs in training mode. Checks that every repair parameter got a gradient and some of
    them a non-zero one, that no host parameter got one, and that the host's parameters and buffers (norm
    statistics included) are byte-identical afterwards; returns the loss."""

    def step(repaired: bfr.RepairedHost, loss_of: Callable[[bfr.RepairedHost], torch.Tensor]) -> float:
        host = repaired.host
        before, print_before = _host_bytes(host), fingerprint(host)
        repaired.train()
        opt = torch.optim.AdamW([{"params": list(b.module.parameters()), "lr": b.lr} for b in repaired.branches])
        opt.zero_grad()
        loss = loss_of(repaired)
        assert loss.dim() == 0 and torch.isfinite(loss), f"loss {loss}"
        loss.backward()
        grads = [p.grad for p in repaired.trainable_parameters()]
        assert grads and all(g is not None for g in grads), "a repair parameter got no gradient"
        assert any(bool(g.abs().sum() > 0) for g in grads), "every repair gradient is zero"
        assert all(p.grad is None for p in host.parameters()), "a host parameter got a gradient"
        opt.step()
        repaired.eval()
        after = host.state_dict()
        assert set(after) == set(before)
        changed = [k for k in before if not torch.equal(before[k], after[k])]
        assert not changed, f"the step changed host tensors: {changed[:5]}"
        assert fingerprint(host) == print_before
        return float(loss.detach())

    return step


@pytest.fixture
def round_trip(tmp_path):
    """``round_trip(repaired, run) -> RepairedHost``: after a training step, ``run(model)`` (no grad, eval mode)
    must differ between the repaired host and the bare host; the repair is saved, detached, loaded back onto
    the same host with ``bfr.load_repair``, and the loaded one must reproduce the repaired outputs bitwise."""

    def check(repaired: bfr.RepairedHost, run: Callable[[Any], Any]) -> bfr.RepairedHost:
        repaired.eval()
        with torch.no_grad():
            out = run(repaired)
            with repaired.disabled():
                bare = run(repaired)
        moved = compare_outputs(bare, out)
        assert moved.tensors and not moved.ok, "the trained repair does not change the host's outputs"
        folder = repaired.save_repair(tmp_path / "repair")
        host = repaired.detach()
        loaded = bfr.load_repair(host, folder)
        assert [b.config.boundary for b in loaded.branches] == [b.config.boundary for b in repaired.branches]
        loaded.eval()
        with torch.no_grad():
            again = run(loaded)
        report = compare_outputs(out, again)
        assert report.ok, f"the loaded repair does not reproduce the repaired outputs: {report}"
        return loaded

    return check
