"""Object-level corruptions (bfr.corrupt.objects): moving object and the five local corruptions.

Each must really change the points inside the boxes (the reference silently did nothing;
docs/reference-implementations.md, 'Object-level corruptions: the intended behaviour') and nothing
outside them; counts follow the formulas of 3D_Corruptions_AD ``moving_noise_bbox`` and the ``*_bbox``
local corruptions."""
from __future__ import annotations

import numpy as np
import pytest
from _corrupt_frames import apply_pure, first_box, kitti_frame, nuscenes_frame, same_rows, synthetic_frame

from bfr.corrupt import apply, info, names
from bfr.data import Boxes3D

OBJECT_ENTRIES = ["moving_object", "local_density", "local_cutout", "local_gaussian", "local_uniform", "local_impulse"]
DROP_FRACTION = {"local_density": (0.1, 0.2, 0.3, 0.4, 0.5), "local_cutout": (0.3, 0.4, 0.5, 0.6, 0.7)}


def _in_box_counts(points, boxes):
    """(M,) points per box, each point counted for its first box (independent of the code under test)."""
    first = first_box(points, boxes)
    return np.bincount(first[first >= 0], minlength=len(boxes)), first


def test_suite_membership():
    for name in OBJECT_ENTRIES:
        assert name in names("kitti-c") and name in names("nuscenes-c")
    assert info("moving_object").modality == "both"
    assert all(info(n).modality == "lidar" for n in OBJECT_ENTRIES[1:])


@pytest.mark.parametrize("name", OBJECT_ENTRIES)
def test_contract(name):
    frame = synthetic_frame()
    out = apply_pure(frame, name, 5, seed=1)
    if name != "moving_object":
        assert out.images["image_2"].tobytes() == frame.images["image_2"].tobytes()
        assert apply(frame, name, 5, seed=2).points.tobytes() != out.points.tobytes()
    # background points (outside every box) are untouched and keep their order
    _, first = _in_box_counts(frame.points, frame.boxes)
    outside = frame.points[first < 0]
    assert np.array_equal(out.points[same_rows(outside, out.points)], outside)
    assert np.array_equal(out.boxes.tensor, frame.boxes.tensor)
    empty = apply(frame.replace(points=frame.points[:0]), name, 3, seed=0)
    assert empty.points.shape == (0, 4)
    plain = synthetic_frame(with_boxes=False)
    no_boxes = apply(plain, name, 3, seed=0)
    assert np.array_equal(no_boxes.points, plain.points)
    assert no_boxes.images["image_2"].tobytes() == plain.images["image_2"].tobytes()


@pytest.mark.parametrize("name", ["local_density", "local_cutout"])
@pytest.mark.parametrize("frame_of", [lambda: kitti_frame("000008"), lambda: synthetic_frame(), nuscenes_frame])
def test_local_removal_counts_per_box(name, frame_of):
    frame = frame_of()
    counts, _ = _in_box_counts(frame.points, frame.boxes)
    assert counts.sum() > 0
    removed_totals = []
    for s, f in enumerate(DROP_FRACTION[name], start=1):
        out = apply(frame, name, s, seed=0).points
        after, _ = _in_box_counts(out, frame.boxes)
        np.testing.assert_array_equal(counts - after, np.floor(counts * f).astype(int))
        assert same_rows(frame.points, out).all()  # nothing moved, only removed
        removed_totals.append(len(frame.points) - len(out))
    assert np.all(np.diff(removed_totals) > 0)


def test_local_cutout_removes_one_nearest_neighbour_cluster():
    frame = synthetic_frame(per_box=120)
    out = apply(frame, "local_cutout", 3, seed=5).points
    _, first = _in_box_counts(frame.points, frame.boxes)
    removed = ~same_rows(out, frame.points)
    for b in range(len(frame.boxes)):
        xyz = frame.points[first == b, :3].astype(np.float64)
        gone = removed[first == b]
        assert gone.sum() == int(0.5 * len(xyz))
        # some removed point is the seed: all removed points are at least as close to it as any kept one
        dist = np.linalg.norm(xyz[gone][:, None] - xyz[None], axis=2)  # (removed, all)
        ok = [d[gone].max() <= d[~gone].min() for d in dist]
        assert any(ok)


@pytest.mark.parametrize("name, std_of", [("local_gaussian", lambda c: c), ("local_uniform", lambda c: c / np.sqrt(3))])
def test_local_noise_only_inside_and_grows(name, std_of):
    frame = synthetic_frame(per_box=2000)
    _, first = _in_box_counts(frame.points, frame.boxes)
    stds = []
    for s, c in enumerate((0.02, 0.04, 0.06, 0.08, 0.10), start=1):
        d = apply(frame, name, s, seed=0).points.astype(np.float64) - frame.points
        moved = np.any(d != 0, axis=1)
        assert np.array_equal(moved, first >= 0)  # every in-box point, nothing else
        assert abs(d[moved].std() - std_of(c)) < 0.05 * std_of(c)
        stds.append(d[moved].std())
    assert np.all(np.diff(stds) > 0)


