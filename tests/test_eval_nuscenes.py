"""nuScenes metrics through the devkit on cases whose answer is worked out by hand (nuscenes-devkit 1.2.0
``nuscenes/eval/detection/algo.py``)."""
from __future__ import annotations

import math

import pytest

pytest.importorskip("nuscenes.eval.detection.algo", reason="needs the optional nuscenes-devkit")

from bfr.eval.nuscenes import evaluate_nuscenes  # noqa: E402

YAW0 = (1.0, 0.0, 0.0, 0.0)


def box(x, y=0.0, name="car", score=None, num_pts=10, attr="vehicle.parked", yaw_quat=YAW0, size=(1.8, 4.5, 1.6)):
    b = {"translation": (x, y, 0.5), "size": size, "rotation": yaw_quat, "velocity": (0.0, 0.0),
         "detection_name": name, "attribute_name": attr}
    if score is None:
        b["num_pts"] = num_pts
    else:
        b["detection_score"] = score
    return b


# 10 classes; with GT only for car, the other 9 have AP 0 and TP errors 1 (calc_tp on no matches),
# and the devkit leaves traffic_cone attr/vel/orient and barrier attr/vel out of the means (nan).
def expected_nds(mean_ap, car_errors):
    """NDS = (5 mAP + sum_k (1 - mean error_k)) / 10 for car errors, other classes at 1."""
    n_classes = {"trans_err": 10, "scale_err": 10, "orient_err": 9, "vel_err": 8, "attr_err": 8}
    total = 5 * mean_ap
    for err, n in n_classes.items():
        mean_err = (car_errors[err] + (n - 1) * 1.0) / n
        total += max(0.0, 1 - mean_err)
    return total / 10


def test_one_perfect_car():
    out = evaluate_nuscenes({"s0": [box(10.0)]}, {"s0": [box(10.0, score=0.9)]})
    assert [out["label_aps"]["car"][th] for th in (0.5, 1.0, 2.0, 4.0)] == pytest.approx([1.0] * 4)
    assert out["mean_ap"] == pytest.approx(0.1)
    zero = dict.fromkeys(("trans_err", "scale_err", "orient_err", "vel_err", "attr_err"), 0.0)
    assert out["tp_errors"]["trans_err"] == pytest.approx(0.9)
    assert out["tp_errors"]["orient_err"] == pytest.approx(8 / 9)
    assert out["tp_errors"]["vel_err"] == pytest.approx(7 / 8)
    assert out["nd_score"] == pytest.approx(expected_nds(0.1, zero))


def test_offset_car_misses_the_half_metre_threshold():
    """0.7 m off: matched at 1, 2, 4 m, not 0.5 m -> car AP 0.75; ATE 0.7 at the 2 m TP threshold;
    rotated by 0.3 rad -> AOE 0.3; 10 % longer box -> ASE 1 - 4.5/4.95."""
    q = (math.cos(0.15), 0.0, 0.0, math.sin(0.15))
    pred = box(10.7, score=0.9, yaw_quat=q, size=(1.8, 4.95, 1.6))
    out = evaluate_nuscenes({"s0": [box(10.0)]}, {"s0": [pred]})
    assert out["label_aps"]["car"][0.5] == 0.0
    assert out["mean_dist_aps"]["car"] == pytest.approx(0.75)
    car = out["label_tp_errors"]["car"]
    assert car["trans_err"] == pytest.approx(0.7, abs=1e-9)
    assert car["orient_err"] == pytest.approx(0.3, abs=1e-9)
    assert car["scale_err"] == pytest.approx(1 - 4.5 / 4.95, abs=1e-9)
    assert out["nd_score"] == pytest.approx(expected_nds(0.075, {**car}))


def test_half_recall_with_a_false_positive_first():
    """2 GT cars; predictions: FP (score .9), TP (.8): (recall, precision) points (0, 0), (0.5, 0.5).
    The devkit interpolates precision linearly over recall (no envelope; 0 beyond the last recall):
    p(r) = r on the grid 0.11..0.50, 0 above -> AP = sum_k (k/100 - 0.1) / 90 / 0.9 = 8.2 / 81."""
    gt = {"s0": [box(10.0), box(30.0)]}
    pred = {"s0": [box(20.0, score=0.9), box(10.0, score=0.8)]}
    out = evaluate_nuscenes(gt, pred)
    assert out["label_aps"]["car"][2.0] == pytest.approx(8.2 / 81)


def test_filters_range_points_and_bike_racks():
    ego = {"s0": (100.0, 0.0, 0.0)}
    gt = {"s0": [box(100.0 + 49.9), box(100.0 + 50.0), box(120.0, num_pts=0),
                 box(105.0, name="bicycle", size=(0.6, 1.7, 1.2), attr="cycle.without_rider")]}
    pred = {"s0": [box(100.0 + 49.9, score=0.9), box(100.0 + 50.0, score=0.8), box(120.0, score=0.7),
                   box(105.0, name="bicycle", score=0.9, size=(0.6, 1.7, 1.2), attr="cycle.without_rider")]}
    # car at 49.9 m kept, 50.0 m dropped (strict <) for both; the GT without points is dropped, so
    # the prediction at 120 (20 m) becomes a false positive scored below the TP: (recall, precision)
    # = (1, 1), (1, 0.5); np.interp gives 1 below recall 1 and 0.5 at recall 1 (89 x 0.9 + 0.4) / 81
    out = evaluate_nuscenes(gt, pred, ego_positions=ego)
    assert out["label_aps"]["car"][4.0] == pytest.approx((89 * 0.9 + 0.4) / 81)
    assert out["label_aps"]["bicycle"][4.0] == pytest.approx(1.0)
    rack = {"translation": (105.0, 0.0, 0.5), "size": (2.0, 4.0, 2.0), "rotation": YAW0}
    racked = evaluate_nuscenes(gt, pred, ego_positions=ego, bike_racks={"s0": [rack]})
    assert racked["label_aps"]["bicycle"][4.0] == 0.0  # both bicycle boxes removed -> no GT


def test_sample_sets_must_match():
    with pytest.raises(ValueError, match="missing"):
        evaluate_nuscenes({"s0": [], "s1": []}, {"s0": []})
