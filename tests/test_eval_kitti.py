"""KITTI evaluator: every number of ``testvectors/kitti_eval`` (set_a, set_b, the edge cases), the
printed table, analytic overlaps and the evaluator's input checks."""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from bfr.data.kitti import read_label
from bfr.eval import iou
from bfr.eval.kitti import (KittiEvalInputError, KittiEvaluator, evaluate, evaluate_full, get_thresholds,
                            parse_key)

TOL = 1e-4
sys.path.insert(0, str(Path(__file__).resolve().parent))  # the loop-port oracle beside this file


def read_set(root):
    ids = [f"{int(i):06d}" for i in (root / "ids.txt").read_text().split()]
    gt = [read_label(root / "gt" / f"{i}.txt") for i in ids]
    dt = [read_label(root / "dt" / f"{i}.txt") for i in ids]
    return gt, dt


@pytest.fixture(scope="module")
def set_a(kitti_eval_vectors):
    return read_set(kitti_eval_vectors / "set_a")


def test_set_a_every_r40_number(set_a, kitti_eval_vectors):
    expected = json.loads((kitti_eval_vectors / "set_a" / "expected.json").read_text())
    got = evaluate(*set_a, classes=("Car", "Pedestrian", "Cyclist"))
    assert sorted(got) == sorted(expected)
    for key, value in expected.items():
        assert got[key] == pytest.approx(value, abs=TOL), key


def test_set_a_printed_table_with_ap11_and_loose_rows(set_a, kitti_eval_vectors):
    """expected.txt = the reference's result string (AP11, AP_R40, both overlap sets), then its json."""
    text = (kitti_eval_vectors / "set_a" / "expected.txt").read_text()
    table = text.split("\n\n{")[0] + "\n"
    assert "Car AP@0.70, 0.50, 0.50:" in table
    got = evaluate_full(*set_a, classes=("Car", "Pedestrian", "Cyclist")).table()
    assert got == table


def test_set_b(kitti_eval_vectors):
    expected = json.loads((kitti_eval_vectors / "set_b" / "expected.json").read_text())
    got = evaluate(*read_set(kitti_eval_vectors / "set_b"), classes=("Car", "Pedestrian"))
    assert sorted(got) == sorted(expected)
    for key, value in expected.items():
        assert got[key] == pytest.approx(value, abs=TOL), key


# ----- the hand-made edge cases (testvectors/kitti_eval/README.md) -------------------------------
GT_BOX = (600.0, 150.0, 700.0, 200.0)


def annos(rows, with_score):
    """rows: (name, bbox, location, score) -> annos dict; dims h,w,l = 1.5,1.6,3.9, ry 0."""
    n = len(rows)
    out = {
        "name": np.array([r[0] for r in rows], dtype="<U16"),
        "truncated": np.array([-1.0 if r[0] == "DontCare" else 0.0 for r in rows]),
        "occluded": np.array([-1 if r[0] == "DontCare" else 0 for r in rows], dtype=np.int64),
        "alpha": np.full(n, -10.0),
        "bbox": np.array([r[1] for r in rows], dtype=np.float64).reshape(n, 4),
        "dimensions": np.array([(-1.0,) * 3 if r[0] == "DontCare" else (3.9, 1.5, 1.6) for r in rows]).reshape(n, 3),
        "location": np.array([r[2] for r in rows], dtype=np.float64).reshape(n, 3),
        "rotation_y": np.array([-10.0 if r[0] == "DontCare" else 0.0 for r in rows]),
        "score": np.array([r[3] for r in rows], dtype=np.float64) if with_score else np.zeros(n),
    }
    return out


LOC = (0.0, 1.65, 20.0)
FAR = (10.0, 1.65, 20.0)


def car(score=0.0, bbox=GT_BOX, loc=LOC, name="Car"):
    return (name, bbox, loc, score)


