"""Repair training: single process, resume, and two-process DDP with torchrun."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

import bfr
from bfr.host.freeze import fingerprint
from bfr.models.checkpoint import load_host
from bfr.runs import latest_checkpoint, resolve_repair_dir
from bfr.training.repair import RepairTrainConfig, build_optimizer, train_repair


def config(tiny_world, out: Path, **kw) -> RepairTrainConfig:
    data, host_dir = tiny_world
    base = dict(host=str(host_dir), data=str(data), variant="cl", out=str(out), epochs=1, batch_size=2,
                threads=1, bottleneck=8)
    return RepairTrainConfig(**{**base, **kw})


def test_training_updates_only_the_repair_and_resumes(tiny_world, tmp_path):
    _, host_dir = tiny_world
    host_bytes = (host_dir / "host.safetensors").read_bytes()
    reference = fingerprint(load_host(host_dir))
    repaired = train_repair(config(tiny_world, tmp_path / "run", camera_p=1.0, lidar_p=1.0), resume=False)
    assert fingerprint(repaired.host) == reference  # host weights and BN statistics unchanged
    assert all(p.grad is None for p in repaired.host.parameters())
    gamma = repaired.repairs["camera"].gammas[0]
    assert torch.count_nonzero(gamma) > 0  # the zero-initialized scale moved: the repair trained
    last = latest_checkpoint(tmp_path / "run")
    assert last is not None and last.name == "epoch_001"
    state = json.loads((last / "state.json").read_text())
    assert state["epoch"] == 1 and state["step"] == 1
    assert {"det", "lidar_balance", "lidar_layerscale"} <= set(state["history"][0])
    assert (host_dir / "host.safetensors").read_bytes() == host_bytes
    # The checkpoint is a loadable repair-only folder for the same host.
    loaded = bfr.load_repair(load_host(host_dir), resolve_repair_dir(tmp_path / "run"))
    saved = load_file(str(last / "repair.safetensors"))
    assert all(torch.equal(saved[k], v) for k, v in loaded.repairs.state_dict().items())
    # Resume: a second epoch starts from the saved state, not from scratch.
    again = train_repair(config(tiny_world, tmp_path / "run", camera_p=1.0, lidar_p=1.0, epochs=2), resume=True)
    state2 = json.loads((latest_checkpoint(tmp_path / "run") / "state.json").read_text())
    assert state2["epoch"] == 2 and state2["step"] == 2 and len(state2["history"]) == 2
    assert fingerprint(again.host) == reference


def test_resume_refuses_another_configuration(tiny_world, tmp_path):
    train_repair(config(tiny_world, tmp_path / "run", variant="c", max_steps=1), resume=False)
    with pytest.raises(ValueError, match="cannot resume.*variant"):
        train_repair(config(tiny_world, tmp_path / "run", variant="l", epochs=2), resume=True)


def test_bad_variant_and_empty_split(tiny_world, tmp_path):
    with pytest.raises(ValueError, match="variant"):
        config(tiny_world, tmp_path, variant="x")
    with pytest.raises(ValueError, match="no training frame"):
        train_repair(config(tiny_world, tmp_path / "r", holdout=2), resume=False)
    with pytest.raises(bfr.RepairCheckpointError, match="neither a repair folder"):
        resolve_repair_dir(tmp_path)


def test_torchrun_two_processes_keep_ranks_identical(tiny_world, tmp_path):
    data, host_dir = tiny_world
    out = tmp_path / "ddp"
    torchrun = Path(sys.executable).with_name("torchrun")
    cmd = [str(torchrun), "--nproc_per_node", "2", "--master_port", "29631", "-m", "bfr.cli", "repair",
           "--host", str(host_dir), "--data", str(data), "--variant", "c", "--out", str(out),
           "--epochs", "1", "--batch-size", "1", "--threads", "1", "--bottleneck", "8", "--camera-p", "1"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    ranks = json.loads((out / "ranks.json").read_text())
    assert [r["rank"] for r in ranks] == [0, 1]
    assert ranks[0]["repair_sha256"] == ranks[1]["repair_sha256"]
    assert ranks[0]["host_fingerprint"] == ranks[1]["host_fingerprint"] == fingerprint(load_host(host_dir))
    # Each rank took one step on its own frame; DDP averaged the gradients, so the repair moved.
    repaired = bfr.load_repair(load_host(host_dir), resolve_repair_dir(out))
    assert torch.count_nonzero(repaired.repairs["camera"].gammas[0]) > 0


def test_the_learning_rate_saved_is_the_one_used(tiny_world):
    _, host_dir = tiny_world
    host = load_host(host_dir)
    cfg = RepairTrainConfig(host=str(host_dir), data="", variant="cl", lr_camera=1e-3)
    repaired = bfr.attach(host, cfg.repair_config(host))
    opt = build_optimizer(repaired, cfg.weight_decay)
    lrs = {g["name"]: g["lr"] for g in opt.param_groups}
    assert lrs == {"camera": 1e-3, "lidar_0": bfr.LidarRepairConfig("x", 1).lr}  # the override, the recipe's
    saved = bfr.RepairConfig.from_dict(repaired.config.to_dict())
    assert (saved.camera.lr, saved.lidar[0].lr) == (lrs["camera"], lrs["lidar_0"])


def test_repair_flags_are_derived_from_the_config_fields():
    import dataclasses

    from bfr.cli import build_parser

    parser = build_parser()
    text = parser._subparsers._group_actions[0].choices["repair"].format_help()
    for f in dataclasses.fields(RepairTrainConfig):
        assert "--" + f.name.replace("_", "-") in text, f.name
    args = parser.parse_args(["repair", "--host", "H", "--data", "D", "--batch-size", "3", "--severities", "2-3",
                              "--lr-camera", "1e-3"])
    from bfr.cli_fields import config_from_args

    cfg = config_from_args(RepairTrainConfig, args, out="o")
    assert (cfg.batch_size, cfg.severities, cfg.lr_camera, cfg.lr_lidar, cfg.epochs) == (3, (2, 3), 1e-3, None, 6)


def test_lidar_gate_override_builds_that_kernel(tiny_world):
    _, host_dir = tiny_world
    host = load_host(host_dir)
    recipe = RepairTrainConfig(host=str(host_dir), data="", variant="l").repair_config(host)
    assert recipe.lidar[0].gate == "polynomial"  # the paper's default kernel
    cfg = RepairTrainConfig(host=str(host_dir), data="", variant="l", lidar_gate="laplace")
    repaired = bfr.attach(host, cfg.repair_config(host))
    from bfr.repair.gates import InnovationRouter, laplace_kernel

    routers = [m for m in repaired.modules() if isinstance(m, InnovationRouter)]
    assert routers and all(r.kernel is laplace_kernel for r in routers)
    assert bfr.RepairConfig.from_dict(repaired.config.to_dict()).lidar[0].gate == "laplace"


def test_keep_epochs_zero_keeps_every_epoch_folder_and_the_default_the_newest_two(tiny_world, tmp_path):
    """Every epoch of a run scored on dev needs its folder: ``--keep-epochs 0`` keeps them all; a resumed run may
    change how many it keeps."""
    train_repair(config(tiny_world, tmp_path / "all", variant="c", epochs=3, max_frames=2, keep_epochs=0),
                 resume=False)
    assert sorted(p.name for p in (tmp_path / "all").glob("epoch_*")) == ["epoch_001", "epoch_002", "epoch_003"]
    train_repair(config(tiny_world, tmp_path / "two", variant="c", epochs=2, max_frames=2), resume=False)
    train_repair(config(tiny_world, tmp_path / "two", variant="c", epochs=3, max_frames=2, keep_epochs=1),
                 resume=True)
    assert sorted(p.name for p in (tmp_path / "two").glob("epoch_*")) == ["epoch_003"]
