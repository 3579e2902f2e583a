"""MultiCorrupt suite (bfr.corrupt.multicorrupt): ten corruptions at three levels
(ika-rwth-aachen/MultiCorrupt ``converter/lidar.py``, ``converter/img.py``).

Expected values are the reference's parameters written out here (ring sets, kept fractions, the
reference's rotation matrices, probabilities)."""
from __future__ import annotations

import numpy as np
import pytest
from _corrupt_frames import apply_pure, kitti_frame, nuscenes_frame, same_rows, synthetic_frame

from bfr.corrupt import apply, info, names

MC = ["mc_beams_reducing", "mc_points_reducing", "mc_snow", "mc_fog", "mc_motion_blur", "mc_brightness",
      "mc_dark", "mc_missing_camera", "mc_spatial_misalignment", "mc_temporal_misalignment"]
MODALITY = {"mc_beams_reducing": "lidar", "mc_points_reducing": "lidar", "mc_spatial_misalignment": "lidar",
            "mc_brightness": "camera", "mc_dark": "camera", "mc_missing_camera": "camera"}


def _with_prev(frame, prev):
    return frame.replace(meta={**frame.meta, "prev_frame": prev})


def test_suite_has_ten_modes_at_three_levels():
    assert sorted(names("multicorrupt")) == sorted(MC)
    for name in MC:
        assert sorted(info(name).severities) == [1, 2, 3]
        assert info(name).modality == MODALITY.get(name, "both")


@pytest.mark.parametrize("name", MC)
def test_contract(name):
    frame = _with_prev(synthetic_frame(), synthetic_frame(seed=9))
    out = apply_pure(frame, name, 3, seed=0)
    if MODALITY.get(name) == "camera":
        assert out.points.tobytes() == frame.points.tobytes()
    if MODALITY.get(name) == "lidar":
        assert out.images["image_2"].tobytes() == frame.images["image_2"].tobytes()
    empty = apply(frame.replace(points=frame.points[:0]), name, 1, seed=0)
    assert empty.points.shape[0] == 0 or name == "mc_temporal_misalignment"


def test_beams_reducing_keeps_exact_ring_sets():
    frame = nuscenes_frame()
    for s, rings in enumerate([range(1, 32, 2), range(1, 30, 4), (1, 9, 17, 25)], start=1):
        out = apply(frame, "mc_beams_reducing", s, seed=0).points
        assert set(np.unique(out[:, 4]).astype(int)) == set(rings)
        assert np.array_equal(out, frame.points[np.isin(frame.points[:, 4], list(rings))])


def test_points_reducing_keeps_the_fraction():
    frame = kitti_frame("000008")
    n = len(frame.points)
    for s, removed in enumerate((70, 80, 90), start=1):
        out = apply(frame, "mc_points_reducing", s, seed=0).points
        assert len(out) == round(n * (100 - removed) / 100)
        assert np.array_equal(frame.points[same_rows(out, frame.points)], out)  # order kept


def _reference_rotation(theta_deg):
    c, s = np.cos(np.radians(theta_deg)), np.sin(np.radians(theta_deg))
    rx = np.array([[1, 0, 0], [0, c, s], [0, -s, c]])
    ry = np.array([[c, 0, -s], [0, 1, 0], [s, 0, c]])
    rz = np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]])
    return rx @ ry @ rz


def test_spatial_misalignment_reference_transform_and_rate():
    frame = nuscenes_frame()
    for s, (p, theta) in enumerate([(0.2, 1.0), (0.4, 2.0), (0.6, 3.0)], start=1):
        hits = 0
        for seed in range(40):
            out = apply(frame, "mc_spatial_misalignment", s, seed=seed).points
            if np.array_equal(out, frame.points):
                continue
            hits += 1
            expected = frame.points[:, :3].astype(np.float64) @ _reference_rotation(theta).T + [2.0, 0.0, 0.0]
            np.testing.assert_allclose(out[:, :3], expected, atol=1e-3)
            np.testing.assert_array_equal(out[:, 3:], frame.points[:, 3:])
        assert abs(hits / 40 - p) < 0.25
    # KITTI (x forward, y left) is mapped to nuScenes axes (x right = -y, y forward = x) and back
    kitti = kitti_frame("000008")
    moved = next(o for o in (apply(kitti, "mc_spatial_misalignment", 3, seed=k) for k in range(20))
                 if not np.array_equal(o.points, kitti.points))
    xk, yk, zk = kitti.points[:, :3].astype(np.float64).T
    nu = np.stack([-yk, xk, zk], axis=1) @ _reference_rotation(3.0).T + [2.0, 0.0, 0.0]
    np.testing.assert_allclose(moved.points[:, :3], np.stack([nu[:, 1], -nu[:, 0], nu[:, 2]], axis=1), atol=1e-3)
    np.testing.assert_array_equal(moved.boxes.tensor, kitti.boxes.tensor)


