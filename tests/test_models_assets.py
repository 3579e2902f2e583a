"""Shipped host checkpoints (src/bfr/assets/hosts/*): each loads strictly, records how it was made
(seed, command, epoch) consistently with its training state, and runs on a real KITTI frame."""
from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

import bfr
from bfr.data.kitti import KittiDataset
from bfr.models import load_host
from bfr.models.cli import command_line
from bfr.models.train import TrainConfig

ASSETS = Path(bfr.__file__).resolve().parent / "assets" / "hosts"
SHIPPED = sorted(p for p in ASSETS.glob("*") if (p / "host.json").is_file())
KITTI = Path(__file__).resolve().parents[2] / "shared" / "fixtures" / "kitti"


def test_at_least_one_checkpoint_is_shipped():
    assert SHIPPED, f"no host checkpoint under {ASSETS}"


@pytest.mark.parametrize("ckpt", SHIPPED, ids=lambda p: p.name)
def test_shipped_checkpoint_loads_and_records_its_provenance(ckpt):
    meta = json.loads((ckpt / "host.json").read_text())
    assert {"seed", "command", "epoch", "config"} <= set(meta)
    assert (ckpt / "host.safetensors").stat().st_size < 8 * 2 ** 20
    host = load_host(ckpt)
    if (ckpt / "state.json").is_file():  # a resumable (work in progress) checkpoint
        state = json.loads((ckpt / "state.json").read_text())
        assert state["epoch"] == meta["epoch"]
        cfg = TrainConfig(**state["train_config"])
        assert command_line(cfg) == meta["command"] and cfg.seed == meta["seed"]
        assert cfg.host_config() == host.config
    out = host(host.preprocess([KittiDataset(KITTI, "val")["000008"]]))
    assert all(torch.isfinite(v).all() for v in out.values())
