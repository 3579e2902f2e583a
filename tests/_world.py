"""Shared test helpers: where the test data lives, the two real KITTI fixture frames as a
dataset, and a tiny untrained host."""
from __future__ import annotations

import shutil
from pathlib import Path

import torch

from bfr.models.base import HostConfig
from bfr.models.checkpoint import build_host, save_host

#: The test data kept in the repository (``tests/data/README.md`` says where each file comes from).
DATA_DIR = Path(__file__).resolve().parent / "data"
#: Real KITTI frames 000000 and 000008 in the official layout (ImageSets/val.txt lists both).
KITTI_FIXTURES = DATA_DIR / "fixtures" / "kitti"
#: One real nuScenes v1.0-mini keyframe (``sample_info.json`` and ``samples/<sensor>/``).
NUSCENES_FIXTURES = DATA_DIR / "fixtures" / "nuscenes"
#: Reference outputs of published code: the KITTI evaluator's, the weather models' tables.
TESTVECTORS = DATA_DIR / "testvectors"


def real_frames(host) -> list:
    """The real fixture frames a host reads: KITTI 000000 and 000008, or the nuScenes keyframe for a
    host predicting nuScenes detections (``host.DETECTIONS``)."""
    if getattr(host, "DETECTIONS", "kitti") == "nuscenes":
        from bfr.data.nuscenes import read_sample_info

        return [read_sample_info(NUSCENES_FIXTURES / "sample_info.json")]
    from bfr.data.kitti import KittiDataset

    ds = KittiDataset(KITTI_FIXTURES, "val")
    return [ds["000000"], ds["000008"]]

#: A PointFusionHost small enough for CPU tests (seconds per step).
TINY_HOST = dict(image_size=[32, 96], image_channels=[8, 8, 16, 16], fpn_channels=8, pillar_channels=16,
                 bev_channels=[16, 16], grid={"x_range": [0.0, 51.2], "y_range": [-25.6, 25.6],
                                              "z_range": [-3.0, 1.0], "cell": 1.6})


def fixture_dataset(kitti_fixture_root: Path, out: Path) -> Path:
    """Copy the fixture frames to ``out`` with both in ``train`` and ``val``."""
    shutil.copytree(kitti_fixture_root, out)
    (out / "ImageSets" / "train.txt").write_text("000008\n000000\n")
    return out


def tiny_host(out: Path, model: str = "pointfusion", seed: int = 0) -> Path:
    """Save an untrained tiny host checkpoint to ``out``."""
    torch.manual_seed(seed)
    return save_host(build_host(HostConfig.from_dict({"model": model, **TINY_HOST})), out)


def identity_and_perturbed_repairs(root: Path) -> Path:
    """A tiny host in ``root/host`` and two BFR-CL repairs of it: ``root/identity`` (untrained, an exact
    identity) and ``root/perturbed`` (weights moved by 0.5 N(0, 1), seed 3). Returns the host folder."""
    import bfr
    from bfr.host.recipes import recipe_for_host
    from bfr.models.checkpoint import load_host

    host_dir = tiny_host(root / "host")
    host = load_host(host_dir)
    bfr.attach(host, recipe_for_host(host, "cl", bottleneck=8)).save_repair(root / "identity")
    repaired = bfr.attach(load_host(host_dir), recipe_for_host(host, "cl", bottleneck=8))
    torch.manual_seed(3)
    with torch.no_grad():
        for p in repaired.trainable_parameters():
            p.add_(0.5 * torch.randn_like(p))
    repaired.save_repair(root / "perturbed")
    return host_dir
