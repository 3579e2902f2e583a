"""Geometric corruptions (bfr.corrupt.geometric): shear / scale / rotation of the objects' points
(boxes follow) and spatial misalignment of the LiDAR -> camera extrinsic (3D_Corruptions_AD
``bbox_util.py`` / ``spatial_alignment_noise``)."""
from __future__ import annotations

import numpy as np
import pytest
from _corrupt_frames import apply_pure, first_box, kitti_frame, nuscenes_frame, synthetic_frame

from bfr.corrupt import apply, info, names
from bfr.corrupt.geometric import tps_apply, tps_fit, warp_objects
from bfr.data import points_in_boxes

GEOMETRIC = ["shear", "scale", "rotation"]


def _to_box_frame(xyz, box):
    """(n, 3) LiDAR points -> metres in the box frame (x along the heading), origin at the centre."""
    s = xyz.astype(np.float64) - box[:3]
    c, n = np.cos(box[6]), np.sin(box[6])
    return np.stack([s[:, 0] * c + s[:, 1] * n, s[:, 1] * c - s[:, 0] * n, s[:, 2]], axis=1)


def test_suite_membership():
    assert set(names("kitti-c-extra")) >= set(GEOMETRIC + ["spatial_misalignment"])
    assert not set(names("kitti-c")) & set(GEOMETRIC + ["spatial_misalignment"])
    assert info("spatial_misalignment").modality == "calibration"
    assert all(info(n).modality == "both" for n in GEOMETRIC)


@pytest.mark.parametrize("name", GEOMETRIC)
def test_contract(name):
    frame = synthetic_frame()
    out = apply_pure(frame, name, 5, seed=0)
    # the LiDAR half draws from its own stream: the same with or without images
    assert apply(frame.replace(images={}), name, 5, seed=0).points.tobytes() == out.points.tobytes()
    assert apply(frame, name, 5, seed=1).points.tobytes() != out.points.tobytes()
    first = first_box(frame.points, frame.boxes)
    moved = np.any(out.points != frame.points, axis=1)
    assert moved[first >= 0].mean() > 0.99 and not moved[first < 0].any()
    assert np.array_equal(out.points[:, 3], frame.points[:, 3])
    # the corrupted objects stay inside their (updated) boxes
    inside = points_in_boxes(out.points[first >= 0, :3], out.boxes.tensor)
    assert inside[np.arange(inside.shape[0]), first[first >= 0]].mean() > 0.99
    assert apply(frame.replace(points=frame.points[:0]), name, 3, seed=0).points.shape == (0, 4)
    plain = synthetic_frame(with_boxes=False)
    assert np.array_equal(apply(plain, name, 3, seed=0).points, plain.points)


def test_rotation_is_a_rigid_turn_about_each_box_centre():
    frame = kitti_frame("000008")
    first = first_box(frame.points, frame.boxes)
    for s, c in enumerate((1, 3, 5, 7, 9), start=1):
        out = apply(frame, "rotation", s, seed=s)
        old, new = frame.boxes.tensor.astype(np.float64), out.boxes.tensor.astype(np.float64)
        np.testing.assert_array_equal(new[:, :6], old[:, :6])
        beta = (new[:, 6] - old[:, 6] + np.pi) % (2 * np.pi) - np.pi
        assert np.all((np.abs(np.degrees(beta)) >= c - 1 - 1e-4) & (np.abs(np.degrees(beta)) <= c + 1 + 1e-4))
        for b in range(len(old)):
            rows = first == b
            rel = frame.points[rows, :2].astype(np.float64) - old[b, :2]
            rot = np.array([[np.cos(beta[b]), -np.sin(beta[b])], [np.sin(beta[b]), np.cos(beta[b])]])
            np.testing.assert_allclose(out.points[rows, :2], rel @ rot.T + old[b, :2], atol=2e-4)
            np.testing.assert_array_equal(out.points[rows, 2], frame.points[rows, 2])


def test_scale_stretches_one_box_axis():
    frame = synthetic_frame()
    first = first_box(frame.points, frame.boxes)
    for s, c in enumerate((0.04, 0.08, 0.12, 0.16, 0.20), start=1):
        out = apply(frame, "scale", s, seed=s)
        old, new = frame.boxes.tensor.astype(np.float64), out.boxes.tensor.astype(np.float64)
        for b in range(len(old)):
            ratio = new[b, 3:6] / old[b, 3:6]
            axis = int(np.argmax(np.abs(ratio - 1)))
            assert abs(abs(ratio[axis] - 1) - c) < 1e-5
            assert np.allclose(np.delete(ratio, axis), 1)
            before = _to_box_frame(frame.points[first == b, :3], old[b])
            after = _to_box_frame(out.points[first == b, :3], old[b])
            expected = before.copy()
            expected[:, axis] *= ratio[axis]
            if axis == 2:  # the bottom (z = -h/2) stays where it was
                expected[:, 2] += (ratio[2] - 1) * old[b, 5] / 2
                assert abs(new[b, 2] - new[b, 5] / 2 - (old[b, 2] - old[b, 5] / 2)) < 1e-5
            np.testing.assert_allclose(after, expected, atol=2e-4)