def test_brightness_adds_to_hsv_value():
    frame = synthetic_frame()
    gray = frame.replace(images={"image_2": np.full((8, 8, 3), 100, np.uint8)})
    for s, delta in enumerate((0.5, 0.6, 0.7), start=1):
        out = apply(gray, "mc_brightness", s, seed=0).images["image_2"]
        assert np.all(out == int(min(100 / 255 + delta, 1.0) * 255))


def test_dark_darkens_and_adds_noise():
    frame = kitti_frame("000008")
    means = []
    for s, top in enumerate((0.60, 0.40, 0.30), start=1):
        img = apply(frame, "mc_dark", s, seed=0).images["image_2"]
        means.append(img.mean())
        assert np.percentile(img, 99) <= top * 255 + 40
    assert means[0] > means[1] > means[2] and means[0] < frame.images["image_2"].mean()


def test_missing_camera_rate():
    cams = {f"CAM_{i}": np.full((4, 4, 3), 200, np.uint8) for i in range(6)}
    frame = synthetic_frame().replace(images=cams)
    for s, p in enumerate((0.2, 0.4, 0.6), start=1):
        black = [not img.any() for seed in range(50)
                 for img in apply(frame, "mc_missing_camera", s, seed=seed).images.values()]
        assert abs(np.mean(black) - p) < 0.08  # 300 Bernoulli draws: sd <= 0.03


def test_motion_blur_offset_and_jitter():
    frame = synthetic_frame(n_background=40000)
    for s, v in enumerate((0.06, 0.10, 0.13), start=1):
        out = apply(frame, "mc_motion_blur", s, seed=0)
        d = out.points[:, :3].astype(np.float64) - frame.points[:, :3]
        jitter = d - np.median(d, axis=0)
        np.testing.assert_allclose(jitter.std(axis=0), np.array([0.15, 0.2, 0.12]) * v, rtol=0.08)
        assert np.abs(jitter).max() <= 3 * v + 1e-3 + np.abs(np.median(d, axis=0) - d.mean(axis=0)).max()
        assert out.images["image_2"].tobytes() != frame.images["image_2"].tobytes()
        # the LiDAR stream does not depend on the images
        no_images = apply(frame.replace(images={}), "mc_motion_blur", s, seed=0)
        assert no_images.points.tobytes() == out.points.tobytes()


def test_snow_and_fog_grow_with_level():
    frame = kitti_frame("000008")
    snow_change = [np.abs(apply(frame, "mc_snow", s, seed=0).images["image_2"].astype(int)
                          - frame.images["image_2"]).mean() for s in (1, 2, 3)]
    assert snow_change[0] < snow_change[1] < snow_change[2]
    assert len(apply(frame, "mc_snow", 3, seed=0).points) < len(frame.points)
    r0 = np.linalg.norm(frame.points[:, :3], axis=1)
    moved_closer = []
    for s in (1, 2, 3):
        out = apply(frame, "mc_fog", s, seed=0)
        r = np.linalg.norm(out.points[:, :3], axis=1)
        moved_closer.append(np.mean(r < r0 - 1.0))
        assert out.points[:, 3].mean() < frame.points[:, 3].mean()
        assert out.images["image_2"].tobytes() != frame.images["image_2"].tobytes()
    assert moved_closer[0] < moved_closer[2]


def test_temporal_misalignment_uses_the_previous_sample():
    frame = synthetic_frame()
    with pytest.raises(ValueError, match="prev_frame"):
        apply(frame, "mc_temporal_misalignment", 1, seed=0)
    first = apply(_with_prev(frame, None), "mc_temporal_misalignment", 3, seed=0)
    assert first.points.tobytes() == frame.points.tobytes()
    prev = synthetic_frame(seed=7)
    for s, p in enumerate((0.2, 0.4, 0.6), start=1):
        outs = [apply(_with_prev(frame, prev), "mc_temporal_misalignment", s, seed=k) for k in range(50)]
        stale_points = [o.points.tobytes() == prev.points.tobytes() for o in outs]
        stale_images = [o.images["image_2"].tobytes() == prev.images["image_2"].tobytes() for o in outs]
        assert all(st or o.points.tobytes() == frame.points.tobytes() for st, o in zip(stale_points, outs))
        assert abs(np.mean(stale_points) - p) < 0.2 and abs(np.mean(stale_images) - p) < 0.2