def test_local_impulse_counts_per_box():
    frame = kitti_frame("000008")
    counts, first = _in_box_counts(frame.points, frame.boxes)
    for s, div in enumerate((30, 25, 20, 15, 10), start=1):
        out = apply(frame, "local_impulse", s, seed=0).points
        moved = np.any(out != frame.points, axis=1)
        assert not moved[first < 0].any()
        np.testing.assert_array_equal(np.bincount(first[moved], minlength=len(counts)), counts // div)
        np.testing.assert_allclose(np.abs(out[moved] - frame.points[moved]), 0.1, atol=2e-6)


def _line_object_frame(forward_axis):
    """Ten points at forward coordinates 0..9 inside one box (and one point outside it)."""
    axis = 0 if forward_axis == "x" else 1
    pts = np.zeros((11, 4), dtype=np.float32)
    pts[:10, axis] = np.arange(10) + 20.0
    pts[10, axis] = 40.0
    box = [0.0, 0.0, 0.0, 0.0, 0.0, 2.0, 0.0]
    box[axis] = 24.5
    box[3], box[4] = (10.0, 1.0) if axis == 0 else (1.0, 10.0)
    base = synthetic_frame(with_boxes=False)
    return base.replace(points=pts, boxes=Boxes3D([box]), meta={"forward_axis": forward_axis}), axis


@pytest.mark.parametrize("forward_axis", ["x", "y"])
def test_moving_object_shift_by_thirds(forward_axis):
    frame, axis = _line_object_frame(forward_axis)
    for s, c in enumerate((0.2, 0.4, 0.6, 0.8, 1.0), start=1):
        out = apply(frame, "moving_object", s, seed=0).points
        # f_min = 20, third = 3: f = 20 stays, 20 < f <= 23 moves by c / 2, beyond by c (moving_noise_bbox)
        expected = frame.points.copy()
        expected[1:4, axis] += c / 2
        expected[4:10, axis] += c
        np.testing.assert_allclose(out, expected, atol=1e-5)


def test_moving_object_blurs_only_inside_projected_boxes():
    frame = kitti_frame("000008")
    image = frame.images["image_2"]
    rect = np.zeros(image.shape[:2], dtype=bool)  # union of the boxes' projected 2D rectangles
    for x1, y1, x2, y2 in frame.boxes.project_to_image(frame.calib, image.shape).astype(int):
        rect[y1:y2 + 1, x1:x2 + 1] = True
    changes = []
    for s in (1, 3, 5):
        out = apply(frame, "moving_object", s, seed=0)
        diff = np.any(out.images["image_2"] != image, axis=2)
        assert diff.any() and not diff[~rect].any()
        changes.append(np.abs(out.images["image_2"].astype(int) - image).mean())
        moved = np.any(out.points != frame.points, axis=1)
        counts, first = _in_box_counts(frame.points, frame.boxes)
        assert moved.sum() > 0 and not moved[first < 0].any()
    assert changes[0] < changes[1] < changes[2]


def test_moving_object_nuscenes_front_camera():
    frame = nuscenes_frame()
    out = apply(frame, "moving_object", 5, seed=0)
    assert np.any(out.images["CAM_FRONT"] != frame.images["CAM_FRONT"])
    d = out.points - frame.points
    assert np.all(d[:, [0, 2, 3, 4]] == 0) and np.any(d[:, 1] > 0)  # along +y, nuScenes forward


@pytest.mark.parametrize("name", ["moving_object", "rotation"])
def test_camera_half_without_calibration_is_an_error(name):
    with pytest.raises(ValueError, match="needs frame.calib"):
        apply(synthetic_frame().replace(calib=None), name, 1, seed=0)
    lidar_only = synthetic_frame().replace(calib=None, images={})
    assert apply(lidar_only, name, 1, seed=0).points.shape == lidar_only.points.shape


def test_moving_object_side_camera_blurs_horizontally_inside_boxes():
    from _corrupt_frames import FIXTURES

    from bfr.data.nuscenes import read_sample_info

    full = read_sample_info(FIXTURES / "nuscenes" / "sample_info.json")
    side = max(("CAM_FRONT_LEFT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK_RIGHT"),
               key=lambda cam: np.count_nonzero(full.calib.fov_mask(full.boxes.center, cam, full.images[cam].shape)))
    frame = full.replace(images={side: full.images[side]})
    image = frame.images[side]
    out = apply(frame, "moving_object", 5, seed=0).images[side]
    diff = np.any(out != image, axis=2)
    assert diff.any()
    # a horizontal line blur only mixes pixels of the same row: a row without changes keeps its pixels,
    # and changed pixels are inside the projected 2D extent of some box in front of the camera
    uv, depth = full.calib.lidar_to_img(full.boxes.corners().reshape(-1, 3), side)
    uv, ok = uv.reshape(-1, 8, 2), (depth > 0).reshape(-1, 8)
    rows = np.zeros(image.shape[0], dtype=bool)
    for b in range(len(uv)):
        if ok[b].sum() >= 3:
            v = uv[b][ok[b], 1]
            rows[max(int(np.floor(v.min())), 0):max(int(np.ceil(v.max())) + 1, 0)] = True
    assert not diff[~rows].any()


def test_grid_preselection_is_exact():
    """``in_box_index`` (grid pre-selection + exact test) equals the plain all-pairs ``points_in_boxes``."""
    from bfr.corrupt.lidar import in_box_index

    g = np.random.default_rng(3)
    points = np.c_[g.uniform(-40, 40, (20000, 2)), g.uniform(-3, 3, 20000), g.uniform(0, 1, 20000)].astype(np.float32)
    boxes = np.c_[g.uniform(-35, 35, (30, 2)), g.uniform(-1, 1, 30), g.uniform(0.3, 12, (30, 3)),
                  g.uniform(-np.pi, np.pi, 30)]
    for bx in (boxes, np.vstack([boxes, [[4000.0, 4000.0, 0, 2, 2, 2, 0]]])):  # far box: grid too big, no pre-selection
        assert np.array_equal(in_box_index(points, bx), first_box(points, bx))
    assert (first_box(points, boxes) >= 0).sum() > 1000
