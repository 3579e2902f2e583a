"""Shared pytest fixtures: paths of the reference material in ``../shared`` (read-only), the toy host the
attach tests repair, and the check that a repaired boundary is live."""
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


@pytest.fixture
def toy_host():
    """``toy_host(seed=0)``: a ``ToyFusionHost`` (width 8, FPN 16/16/8) with non-trivial BatchNorm running
    statistics, as a trained host has, in eval mode."""
    from bfr.host.toy import ToyFusionHost, toy_batch

    def make(seed: int = 0) -> ToyFusionHost:
        torch.manual_seed(seed)
        host = ToyFusionHost(width=8, fpn_channels=[16, 16, 8]).train()
        with torch.no_grad():
            for s in range(3):
                host(toy_batch(host, seed=100 + s))
        return host.eval()

    return make


@pytest.fixture
def attach_at_identity(toy_host):
    """``attach_at_identity(config) -> (repaired, batch, ref)``: ``config`` attached to a fresh toy host with
    its exact-identity check on a toy ``batch``, and the bare host's output ``ref`` on it."""
    import bfr
    from bfr.host.toy import toy_batch

    def attach(config):
        host = toy_host()
        batch = toy_batch(host)
        with torch.no_grad():
            ref = host(batch)
        return bfr.attach(host, config, check_identity=batch), batch, ref

    return attach


@pytest.fixture
def assert_live():
    """``assert_live(repaired, batch, ref)``: a repair moved off its identity start changes the host's
    output ``ref`` on ``batch``, and ``verify_identity`` says so."""
    import bfr

    def check(repaired, batch, ref) -> None:
        with torch.no_grad():
            changed = repaired(batch)
        assert not torch.equal(changed["heatmap"], ref["heatmap"])
        with pytest.raises(bfr.IdentityError):
            repaired.verify_identity(batch)

    return check