def build_case(name):
    """(gt_annos, dt_annos) of one README case."""
    frames = []  # (gt rows, dt rows)
    if name == "1 GT, 1 perfect det":
        frames = [([car()], [car(0.9)])]
    elif name.startswith("50 frames") or name.startswith("100 frames"):
        n = 50 if name.startswith("50") else 100
        frames = [([car()], [car(0.1 + 0.008 * i)]) for i in range(n)]
    elif name.startswith("100 GT, 80 TP, 20 FN, 20"):
        high = "high-score" in name
        for i in range(100):
            dets = [car(0.2 + 0.005 * i)] if i < 80 else []
            if i < 20:
                dets.append(car(0.9 + 0.001 * i if high else 0.1 - 0.001 * i, loc=FAR))
            frames.append(([car()], dets))
    elif name.startswith("+20 Van"):
        frames = [([car()], [car(0.1 + 0.008 * i)]) for i in range(100)]
        frames += [([car(name="Van")], [car(0.5 + 0.01 * i)]) for i in range(20)]
    elif name.startswith("100 GT with bbox height exactly 40px"):
        box = (600.0, 150.0, 700.0, 190.0)
        frames = [([car(bbox=box)], [car(0.1 + 0.008 * i, bbox=box)]) for i in range(100)]
    elif name.startswith("100 TP + 100 high-score FP whose bbox h=20px"):
        small = (600.0, 150.0, 700.0, 170.0)
        frames = [([car()], [car(0.1 + 0.008 * i), car(0.95, bbox=small, loc=FAR)]) for i in range(100)]
    elif name.startswith("100 TP + 100 high-score FP inside DontCare"):
        region = (100.0, 150.0, 300.0, 250.0)
        inside = (150.0, 170.0, 250.0, 230.0)
        dc = ("DontCare", region, (-1000.0,) * 3, 0.0)
        frames = [([car(), dc], [car(0.1 + 0.008 * i), car(0.95, bbox=inside, loc=(-8.0, 1.65, 20.0))])
                  for i in range(100)]
    else:
        raise KeyError(name)
    gt = [annos(g, False) for g, _ in frames]
    dt = [annos(d, True) for _, d in frames]
    return gt, dt


def case_names(path):
    return list(json.loads(path.read_text()))


def test_edge_cases(kitti_eval_vectors):
    cases = json.loads((kitti_eval_vectors / "cases_expected.json").read_text())
    assert len(cases) == 9
    for name, expected in cases.items():
        got = evaluate(*build_case(name), classes=("Car",))
        for key, value in expected.items():
            assert got["Car_" + key] == pytest.approx(value, abs=TOL), (name, key)


def test_one_gt_artifact_ap11():
    """1 GT + 1 perfect detection: AP11 = 1/11, AP_R40 = 0 (OpenPCDet ``get_thresholds``;
    docs/reference-implementations.md, 'KITTI AP_R40 with few ground truths')."""
    res = evaluate_full(*build_case("1 GT, 1 perfect det"))
    assert res.ap11["3d"][0, 1, 0] == pytest.approx(100 / 11, abs=1e-9)
    assert res.ap_r40["3d"][0, 1, 0] == 0.0


def test_aos_perfect_alpha_and_flipped():
    """AOS = precision x (1 + cos(delta alpha)) / 2: alpha equal -> AOS = AP; flipped by pi -> 0."""
    gt, dt = build_case("50 frames x (1 GT + perfect det)")
    for a in gt + dt:
        a["alpha"] = np.full(len(a["name"]), 0.3)
    assert evaluate(gt, dt)["Car_aos/moderate_R40"] == pytest.approx(100.0, abs=1e-9)
    for a in dt:
        a["alpha"] = a["alpha"] + math.pi
    assert evaluate(gt, dt)["Car_aos/moderate_R40"] == pytest.approx(0.0, abs=1e-9)


# ----- thresholds ----------------------------------------------------------------------------------
def test_get_thresholds_hand_cases():
    # 80 TPs of 100 GT: thresholds at recall 1/100, then every 2.5 % -> one every 2-3 scores, up to 0.8
    scores = np.linspace(1.0, 0.21, 80)
    thr = get_thresholds(scores, 100)
    assert thr[0] == 1.0 and thr[-1] == scores[-1]
    assert len(thr) == 33  # k = 0..31 targets k/40 <= 0.775, plus the last score (recall 0.8)
    # fewer GT than sample points: every TP becomes a threshold
    assert list(get_thresholds(np.array([0.3, 0.9, 0.5]), 3)) == [0.9, 0.5, 0.3]
    assert len(get_thresholds(np.zeros(0), 5)) == 0


# ----- overlaps --------------------------------------------------------------------------------------
def test_image_box_overlap_hand_values():
    a = np.array([[0, 0, 10, 10], [0, 0, 10, 10], [0, 0, 10, 10]], dtype=np.float64)
    b = np.array([[5, 5, 15, 15], [10, 0, 20, 10], [2, 2, 4, 4]], dtype=np.float64)
    assert iou.image_box_overlap(a, b) == pytest.approx([25 / 175, 0.0, 4 / 100])
    assert iou.image_box_overlap(b, a, criterion=0) == pytest.approx([0.25, 0.0, 1.0])


