"""Shared pytest fixtures: paths of the reference material in ``../shared`` (read-only)."""
from __future__ import annotations

from pathlib import Path

import pytest
import torch

# One intra-op thread per test process: the suite's tensors are small, and two OpenMP threads fighting
# over the same two cores made ops 3-5x slower; the Makefile runs two test processes instead (xdist).
torch.set_num_threads(1)

from _world import KITTI_FIXTURES, SHARED_DIR, fixture_dataset, tiny_host


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    """The shared reference folder (specs, fixtures, testvectors)."""
    if not SHARED_DIR.is_dir():
        pytest.fail(f"shared reference folder not found at {SHARED_DIR}")
    return SHARED_DIR


@pytest.fixture(scope="session")
def kitti_fixture_root(shared_dir: Path) -> Path:
    """Real KITTI frames 000000 and 000008 in the official layout (ImageSets/val.txt lists both)."""
    return KITTI_FIXTURES


@pytest.fixture(scope="module")
def tiny_world(tmp_path_factory, kitti_fixture_root):
    """The two real KITTI fixture frames as a train split, and an untrained tiny host checkpoint
    (``(data root, host folder)``, one pair per test module)."""
    root = tmp_path_factory.mktemp("tiny_world")
    return fixture_dataset(kitti_fixture_root, root / "data"), tiny_host(root / "host")


@pytest.fixture(scope="session")
def nuscenes_fixture_root(shared_dir: Path) -> Path:
    """One real nuScenes v1.0-mini keyframe: ``sample_info.json`` and ``samples/<sensor>/``."""
    return shared_dir / "fixtures" / "nuscenes"


@pytest.fixture(scope="session")
def kitti_eval_vectors(shared_dir: Path) -> Path:
    """KITTI evaluator test vectors (``set_a``, ``set_b`` label / result files, expected AP)."""
    return shared_dir / "testvectors" / "kitti_eval"
