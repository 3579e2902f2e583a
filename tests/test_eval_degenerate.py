"""KITTI evaluator: identical (degenerate) rotated boxes, the small-sample AP_R40 ceiling, metric keys
that name an IoU threshold, and the ``bfr eval kitti`` note about the ceiling."""
from __future__ import annotations

import math

import numpy as np
import pytest

from bfr.cli import main
from bfr.data.kitti import read_label, write_label, write_result
from bfr.eval import iou
from bfr.eval.kitti import KittiEvaluator, ap_r40_ceiling, evaluate, metric_label, parse_metric


def test_identical_rotated_boxes_have_iou_one():
    """A box against itself gives IoU ~1 at every heading (the reference kernel gives 0 or 1/3;
    docs/reference-implementations.md, 'KITTI IoU: identical boxes')."""
    rng = np.random.default_rng(0)
    n = 2000
    boxes = np.column_stack([rng.uniform(-40, 40, n), rng.uniform(0, 70, n), rng.uniform(0.5, 12, n),
                             rng.uniform(0.5, 3, n), rng.uniform(-math.pi, math.pi, n)])
    got = iou.rotated_iou(boxes, boxes)
    assert np.abs(got - 1).max() < 2e-4


def test_reference_kernel_fails_on_identical_boxes_where_the_clip_does_not():
    """The degenerate case exists in the faithful kernel (so the fallback has something to do), and
    the exact clip gives the box area there."""
    gt = read_label_008()
    bev = np.column_stack([gt["location"][:, [0, 2]], gt["dimensions"][:, [0, 2]], gt["rotation_y"]])
    area = bev[:, 2] * bev[:, 3]
    assert (np.abs(iou.reference_intersection(bev, bev) - area) > 0.1).any()
    assert iou.clipped_intersection(bev, bev) == pytest.approx(area, rel=1e-6)


def test_clipped_intersection_analytic_and_against_reference_on_generic_pairs():
    r1 = np.array([[0, 0, 1, 1, 0], [0, 0, 2, 2, 0], [0, 0, 4, 2, 0], [0, 0, 1, 1, 0]], dtype=np.float64)
    r2 = np.array([[0.5, 0, 1, 1, 0], [0, 0, 2, 2, math.pi / 4], [0, 0, 2, 4, math.pi / 2], [5, 5, 1, 1, 0.3]])
    assert iou.clipped_intersection(r1, r2) == pytest.approx([0.5, 8 * (math.sqrt(2) - 1), 8.0, 0.0], abs=1e-9)
    rng = np.random.default_rng(1)
    n = 5000
    a = np.column_stack([rng.uniform(-5, 5, (n, 2)), rng.uniform(0.3, 5, (n, 2)), rng.uniform(-3, 3, n)])
    b = np.column_stack([rng.uniform(-5, 5, (n, 2)), rng.uniform(0.3, 5, (n, 2)), rng.uniform(-3, 3, n)])
    ref, exact = iou.reference_intersection(a, b), iou.clipped_intersection(a, b)
    assert (exact > 0).sum() > 1000
    assert np.abs(ref - exact).max() < 1e-4  # generic pairs: the reference's float32 value is kept


def read_label_008():
    from _world import KITTI_FIXTURES

    gt = read_label(KITTI_FIXTURES / "training" / "label_2" / "000008.txt")
    cars = gt["name"] == "Car"
    return {k: v[cars] for k, v in gt.items()}


def _as_detections(gt):
    dt = {k: np.array(v, copy=True) for k, v in gt.items()}
    dt["score"] = np.ones(len(dt["name"]))
    return dt


def test_ground_truth_of_real_frame_000008_as_its_own_detections(kitti_fixture_root):
    full = read_label(kitti_fixture_root / "training" / "label_2" / "000008.txt")
    dt = _as_detections(read_label_008())
    # 20 copies of the frame: 80 moderate Cars, above the small-sample ceiling -> 100
    many = evaluate([full] * 20, [dt] * 20)
    for key in ("Car_3d/moderate_R40", "Car_bev/moderate_R40", "Car_3d/hard_R40", "Car_image/moderate_R40"):
        assert many[key] == pytest.approx(100.0, abs=1e-6), key
    # one frame: 4 moderate Cars (one too truncated, one hard-only) -> exactly the ceiling (4 - 1) / 40
    ev = KittiEvaluator([full], [dt])
    assert ev.n_gt(0, 1) == 4
    assert ev.metric("Car_3d/moderate_R40") == pytest.approx(ap_r40_ceiling(4)) == pytest.approx(7.5)