def test_rotated_iou_analytic():
    # unit squares: shifted by 0.5 -> IoU 1/3; 2x2 square vs the same square rotated 45 deg:
    # octagon of area 8(sqrt2 - 1) -> IoU = a / (8 - a)
    r1 = np.array([[0, 0, 1, 1, 0], [0, 0, 2, 2, 0], [0, 0, 4, 2, 0]], dtype=np.float32)
    r2 = np.array([[0.5, 0, 1, 1, 0], [0, 0, 2, 2, math.pi / 4], [0, 0, 2, 4, math.pi / 2]], dtype=np.float32)
    octagon = 8 * (math.sqrt(2) - 1)
    got = iou.rotated_iou(r1, r2)
    assert got == pytest.approx([1 / 3, octagon / (8 - octagon), 1.0], abs=2e-6)
    assert got.dtype == np.float32


def test_box3d_iou_analytic():
    # same BEV footprint 2x2, heights [0,-2] and [-1,-3] (y down, bottom centre) -> inter 4, union 12
    b = np.array([[0, 0, 0, 2, 2, 2, 0]], dtype=np.float64)
    q = np.array([[0, -1, 0, 2, 2, 2, 0]], dtype=np.float64)
    inter = iou.rotated_intersection(b[:, [0, 2, 3, 5, 6]], q[:, [0, 2, 3, 5, 6]])
    assert iou.box3d_iou(b, q, inter.astype(np.float32)) == pytest.approx([1 / 3], abs=1e-6)


def test_bev_candidates_never_drop_an_overlap():
    rng = np.random.default_rng(0)
    n = 4000
    r1 = np.concatenate([rng.uniform(-6, 6, (n, 2)), rng.uniform(0.3, 5, (n, 2)), rng.uniform(-3, 3, (n, 1))], 1)
    r2 = np.concatenate([rng.uniform(-6, 6, (n, 2)), rng.uniform(0.3, 5, (n, 2)), rng.uniform(-3, 3, (n, 1))], 1)
    inter = iou.rotated_intersection(r1, r2)
    assert (inter > 0).sum() > 100
    assert not (inter > 0)[~iou.bev_candidates(r1, r2)].any()


# ----- input checks ------------------------------------------------------------------------------------
def test_frame_count_mismatch_is_an_error():
    gt, dt = build_case("50 frames x (1 GT + perfect det)")
    with pytest.raises(KittiEvalInputError, match="50 frames but detections have 49"):
        evaluate(gt, dt[:-1])


def test_negative_dimensions_named():
    gt, dt = build_case("50 frames x (1 GT + perfect det)")
    dt[7]["dimensions"] = dt[7]["dimensions"] * -1
    with pytest.raises(KittiEvalInputError, match=r"dt frame 7 row 0: negative dimensions") as err:
        evaluate(gt, dt)
    assert (err.value.side, err.value.frame, err.value.row) == ("dt", 7, 0)


def test_dontcare_rows_may_carry_negative_dimensions():
    gt, dt = build_case("100 TP + 100 high-score FP inside DontCare")
    assert (gt[0]["dimensions"][1] < 0).all()
    evaluate(gt, dt)


def test_parse_key():
    assert parse_key("Car_3d/moderate_R40") == (0, 1, "3d", "R40")
    assert parse_key("Pedestrian_image/easy_AP11") == (1, 0, "bbox", "AP11")
    with pytest.raises(ValueError, match="bad KITTI metric key"):
        parse_key("Car_3d_moderate")


def test_evaluator_ap_matches_result(set_a):
    ev = KittiEvaluator(*set_a, classes=("Car",))
    a11, a40 = ev.ap(0, 1, "3d")
    assert a40 == pytest.approx(30.659085340767657, abs=TOL)
    assert a11 == pytest.approx(31.5261, abs=1e-4)


