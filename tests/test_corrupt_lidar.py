"""LiDAR corruptions (bfr.corrupt.lidar): KITTI-C sensor noise, nuScenes-C FOV lost and motion
compensation, nuScenes-R beam reduction / LiDAR drop / limited FOV / object failure.

Expected values come from the reference formulas (3D_Corruptions_AD ``LiDAR_corruptions.py``,
BEVFusion ``reduce_LiDAR_beams``, lidar-camera-robust-benchmark), written out here independently
of the code, and from the nuScenes fixture's ring channel."""
from __future__ import annotations

import numpy as np
import pytest
from _corrupt_frames import apply_pure, kitti_frame, nuscenes_frame, same_rows, synthetic_frame

from bfr.corrupt import apply, info, names
from bfr.corrupt.lidar import elevation_deg, estimate_beams
from bfr.data import points_in_boxes

LIDAR_ENTRIES = [
    "density", "cutout", "crosstalk", "gaussian_l", "uniform_l", "impulse_l", "fov_lost",
    "motion_compensation", "beam_reduction", "lidar_drop", "limited_fov", "object_failure",
]
#: Entries whose output does not depend on the generator.
DETERMINISTIC = {"fov_lost", "beam_reduction", "lidar_drop", "limited_fov"}


def test_suite_membership():
    kitti_c = names("kitti-c")
    for name in ["density", "cutout", "crosstalk", "gaussian_l", "uniform_l", "impulse_l"]:
        assert name in kitti_c and info(name).modality == "lidar"
    assert not {"fov_lost", "motion_compensation"} & set(kitti_c)
    assert {"fov_lost", "motion_compensation", "density"} <= set(names("nuscenes-c"))
    assert {"beam_reduction", "lidar_drop", "limited_fov", "object_failure"} <= set(names("nuscenes-r"))
    assert sorted(info("density").severities) == [1, 2, 3, 4, 5]


@pytest.mark.parametrize("name", LIDAR_ENTRIES)
def test_contract_images_seed_empty_noboxes(name):
    frame = synthetic_frame()
    severities = sorted(info(name).severities)
    out = apply_pure(frame, name, severities[-1], seed=3)
    assert out.images["image_2"].tobytes() == frame.images["image_2"].tobytes()
    assert out.points.dtype == np.float32 and out.points.shape[1] == 4
    if name not in DETERMINISTIC and name != "object_failure":
        assert apply(frame, name, severities[-1], seed=4).points.tobytes() != out.points.tobytes()
    empty = apply(frame.replace(points=frame.points[:0]), name, severities[0], seed=0)
    assert empty.points.shape == (0, 4)
    no_boxes = apply(synthetic_frame(with_boxes=False), name, severities[0], seed=0)
    assert no_boxes.points.shape[1] == 4


def _removed_count(name, frame, severity):
    return len(frame.points) - len(apply(frame, name, severity, seed=0).points)


def test_density_counts_and_order():
    frame = kitti_frame("000008")
    n = len(frame.points)
    expected = [int(f * int(0.3 * n)) for f in (0.2, 0.4, 0.6, 0.8, 1.0)]  # density_dec_global
    assert [_removed_count("density", frame, s) for s in range(1, 6)] == expected
    out = apply(frame, "density", 5, seed=0).points
    # survivors are original rows, in their original order
    keep = same_rows(out, frame.points)
    assert np.array_equal(frame.points[keep], out)


def test_cutout_removes_clusters():
    frame = kitti_frame("000008")
    m = int(0.02 * len(frame.points))
    assert [_removed_count("cutout", frame, s) for s in range(1, 6)] == [k * m for k in (2, 3, 5, 7, 10)]
    # on points along a line, K clusters of nearest neighbours are at most K contiguous runs
    line = np.zeros((1000, 4), dtype=np.float32)
    line[:, 0] = np.arange(1000)
    frame = synthetic_frame(with_boxes=False).replace(points=line)
    out = apply(frame, "cutout", 3, seed=1).points
    removed = np.setdiff1d(np.arange(1000), out[:, 0].astype(int))
    assert len(removed) == 5 * 20
    assert 1 + np.count_nonzero(np.diff(removed) > 1) <= 5


def _changed_rows(a, b):
    return np.flatnonzero(np.any(a != b, axis=1))


def test_crosstalk_and_impulse_counts():
    frame = kitti_frame("000008")
    n = len(frame.points)
    for s, (ratio, div) in enumerate(zip((0.004, 0.008, 0.012, 0.016, 0.020), (30, 25, 20, 15, 10)), start=1):
        cross = apply(frame, "crosstalk", s, seed=0).points
        assert len(_changed_rows(cross, frame.points)) == int(ratio * n)
        imp = apply(frame, "impulse_l", s, seed=0).points
        rows = _changed_rows(imp, frame.points)
        assert len(rows) == n // div
        np.testing.assert_allclose(np.abs(imp[rows] - frame.points[rows]), 0.1, atol=2e-6)
    delta = apply(synthetic_frame(n_background=40000), "crosstalk", 5, seed=0)
    d = delta.points - synthetic_frame(n_background=40000).points
    d = d[np.any(d != 0, axis=1)]
    assert abs(d.std() - 3.0) < 0.3  # N(0, 3^2) on every channel


