"""Shared pytest fixtures: paths of the test data in ``tests/data`` (read-only), the toy host the
attach tests repair, the check that a repaired boundary is live, and the rule that CI skips no test."""
from __future__ import annotations

import os
from pathlib import Path

# One intra-op thread per test process: the suite's tensors are small, and two OpenMP threads fighting
# over the same two cores made ops 3-5x slower; the Makefile runs two test processes instead (xdist).
# The environment variable also reaches the OpenMP runtimes that libraries bundle (spconv ships its own
# libgomp, which torch.set_num_threads does not reach).
os.environ.setdefault("OMP_NUM_THREADS", "1")

import pytest  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)

from _world import KITTI_FIXTURES, NUSCENES_FIXTURES, TESTVECTORS, fixture_dataset, tiny_host  # noqa: E402


@pytest.fixture(scope="session")
def kitti_fixture_root() -> Path:
    """Real KITTI frames 000000 and 000008 in the official layout (ImageSets/val.txt lists both)."""
    return KITTI_FIXTURES


@pytest.fixture(scope="module")
def tiny_world(tmp_path_factory, kitti_fixture_root):
    """The two real KITTI fixture frames as a train split, and an untrained tiny host checkpoint
    (``(data root, host folder)``, one pair per test module)."""
    root = tmp_path_factory.mktemp("tiny_world")
    return fixture_dataset(kitti_fixture_root, root / "data"), tiny_host(root / "host")


@pytest.fixture(scope="session")
def nuscenes_fixture_root() -> Path:
    """One real nuScenes v1.0-mini keyframe: ``sample_info.json`` and ``samples/<sensor>/``."""
    return NUSCENES_FIXTURES


@pytest.fixture(scope="session")
def kitti_eval_vectors() -> Path:
    """KITTI evaluator test vectors (``set_a``, ``set_b`` label / result files, expected AP)."""
    return TESTVECTORS / "kitti_eval"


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


def pytest_sessionfinish(session, exitstatus):
    """In CI (``CI`` set, as ``.ci/run`` does) every test must run: a skipped test fails the run, naming it."""
    import os

    reporter = session.config.pluginmanager.get_plugin("terminalreporter")
    skipped = reporter.stats.get("skipped", []) if reporter is not None else []
    if os.environ.get("CI") and skipped and not hasattr(session.config, "workerinput"):
        for report in skipped:
            reason = report.longrepr[-1] if isinstance(report.longrepr, tuple) else report.longrepr
            reporter.write_line(f"CI runs every test, but this one skipped: {report.nodeid}: {reason}", red=True)
        session.exitstatus = pytest.ExitCode.TESTS_FAILED
