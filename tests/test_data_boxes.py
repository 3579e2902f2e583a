"""Boxes3D, corners, points_in_boxes and KITTI camera-box conversions.

References: hand-computed geometry, and the real KITTI frame 000008 (its label file is the
independent reference for the 2D boxes and alpha)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from bfr.data.boxes import Boxes3D, box_corners, points_in_boxes
from bfr.data.calib import KittiCalib
from bfr.data.kitti import boxes_to_annos, format_label, read_calib, read_label, select_annos


def simple_calib(tz: float = 0.0) -> KittiCalib:
    """R0 = I, velodyne (x fwd, y left, z up) -> camera (x right, y down, z fwd), f = 100, c = (50, 40)."""
    tr = np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0]], dtype=float)
    p2 = np.array([[100, 0, 50, 0], [0, 100, 40, 0], [0, 0, 1, tz]], dtype=float)
    eye34 = np.eye(3, 4)
    return KittiCalib(P0=eye34, P1=eye34, P2=p2, P3=eye34, R0_rect=np.eye(3), Tr_velo_to_cam=tr,
                      Tr_imu_to_velo=eye34)


def test_boxes3d_container():
    boxes = Boxes3D([[1, 2, 3, 4, 2, 6, 0], [0, 0, 0, 1, 1, 1, 0.5]])
    assert len(boxes) == 2 and boxes.tensor.dtype == np.float32
    assert len(boxes[0]) == 1 and boxes[0].tensor.shape == (1, 7)
    assert len(boxes[np.array([False, True])]) == 1
    assert np.allclose(boxes[1].yaw, 0.5)
    assert len(Boxes3D(np.zeros((0, 7)))) == 0 and len(Boxes3D([])) == 0
    assert np.array_equal(Boxes3D(torch.ones(3, 7)).tensor, np.ones((3, 7), np.float32))
    with pytest.raises(ValueError, match=r"\(M, 7\)"):
        Boxes3D(np.zeros((2, 6)))


def test_corners_axis_aligned_and_rotated():
    corners = Boxes3D([[1, 2, 3, 4, 2, 6, 0]]).corners()[0]
    # x in {-1, 3}, y in {1, 3}, z in {0, 6}; 0-3 bottom, 4-7 top, corner 0 at (+l/2, +w/2).
    assert np.allclose(corners[0], [3, 3, 0]) and np.allclose(corners[4], [3, 3, 6])
    assert np.allclose(corners[2], [-1, 1, 0]) and np.allclose(corners[6], [-1, 1, 6])
    assert set(np.round(corners[:, 0], 6)) == {-1, 3} and set(np.round(corners[:4, 2], 6)) == {0}
    # yaw = pi/2 turns the local (+2, +1) corner offset into (-1, +2).
    rotated = box_corners(np.array([[1, 2, 3, 4, 2, 6, np.pi / 2]]))[0]
    assert np.allclose(rotated[0], [0, 4, 0], atol=1e-6)


def test_points_in_boxes_analytic():
    # Length 4 along +y (yaw = pi/2), width 2, height 2, geometric centre at z = 5.
    box = np.array([[0, 0, 5, 4, 2, 2, np.pi / 2]])
    pts = np.array([
        [0, 1.9, 5], [0.9, 0, 5], [1.1, 0, 5], [0, 2.1, 5],  # along / across the heading
        [0, 0, 6.0], [0, 0, 6.01], [0, 0, 4.05], [0, 0, 3.9],  # closed top; below the bottom
        [1.9, 0, 5],  # inside if the heading were ignored, outside here
    ], dtype=np.float32)
    expected = [True, True, False, False, True, False, True, False, False]
    got = points_in_boxes(pts, box)
    assert got.shape == (9, 1) and got[:, 0].tolist() == expected
    got_torch = points_in_boxes(torch.from_numpy(pts), torch.from_numpy(box))
    assert isinstance(got_torch, torch.Tensor) and got_torch[:, 0].tolist() == expected
    assert points_in_boxes(np.zeros((0, 3)), box).shape == (0, 1)
    assert points_in_boxes(pts, np.zeros((0, 7))).shape == (9, 0)


def test_from_kitti_camera_hand_computed():
    calib = simple_calib()
    # Bottom centre (2, 1.5, 10) in the camera = lidar (10, -2, -1.5); centre z + h/2.
    boxes = Boxes3D.from_kitti_camera([[4.0, 1.5, 2.0]], [[2.0, 1.5, 10.0]], [0.0], calib)
    assert np.allclose(boxes.tensor, [[10, -2, -0.75, 4, 2, 1.5, -np.pi / 2]], atol=1e-6)
    dims, loc, rot_y = boxes.to_kitti_camera(calib)
    assert np.allclose(dims, [[4, 1.5, 2]]) and np.allclose(loc, [[2, 1.5, 10]], atol=1e-6)
    assert np.allclose(rot_y, [0.0], atol=1e-6)
    # Projected 2D box: camera x in [0, 4], y in [0, 1.5], z in [9, 11] (ry = 0: length along camera x).
    box2d = boxes.project_to_image(calib)[0]
    assert np.allclose(box2d, [50, 40, 50 + 100 * 4 / 9, 40 + 100 * 1.5 / 9], atol=1e-4)
    # P2[2, 3] = 0.5 makes w' = z + 0.5 but leaves the 2D box unchanged: it divides by the rectified z
    # (OpenPCDet's convention); dividing by w' would shrink it towards the principal point.
    shifted = Boxes3D.from_kitti_camera([[4.0, 1.5, 2.0]], [[2.0, 1.5, 10.0]], [0.0], simple_calib(tz=0.5))
    assert np.allclose(shifted.project_to_image(simple_calib(tz=0.5))[0], box2d, atol=1e-4)


@pytest.fixture(scope="module")
def frame8(kitti_fixture_root):
    training = kitti_fixture_root / "training"
    calib = read_calib(training / "calib" / "000008.txt")
    annos = read_label(training / "label_2" / "000008.txt")
    cars = select_annos(annos, annos["name"] == "Car")
    boxes = Boxes3D.from_kitti_camera(cars["dimensions"], cars["location"], cars["rotation_y"], calib)
    return calib, annos, cars, boxes


def test_000008_projected_boxes_match_label_2d_boxes(frame8):
    """The six Cars' 3D boxes, projected with P2 (min / max of the corners, clipped to the image),
    land within 1 px of the annotated 2D boxes: the 2D boxes were drawn on the image and the 3D boxes
    fitted to the LiDAR; the label file rounds 3D values to 1 cm / 0.01 rad, which alone moves a
    corner by up to ~1 px at 4 m."""
    calib, _, cars, boxes = frame8
    assert len(boxes) == 6
    projected = boxes.project_to_image(calib, image_shape=(375, 1242))
    diff = np.abs(projected - cars["bbox"])
    assert diff.max() < 1.0, diff
    ix = np.clip(np.minimum(projected[:, 2:], cars["bbox"][:, 2:]) - np.maximum(projected[:, :2], cars["bbox"][:, :2]),
                 0, None)
    inter = ix[:, 0] * ix[:, 1]
    area = lambda b: (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])  # noqa: E731
    iou = inter / (area(projected) + area(cars["bbox"]) - inter)
    assert iou.min() > 0.98
    # The truncated first car (truncation 0.88) reaches past the left image border: clipped to 0.
    assert projected[0, 0] == 0.0 and boxes.project_to_image(calib)[0, 0] < 0


def test_000008_alpha_matches_label(frame8):
    calib, _, cars, boxes = frame8
    assert np.abs(boxes.alpha(calib) - cars["alpha"]).max() <= 0.011  # labels hold 2 decimals


def test_000008_points_fall_in_boxes(frame8, kitti_fixture_root):
    _, _, _, boxes = frame8
    points = np.fromfile(kitti_fixture_root / "training" / "velodyne" / "000008.bin", np.float32).reshape(-1, 4)
    inside = points_in_boxes(points, boxes)
    assert inside.shape == (len(points), 6)
    counts = inside.sum(axis=0)
    assert (counts > 20).all()  # every labelled car is hit by the LiDAR
    # The nearest cars (4 m, 8 m) gather far more points than the one at 33 m.
    assert counts[1] > counts[4] * 10 and counts[0] > counts[4] * 10
    assert np.array_equal(points_in_boxes(torch.from_numpy(points), boxes).numpy(), inside)


def test_labels_boxes_labels_round_trip(frame8, kitti_fixture_root):
    """label file -> Boxes3D -> annos -> label text reproduces the Car lines byte for byte."""
    calib, annos, cars, boxes = frame8
    back = boxes_to_annos(boxes, cars["name"], calib, truncated=cars["truncated"],
                          occluded=cars["occluded"], alpha=cars["alpha"], bbox=cars["bbox"])
    text = (kitti_fixture_root / "training" / "label_2" / "000008.txt").read_text()
    car_lines = "".join(line for line in text.splitlines(keepends=True) if line.startswith("Car"))
    assert format_label(back) == car_lines
