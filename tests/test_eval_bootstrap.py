"""Paired frame bootstrap: exact [0, 0] against itself, determinism, and the fast re-weighted
path equal to recomputing the AP from scratch on every resample."""
from __future__ import annotations

import numpy as np
import pytest

from bfr.data.kitti import read_label
from bfr.eval.bootstrap import paired_bootstrap, resample_weights
from bfr.eval.kitti import evaluate


@pytest.fixture(scope="module")
def set_a(kitti_eval_vectors):
    root = kitti_eval_vectors / "set_a"
    ids = (root / "ids.txt").read_text().split()
    return [read_label(root / "gt" / f"{i}.txt") for i in ids], [read_label(root / "dt" / f"{i}.txt") for i in ids]


def degraded(dt, seed=0, keep=0.7):
    """Drop ~30 % of the detections of every frame."""
    rng = np.random.default_rng(seed)
    out = []
    for a in dt:
        m = rng.random(len(a["name"])) < keep
        out.append({k: v[m] for k, v in a.items()})
    return out


def test_detector_against_itself_is_exactly_zero(set_a):
    gt, dt = set_a
    assert paired_bootstrap(gt, dt, dt, "Car_3d/moderate_R40", n=200, seed=1) == (0.0, 0.0, 0.0)


def test_deterministic_and_seed_dependent(set_a):
    gt, dt = set_a
    worse = degraded(dt)
    a = paired_bootstrap(gt, dt, worse, "Car_bev/moderate_R40", n=100, seed=5)
    assert a == paired_bootstrap(gt, dt, worse, "Car_bev/moderate_R40", n=100, seed=5)
    assert a != paired_bootstrap(gt, dt, worse, "Car_bev/moderate_R40", n=100, seed=6)
    full = evaluate(gt, worse)["Car_bev/moderate_R40"] - evaluate(gt, dt)["Car_bev/moderate_R40"]
    assert a.delta == pytest.approx(full, abs=1e-12)
    assert a.lo < a.delta < a.hi < 0  # dropping 30 % of the detections is a real loss


def test_reweighted_path_equals_recomputation(set_a):
    """Each resample's AP from frame weights == evaluate() on the explicitly resampled frame list."""
    gt, dt = set_a[0][:120], set_a[1][:120]
    worse = degraded(dt, seed=2)

    def car3d(g, d):
        return evaluate(g, d)["Car_3d/moderate_R40"]

    fast = paired_bootstrap(gt, dt, worse, "Car_3d/moderate_R40", n=15, seed=3)
    slow = paired_bootstrap(gt, dt, worse, car3d, n=15, seed=3)
    assert fast == pytest.approx(slow, abs=1e-9)


def test_resample_weights_are_multiplicities():
    w = resample_weights(7, 50, seed=0)
    assert w.shape == (50, 7) and (w.sum(axis=1) == 7).all()
    assert (w == resample_weights(7, 50, seed=0)).all()


def test_frame_count_mismatch():
    with pytest.raises(ValueError, match="same frames"):
        paired_bootstrap([{}], [{}], [], "Car_3d/moderate_R40")
