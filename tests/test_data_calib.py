"""KITTI calibration: projections (hand-computed), inverses, and FOV masks on the real frames."""
from __future__ import annotations

import numpy as np
import pytest

from bfr.data.calib import KittiCalib, NuScenesCameraCalib
from bfr.data.kitti import read_calib, read_image_shape, read_points

from test_data_boxes import simple_calib


def test_lidar_to_img_hand_computed():
    calib = simple_calib(tz=0.5)
    # lidar (10, 2, 1) -> camera (-2, -1, 10); u' = 100*-2 + 50*10 = 300, w' = 10 + 0.5.
    rect = calib.lidar_to_rect(np.array([[10.0, 2.0, 1.0, 0.7]]))  # the extra column is ignored
    assert np.allclose(rect, [[-2, -1, 10]])
    uv, depth = calib.rect_to_img(rect)
    # OpenPCDet divides by the rectified z (10), not by w' (10.5): u = 300 / 10, v = 300 / 10.
    assert np.allclose(uv, [[30.0, 30.0]]) and np.allclose(depth, [10.0])
    assert np.allclose(calib.lidar_to_img(np.array([[10.0, 2.0, 1.0]]))[0], [[30, 30]])


def test_inverses_on_real_calib(kitti_fixture_root):
    calib = read_calib(kitti_fixture_root / "training" / "calib" / "000008.txt")
    rng = np.random.default_rng(0)
    pts = rng.uniform([2, -20, -3], [70, 20, 2], size=(500, 3))
    rect = calib.lidar_to_rect(pts)
    assert np.allclose(calib.rect_to_lidar(rect), pts, atol=1e-9)
    uv, depth = calib.rect_to_img(rect)
    assert np.allclose(depth, rect[:, 2])
    assert np.allclose(calib.img_to_rect(uv[:, 0], uv[:, 1], depth), rect, atol=1e-9)
    # 20 m straight ahead on the LiDAR x axis lands near the principal point of image_2.
    (u, v), = calib.lidar_to_img(np.array([[20.0, 0.0, 0.0]]))[0]
    assert abs(u - calib.P2[0, 2]) < 40 and abs(v - calib.P2[1, 2]) < 40


def test_fov_mask_on_real_frames(kitti_fixture_root):
    """000008's cloud is cropped to the camera view (000000's subset lies in it too). The crop was
    made dividing by the homogeneous w': with that every point is inside image_2. OpenPCDet's
    z_rect division (the default) puts 17 of 000008's 17,238 points just past the right / bottom
    border (w' = z + 2.7 mm enlarges u, v by ~0.06 %, under 1 px)."""
    training = kitti_fixture_root / "training"
    for fid, outside in (("000008", 17), ("000000", 2)):
        calib = read_calib(training / "calib" / f"{fid}.txt")
        points = read_points(training / "velodyne" / f"{fid}.bin")
        shape = read_image_shape(training / "image_2" / f"{fid}.png")
        assert calib.fov_mask(points, shape, divide_by="w").all()
        mask = calib.fov_mask(points, shape)
        assert mask.shape == (len(points),) and mask.dtype == bool
        assert (~mask).sum() == outside
        uv, depth = calib.lidar_to_img(points)
        assert (uv[mask] >= 0).all() and (uv[mask, 0] < shape[1]).all() and (uv[mask, 1] < shape[0]).all()
        beyond = np.maximum(uv[~mask] - [shape[1], shape[0]], 0).max(axis=1)
        assert (beyond > 0).all() and (beyond < 1.0).all() and (depth > 0).all()
    # Points behind the car never pass.
    assert not calib.fov_mask(np.array([[-10.0, 0.0, 0.0]]), shape).any()


def test_calib_shape_errors():
    with pytest.raises(ValueError, match="R0_rect"):
        KittiCalib(P0=np.eye(3, 4), P1=np.eye(3, 4), P2=np.eye(3, 4), P3=np.eye(3, 4), R0_rect=np.eye(4),
                   Tr_velo_to_cam=np.eye(3, 4), Tr_imu_to_velo=np.eye(3, 4))


def test_nuscenes_camera_projection_hand_computed():
    lidar2cam = np.eye(4)
    lidar2cam[:3, :3] = [[0, -1, 0], [0, 0, -1], [1, 0, 0]]
    cam = NuScenesCameraCalib(cam2img=[[100, 0, 50], [0, 100, 40], [0, 0, 1]], lidar2cam=lidar2cam, cam2ego=np.eye(4))
    uv, depth = cam.lidar_to_img(np.array([[10.0, 2.0, 1.0], [-5.0, 0.0, 0.0]]))
    assert np.allclose(uv[0], [30, 30]) and np.allclose(depth, [10, -5])
    assert cam.fov_mask(np.array([[10.0, 2.0, 1.0], [-5.0, 0.0, 0.0]]), (80, 100)).tolist() == [True, False]