@pytest.mark.parametrize("n_gt", [1, 2, 5, 16, 25, 40, 41, 45, 80])
def test_ap_r40_ceiling_is_reached_by_perfect_detections(n_gt):
    """n_gt frames of one easy Car and its perfect detection (distinct scores): AP_R40 equals the
    analytic ceiling min(n_gt - 1, 40) / 40 * 100, and no detector can beat it (precision <= 1)."""
    gt = {"name": np.array(["Car"]), "truncated": np.zeros(1), "occluded": np.zeros(1, np.int64),
          "alpha": np.full(1, -10.0), "bbox": np.array([[600.0, 150.0, 700.0, 200.0]]),
          "dimensions": np.array([[3.9, 1.5, 1.6]]), "location": np.array([[0.0, 1.65, 20.0]]),
          "rotation_y": np.array([0.3]), "score": np.zeros(1)}
    dts = [dict(gt, score=np.array([1.0 - i / 1000])) for i in range(n_gt)]
    got = evaluate([gt] * n_gt, dts)["Car_3d/moderate_R40"]
    expected = min(n_gt - 1, 40) / 40 * 100
    assert ap_r40_ceiling(n_gt) == pytest.approx(expected)
    assert got == pytest.approx(expected, abs=1e-9)


def test_metric_keys_with_a_named_threshold():
    k = parse_metric("Car_3d@0.5/moderate_R40")
    assert (k.class_id, k.difficulty, k.metric, k.kind, k.overlap_set) == (0, 1, "3d", "R40", 1)
    assert parse_metric("Car_bev/moderate_R40").overlap_set == 0
    assert parse_metric("Pedestrian_3d@0.25/hard_AP11").overlap_set == 1
    assert metric_label("Car_3d@0.5/moderate_R40") == "Car 3D@0.5 AP_R40 (moderate)"
    assert metric_label("Car_bev/moderate_R40") == "Car BEV@0.7 AP_R40 (moderate)"
    with pytest.raises(ValueError, match="bad KITTI metric key"):
        parse_metric("Car_3d@0.6/moderate_R40")


def test_loose_key_equals_the_loose_row_of_the_table(kitti_eval_vectors):
    """``Car_3d@0.5`` is the reference's printed ``Car AP_R40@0.70, 0.50, 0.50`` 3d moderate value."""
    root = kitti_eval_vectors / "set_a"
    ids = [f"{int(i):06d}" for i in (root / "ids.txt").read_text().split()]
    gt = [read_label(root / "gt" / f"{i}.txt") for i in ids]
    dt = [read_label(root / "dt" / f"{i}.txt") for i in ids]
    lines = (root / "expected.txt").read_text().splitlines()
    start = lines.index("Car AP_R40@0.70, 0.50, 0.50:")
    moderate_3d = float(lines[start + 3].split(":")[1].split(",")[1])
    assert KittiEvaluator(gt, dt).metric("Car_3d@0.5/moderate_R40") == pytest.approx(moderate_3d, abs=1e-4)


def test_eval_cli_notes_the_ceiling(tmp_path, capsys):
    gt = read_label_008()
    for side in ("gt", "dt"):
        (tmp_path / side).mkdir()
    write_label(tmp_path / "gt" / "000008.txt", gt)
    write_result(tmp_path / "dt" / "000008.txt", _as_detections(gt))
    assert main(["eval", "kitti", "--gt", str(tmp_path / "gt"), "--dt", str(tmp_path / "dt"), "--classes", "Car"]) == 0
    err = capsys.readouterr().err
    assert "note: Car moderate: only 4 ground truths (< 41), so AP_R40 cannot exceed 7.50" in err
