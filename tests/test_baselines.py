"""The baselines BFR is weighed against: full fine-tuning (``bfr finetune``) and Tent in the grid."""
from __future__ import annotations

import dataclasses
import json

import pytest
import torch
from safetensors.torch import load_file

from bfr.models.checkpoint import load_host
from bfr.runs import latest_checkpoint
from bfr.training.finetune import FinetuneConfig, finetune_host

from _world import fixture_dataset, tiny_host


@pytest.fixture(scope="module")
def tiny_world(tmp_path_factory, kitti_fixture_root):
    """The two real KITTI fixture frames as a train split, and an untrained tiny host checkpoint."""
    root = tmp_path_factory.mktemp("baselines")
    return fixture_dataset(kitti_fixture_root, root / "data"), tiny_host(root / "host")


def finetune_config(tiny_world, out, **kw) -> FinetuneConfig:
    data, host_dir = tiny_world
    base = dict(host=str(host_dir), data=str(data), out=str(out), epochs=2, batch_size=2, threads=1,
                camera_p=1.0, lidar_p=1.0)
    return FinetuneConfig(**{**base, **kw})


def test_finetune_trains_every_host_parameter_and_resumes_bit_identically(tiny_world, tmp_path):
    _, host_dir = tiny_world
    source = load_file(str(host_dir / "host.safetensors"))
    finetune_host(finetune_config(tiny_world, tmp_path / "whole"), resume=False)
    finetune_host(finetune_config(tiny_world, tmp_path / "split", epochs=1), resume=False)
    finetune_host(finetune_config(tiny_world, tmp_path / "split"), resume=True)

    whole, split = latest_checkpoint(tmp_path / "whole"), latest_checkpoint(tmp_path / "split")
    assert whole.name == split.name == "epoch_002"
    a, b = load_file(str(whole / "host.safetensors")), load_file(str(split / "host.safetensors"))
    assert a.keys() == b.keys() == source.keys()
    assert all(torch.equal(a[k], b[k]) for k in a)  # the resumed run is the uninterrupted one, bit for bit
    # every weight tensor and the BatchNorm statistics (train mode) moved away from the source host
    moved = {k for k in a if not torch.equal(a[k], source[k])}
    weights = {n for n, _ in load_host(host_dir).named_parameters()}
    assert weights <= moved
    assert any(k.endswith("running_mean") for k in moved)

    # a normal host checkpoint that records where it came from and how it was made
    host = load_host(whole)
    assert all(torch.equal(host.state_dict()[k], a[k]) for k in a)
    meta = json.loads((whole / "host.json").read_text())
    assert meta["finetuned_from"]["host"] == str(host_dir)
    assert meta["finetune_config"]["lr"] == 2e-4 and meta["epoch"] == 2
    assert meta["trainable_parameters"] == sum(p.numel() for p in host.parameters())
    state = json.loads((whole / "state.json").read_text())
    assert state["history"][0]["peak_rss_mb"] > 0 and state["config"]["camera_p"] == 1.0
    untouched = load_file(str(host_dir / "host.safetensors"))
    assert all(torch.equal(untouched[k], v) for k, v in source.items())  # the source host is not written


def test_finetune_refuses_to_resume_another_configuration(tiny_world, tmp_path):
    finetune_host(finetune_config(tiny_world, tmp_path / "run", epochs=1, max_steps=1), resume=False)
    with pytest.raises(ValueError, match="cannot resume.*lr"):
        finetune_host(finetune_config(tiny_world, tmp_path / "run", lr=1e-3), resume=True)


def test_finetune_flags_match_the_repair_flags():
    """Every sampler / frames / schedule flag of `bfr repair` exists in `bfr finetune` with the same default."""
    from bfr.cli import build_parser
    from bfr.training.corrupted import CorruptedTrainingConfig

    parser = build_parser()
    commands = parser._subparsers._group_actions[0].choices
    shared = [f.name for f in dataclasses.fields(CorruptedTrainingConfig) if f.name != "out"]
    repair = vars(parser.parse_args(["repair", "--host", "H", "--data", "D"]))
    finetune = vars(parser.parse_args(["finetune", "--host", "H", "--data", "D"]))
    assert {k: repair[k] for k in shared} == {k: finetune[k] for k in shared}
    assert (finetune["camera_p"], finetune["compose_p"], finetune["lidar_p"], finetune["severities"]) == \
        (0.8, 0.3, 0.5, (1, 2, 3))
    assert "--lr " in commands["finetune"].format_help() and finetune["lr"] == 2e-4