@pytest.mark.parametrize("name, std_of", [("gaussian_l", lambda c: c), ("uniform_l", lambda c: c / np.sqrt(3))])
def test_dense_noise_scale_grows(name, std_of):
    frame = kitti_frame("000008")
    stds = []
    for s, c in enumerate((0.02, 0.04, 0.06, 0.08, 0.10), start=1):
        d = apply(frame, name, s, seed=0).points.astype(np.float64) - frame.points
        assert np.count_nonzero(np.all(d == 0, axis=1)) == 0
        assert abs(d.std() - std_of(c)) < 0.05 * std_of(c)
        if name == "uniform_l":
            assert np.abs(d).max() <= c + 1e-5
        stds.append(d.std())
    assert np.all(np.diff(stds) > 0)


def test_noise_leaves_ring_channel_alone():
    frame = nuscenes_frame()
    for name in ("gaussian_l", "crosstalk", "impulse_l", "motion_compensation"):
        out = apply(frame, name, 5, seed=0).points
        assert np.array_equal(out[:, 4], frame.points[:, 4])
        assert not np.array_equal(out[:, :3], frame.points[:, :3])


def _reference_nuscenes_azimuth(points):
    """The reference fov_filter angle (3D_Corruptions_AD): from +y, in (-180, 180]."""
    x, y = points[:, 0].astype(np.float64), points[:, 1].astype(np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        p = (np.arctan(x / y) + (y < 0) * np.pi + 2 * np.pi) % (2 * np.pi)
    p[p > np.pi] -= 2 * np.pi
    return np.degrees(p)


def test_fov_windows_nuscenes_match_reference_angle():
    frame = nuscenes_frame()
    phi = _reference_nuscenes_azimuth(frame.points)
    valid = frame.points[:, 1] != 0  # arctan(x/0) is undefined in the reference
    kept_counts = []
    for s, a in enumerate((105, 90, 75, 60, 45), start=1):
        out = apply(frame, "fov_lost", s, seed=0).points
        expected = frame.points[(phi >= -a) & (phi <= a) & valid]
        assert np.array_equal(out[out[:, 1] != 0], expected)
        kept_counts.append(len(out))
    assert np.all(np.diff(kept_counts) < 0)
    out = apply(frame, "limited_fov", 1, seed=0).points
    assert np.array_equal(out[out[:, 1] != 0], frame.points[(np.abs(phi) <= 60) & valid])


def test_limited_fov_kitti_keeps_exactly_the_window():
    frame = synthetic_frame(n_background=20000)
    out = apply(frame, "limited_fov", 1, seed=0).points
    phi = np.degrees(np.arctan2(frame.points[:, 1], frame.points[:, 0]))
    assert np.array_equal(out, frame.points[np.abs(phi) <= 60])
    assert 0.25 < len(out) / len(frame.points) < 0.45  # about 120 / 360 of an all-round cloud


def test_motion_compensation_is_a_noisy_pose_per_azimuth_slice():
    frame = synthetic_frame(n_background=30000, with_boxes=False)
    phi = np.degrees(np.arctan2(frame.points[:, 1], frame.points[:, 0]))
    width = (phi.max() - phi.min()) / 100
    slice_of = np.clip(np.floor((phi - phi.min()) / width), 0, 99).astype(int)
    medians = []
    for s in range(1, 6):
        out = apply(frame, "motion_compensation", s, seed=0).points
        assert np.array_equal(out[:, 3], frame.points[:, 3])
        for t in (0, 37, 99):  # within one slice the map is affine: p' = A p + b, exactly
            rows = slice_of == t
            src = np.c_[frame.points[rows, :3], np.ones(rows.sum())].astype(np.float64)
            fit, *_ = np.linalg.lstsq(src, out[rows, :3].astype(np.float64), rcond=None)
            assert np.abs(src @ fit - out[rows, :3]).max() < 1e-4
            assert np.abs(fit[:3] - np.eye(3)).max() < 6 * 0.002 * s
        medians.append(np.median(np.linalg.norm(out[:, :3] - frame.points[:, :3], axis=1)))
    assert np.all(np.diff(medians) > 0)


def _bevfusion_mask(points, ids):
    """BEVFusion reduce_LiDAR_beams elevation bins: b0 = 0.1862, step 0.023275."""
    xyz = points[:, :3].astype(np.float64)
    theta = np.arcsin(xyz[:, 2] / np.linalg.norm(xyz, axis=1))
    b = 0.1862 - 0.023275 * np.arange(32)
    b[31] = -0.5353
    return np.any([(theta > b[i] - 0.012) & (theta < b[i - 1] - 0.012) for i in ids], axis=0)


def test_beam_reduction_nuscenes_keeps_exactly_the_rings():
    frame = nuscenes_frame()
    out = apply(frame, "beam_reduction", 1, seed=0).points
    rings = frame.points[:, 4]
    assert set(np.unique(out[:, 4])) == {18.0, 20.0, 22.0, 24.0}
    assert np.array_equal(out, frame.points[np.isin(rings, [18, 20, 22, 24])])
    # the rings are BEVFusion's beam ids 7, 9, 11, 13: same selection for points beyond 10 m
    far = np.linalg.norm(frame.points[:, :3], axis=1) > 10
    ours = np.isin(rings, [18, 20, 22, 24])[far]
    assert np.mean(ours == _bevfusion_mask(frame.points[far], [7, 9, 11, 13])) > 0.99


def test_elevation_beam_estimate_matches_nuscenes_rings():
    frame = nuscenes_frame()
    r = np.linalg.norm(frame.points[:, :3], axis=1)
    beam, centres = estimate_beams(elevation_deg(frame.points), 32, r > 10)
    assert np.mean(beam[r > 10] == frame.points[r > 10, 4]) > 0.99
    assert np.all(np.diff(centres) > 0)


def test_elevation_beam_estimate_on_a_synthetic_hdl64_scan():
    """64 lasers at the HDL-64E S2 manual's elevations (lower block -24.33 .. -8.83 deg by 1/2 deg, upper
    block -8.33 .. +2 deg by 1/3 deg), each off by a per-unit U(-0.1, 0.1) deg, 2 cm range noise, hitting
    a ground plane 1.73 m below or a wall 20-40 m away; the beam of every point is known."""
    g = np.random.default_rng(0)
    el = np.concatenate([-24.33 + 0.5 * np.arange(32), -8.33 + np.arange(32) / 3]) + g.uniform(-0.1, 0.1, 64)
    e, a = np.meshgrid(np.radians(el), np.radians(np.arange(-180, 180, 0.5)), indexing="ij")
    r = np.where(e < -0.02, np.minimum(1.73 / np.maximum(-np.sin(e), 1e-3), 80), 30 + 10 * np.sin(3 * a))
    xyz = np.stack([r * np.cos(e) * np.cos(a), r * np.cos(e) * np.sin(a), r * np.sin(e)], -1).reshape(-1, 3)
    xyz += g.normal(0, 0.02, xyz.shape)
    truth = np.repeat(np.arange(64), e.shape[1])
    far = np.linalg.norm(xyz, axis=1) > 10
    beam, _ = estimate_beams(elevation_deg(xyz), 64, far)
    assert np.mean(beam[far] == truth[far]) > 0.97
    # through the registry entry: the four kept beams are those nearest to the HDL-32E rings 18-24
    frame = synthetic_frame(with_boxes=False).replace(points=np.c_[xyz, np.zeros(len(xyz))].astype(np.float32))
    out = apply(frame, "beam_reduction", 1, seed=0).points
    kept_rows = same_rows(out, frame.points)
    targets = -30.67 + 4 / 3 * np.array([18, 20, 22, 24])
    expected = [int(np.abs(el - t).argmin()) for t in targets]
    assert set(np.unique(truth[kept_rows & far])) >= set(expected)
    assert np.mean(np.isin(truth[kept_rows & far], expected)) > 0.95  # a few far points carry a neighbour's label


def test_beam_reduction_kitti_keeps_four_estimated_beams():
    frame = kitti_frame("000008")
    out = apply(frame, "beam_reduction", 1, seed=0).points
    assert 0 < len(out) < 0.2 * len(frame.points)
    assert same_rows(frame.points, out).all()
    far = np.linalg.norm(frame.points[:, :3], axis=1) > 10
    beam, centres = estimate_beams(elevation_deg(frame.points), 64, far)
    kept_beams = np.unique(beam[same_rows(out, frame.points)])
    assert len(kept_beams) == 4
    # each kept beam is the estimated beam nearest to one of the HDL-32E target elevations
    for target in (1.33, -1.33, -4.0, -6.67):
        assert np.abs(centres[kept_beams] - target).min() == pytest.approx(np.abs(centres - target).min())
    # and every point of a kept beam is kept
    assert np.isin(beam, kept_beams).sum() == len(out)


def test_lidar_drop_empties_the_cloud():
    frame = nuscenes_frame()
    out = apply(frame, "lidar_drop", 1, seed=0)
    assert out.points.shape == (0, 5)
    assert out.boxes is frame.boxes


def test_object_failure_rate_and_effect():
    frame = synthetic_frame()
    inside = points_in_boxes(frame.points[:, :3], frame.boxes.tensor).any(axis=1)
    hits = 0
    for seed in range(60):
        out = apply(frame, "object_failure", 1, seed=seed).points
        if len(out) < len(frame.points):
            hits += 1
            assert not points_in_boxes(out[:, :3], frame.boxes.tensor).any()
            assert np.array_equal(out, frame.points[~inside])
        else:
            assert np.array_equal(out, frame.points)
    assert 15 <= hits <= 45  # Binomial(60, 0.5): mean 30, sd 3.9