def test_shear_displacement_grows_and_boxes_stay():
    frame = synthetic_frame(per_box=1000)
    first = first_box(frame.points, frame.boxes)
    means = []
    for s in range(1, 6):
        out = apply(frame, "shear", s, seed=0)
        np.testing.assert_array_equal(out.boxes.tensor, frame.boxes.tensor)
        means.append(np.linalg.norm(out.points[first >= 0, :3] - frame.points[first >= 0, :3], axis=1).mean())
        # the clamp puts every point back into its box (up to float32 rounding at the faces)
        grown = frame.boxes.tensor.copy()
        grown[:, 3:6] += 2e-4
        assert points_in_boxes(out.points[first >= 0, :3], grown).any(axis=1).all()
    assert np.all(np.diff(means) > 0)


def test_tps_interpolates_and_reproduces_affine_maps():
    rng = np.random.default_rng(0)
    src = rng.uniform(0, 1, (12, 2))
    dst = src + rng.normal(0, 0.05, (12, 2))
    w, a = tps_fit(src, dst)
    np.testing.assert_allclose(tps_apply(src, w, a, src), dst, atol=1e-9)
    affine = np.array([[1.1, 0.2], [-0.3, 0.9]])
    w, a = tps_fit(src, src @ affine + [0.5, -2.0])
    xy = rng.uniform(-1, 2, (50, 2))
    np.testing.assert_allclose(tps_apply(src, w, a, xy), xy @ affine + [0.5, -2.0], atol=1e-8)
    np.testing.assert_allclose(w, 0, atol=1e-9)


def test_camera_warp_identity_and_locality():
    frame = kitti_frame("000008")
    image = frame.images["image_2"]
    same = warp_objects(frame, np.tile(np.eye(3), (len(frame.boxes), 1, 1)))
    assert same["image_2"].tobytes() == image.tobytes()
    # changes stay near the objects: within each projected 2D box grown by 75 % of its size per side
    near = np.zeros(image.shape[:2], dtype=bool)
    for x1, y1, x2, y2 in frame.boxes.project_to_image(frame.calib, image.shape):
        gx, gy = 0.75 * (x2 - x1), 0.75 * (y2 - y1)
        near[max(int(y1 - gy), 0):int(y2 + gy) + 1, max(int(x1 - gx), 0):int(x2 + gx) + 1] = True
    for name in GEOMETRIC:
        change = []
        for s in (1, 5):
            outs = [apply(frame, name, s, seed=k).images["image_2"] for k in range(3)]
            for out in outs:
                diff = np.any(out != image, axis=2)
                assert diff.any() and not diff[~near].any()
            change.append(np.mean([np.abs(o.astype(int) - image).mean() for o in outs]))
        assert change[0] < change[1], name


def test_spatial_misalignment_kitti_perturbs_only_the_extrinsic():
    frame = kitti_frame("000008")
    ref = frame.calib.Tr_velo_to_cam
    shifts = []
    for s, (st, sr) in enumerate(zip((0.04, 0.08, 0.12, 0.16, 0.20), (0.004, 0.008, 0.012, 0.016, 0.020)), start=1):
        draws = np.stack([apply(frame, "spatial_misalignment", s, seed=k).calib.Tr_velo_to_cam - ref
                          for k in range(300)])
        assert abs(draws[:, :, :3].std() - sr) < 0.1 * sr
        assert abs(draws[:, :, 3].std() - st) < 0.1 * st
        out = apply(frame, "spatial_misalignment", s, seed=0)
        assert out.points.tobytes() == frame.points.tobytes()
        assert out.images["image_2"].tobytes() == frame.images["image_2"].tobytes()
        np.testing.assert_array_equal(out.calib.P2, frame.calib.P2)
        np.testing.assert_array_equal(out.calib.R0_rect, frame.calib.R0_rect)
        uv0, _ = frame.calib.lidar_to_img(frame.points[::20])
        uv = [apply(frame, "spatial_misalignment", s, seed=k).calib.lidar_to_img(frame.points[::20])[0]
              for k in range(30)]
        shifts.append(np.mean([np.median(np.linalg.norm(u - uv0, axis=1)) for u in uv]))
    assert np.all(np.diff(shifts) > 0)


def test_spatial_misalignment_nuscenes_each_camera():
    frame = nuscenes_frame()
    out = apply(frame, "spatial_misalignment", 3, seed=0)
    deltas = []
    for name, cam in frame.calib.cameras.items():
        new = out.calib.cameras[name]
        np.testing.assert_array_equal(new.cam2img, cam.cam2img)
        np.testing.assert_array_equal(new.lidar2cam[3], cam.lidar2cam[3])
        deltas.append((new.lidar2cam - cam.lidar2cam)[:3].ravel())
    assert all(np.any(d != 0) for d in deltas)
    assert len({d.tobytes() for d in deltas}) == len(deltas)  # independent draws per camera
    assert out.points.tobytes() == frame.points.tobytes()


def test_spatial_misalignment_needs_a_calibration():
    with pytest.raises(ValueError, match="KittiCalib or NuScenesCalib"):
        apply(synthetic_frame().replace(calib=None), "spatial_misalignment", 1, seed=0)


def test_camera_warp_on_nuscenes_front_camera():
    frame = nuscenes_frame()
    out = apply(frame, "rotation", 3, seed=0)
    assert np.any(out.images["CAM_FRONT"] != frame.images["CAM_FRONT"])
    np.testing.assert_array_equal(out.points[:, 3:], frame.points[:, 3:])