# ----- cross-check against a literal loop port on adversarial random frames -----------------------
def random_frames(seed, n_frames=40):
    """Crowded frames: overlapping GTs of all classes, duplicate / shifted / tiny detections, score
    ties (one decimal), Van and Person_sitting neighbours, DontCare regions, truncation/occlusion
    at the difficulty limits."""
    rng = np.random.default_rng(seed)
    names = np.array(["Car", "Van", "Pedestrian", "Person_sitting", "Cyclist", "Truck"])
    dims = {"Car": (3.9, 1.5, 1.6), "Van": (5.0, 2.1, 1.9), "Pedestrian": (0.8, 1.7, 0.6),
            "Person_sitting": (0.8, 1.2, 0.6), "Cyclist": (1.8, 1.7, 0.6), "Truck": (10.0, 3.2, 2.5)}

    def rows(kind, n, centre):
        cls = rng.choice(names, n, p=[0.45, 0.1, 0.2, 0.05, 0.15, 0.05])
        lhw = np.array([dims[c] for c in cls]).reshape(n, 3) * rng.uniform(0.9, 1.1, (n, 3))
        loc = centre + rng.normal(0, 1.2, (n, 3)) * [1, 0.05, 1]
        z = np.maximum(loc[:, 2], 4.0)
        height = 720 * lhw[:, 1] / z * rng.choice([1.0, 0.5, 0.25], n, p=[0.8, 0.1, 0.1])
        u = 620 + 720 * loc[:, 0] / z
        bbox = np.column_stack([u - 300 * lhw[:, 0] / z, 180 - height, u + 300 * lhw[:, 0] / z, 180 + 0 * z])
        return {"name": cls, "truncated": rng.choice([0.0, 0.15, 0.3, 0.5, 0.7], n),
                "occluded": rng.choice(4, n), "alpha": rng.uniform(-np.pi, np.pi, n), "bbox": bbox,
                "dimensions": lhw, "location": np.column_stack([loc[:, 0], loc[:, 1], z]),
                "rotation_y": rng.normal(0, 0.3, n), "score": np.round(rng.random(n), 1) if kind == "dt"
                else np.zeros(n)}

    gts, dts = [], []
    for _ in range(n_frames):
        centre = np.array([rng.uniform(-4, 4), 1.6, rng.uniform(8, 25)])
        g = rows("gt", rng.integers(0, 7), centre)
        k = len(g["name"])
        d = {key: np.array(v, copy=True) for key, v in g.items()}
        pick = rng.integers(0, max(k, 1), rng.integers(0, 2 * k + 1)) if k else np.zeros(0, int)
        d = {key: v[pick] for key, v in d.items()}
        m = len(pick)
        d["location"] = d["location"] + rng.normal(0, 0.1, (m, 3)) * [1, 0.1, 1]
        d["dimensions"] = d["dimensions"] * rng.uniform(0.9, 1.1, (m, 3))
        d["rotation_y"] = d["rotation_y"] + rng.normal(0, 0.2, m)
        d["bbox"] = d["bbox"] + rng.normal(0, 4, (m, 4))
        d["alpha"] = d["alpha"] + rng.normal(0, 0.3, m)
        d["name"] = np.where(rng.random(m) < 0.15, rng.choice(names, m), d["name"])
        d["score"] = np.round(rng.random(m), 1)
        extra = rows("dt", rng.integers(0, 4), centre)
        d = {key: np.concatenate([d[key], extra[key]]) for key in d}
        if rng.random() < 0.5:
            u, v = rng.uniform(300, 900), rng.uniform(100, 200)
            dc = {"name": np.array(["DontCare"]), "truncated": np.array([-1.0]), "occluded": np.array([-1]),
                  "alpha": np.array([-10.0]), "bbox": np.array([[u, v, u + 150, v + 80]]),
                  "dimensions": -np.ones((1, 3)), "location": np.full((1, 3), -1000.0),
                  "rotation_y": np.array([-10.0]), "score": np.zeros(1)}
            g = {key: np.concatenate([g[key], dc[key]]) for key in g}
        gts.append(g)
        dts.append(d)
    return gts, dts


@pytest.mark.parametrize("seed", [1, 2])
def test_matches_literal_loop_port_on_adversarial_frames(seed):
    from _kitti_loop_reference import loop_reference_result

    classes = ("Car", "Pedestrian", "Cyclist")
    gt, dt = random_frames(seed)
    expected = loop_reference_result(gt, dt, classes)
    got = evaluate_full(gt, dt, classes)
    assert sum(len(a["name"]) for a in dt) > 80
    for metric in ("bbox", "bev", "3d", "aos"):
        np.testing.assert_allclose(got.ap_r40[metric], expected[metric], atol=1e-9, err_msg=metric)
    assert (expected["3d"] > 0).sum() >= 10  # the cases exercise real matches, not only zeros


def test_thresholds_match_literal_loop_with_ties():
    from _kitti_loop_reference import thresholds_loop

    rng = np.random.default_rng(3)
    for n_tp, n_gt in [(5, 7), (40, 40), (77, 123), (300, 1000), (999, 1000)]:
        scores = np.round(rng.random(n_tp), 2)
        assert list(get_thresholds(scores, n_gt)) == thresholds_loop(list(scores), n_gt)
