"""nuScenes: the fixture sample (mmdet3d-style info JSON) and the official table layout reader."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bfr.data import DataFormatError, points_in_boxes
from bfr.data.nuscenes import (CAMERAS, DETECTION_CLASSES, IGNORE, NuScenesDataset, quaternion_to_matrix,
                               read_sample_info)


@pytest.fixture(scope="module")
def frame(nuscenes_fixture_root):
    return read_sample_info(nuscenes_fixture_root / "sample_info.json")


def test_fixture_sample(frame):
    assert frame.frame_id == "ca9a282c9e77460f8360f564131a8af5"
    assert frame.points.shape == (34688, 5) and frame.points.dtype == np.float32
    assert frame.points[:, 3].max() <= 255 and set(np.unique(frame.points[:, 4])) <= set(range(32))
    assert tuple(frame.images) == CAMERAS
    assert all(img.shape == (900, 1600, 3) and img.dtype == np.uint8 for img in frame.images.values())
    assert frame.meta["forward_axis"] == "y" and set(frame.calib.cameras) == set(CAMERAS)
    assert len(frame.boxes) == 69 and len(frame.labels["name"]) == 69
    assert (frame.labels["name"] == "pedestrian").sum() == 30 and (frame.labels["name"] == IGNORE).sum() == 1
    assert frame.labels["num_lidar_pts"].sum() == 1009


def test_fixture_points_in_boxes_agree_with_num_lidar_pts(frame):
    """The fixture README: the points inside the boxes agree with num_lidar_pts (994 of 1009).
    The sweep's points were counted by nuScenes on the raw annotation boxes; 8 boxes differ."""
    counts = points_in_boxes(frame.points, frame.boxes).sum(axis=0)
    assert counts.sum() == 994
    assert (counts == frame.labels["num_lidar_pts"]).sum() == 61


def test_fixture_cameras_see_the_cloud(frame):
    """Each camera sees a share of the 360-degree sweep; the front camera sees points ahead (+y)."""
    seen = np.zeros(len(frame.points), dtype=bool)
    for cam, image in frame.images.items():
        mask = frame.calib.fov_mask(frame.points, cam, image.shape)
        assert 2000 < mask.sum() < 6000, cam
        seen |= mask
    front = frame.calib.fov_mask(frame.points, "CAM_FRONT", (900, 1600))
    assert (frame.points[front, 1] > 0).all()
    assert 0.5 < seen.mean() < 0.8  # near-ground points under the cameras are out of every view


def test_quaternion_to_matrix():
    half = np.sqrt(0.5)
    assert np.allclose(quaternion_to_matrix([half, 0, 0, half]), [[0, -1, 0], [1, 0, 0], [0, 0, 1]])
    q = Rotation.random(5, random_state=1)
    for xyzw, matrix in zip(q.as_quat(), q.as_matrix()):
        assert np.allclose(quaternion_to_matrix(np.roll(xyzw, 1)), matrix)


def _wxyz(matrix: np.ndarray) -> list[float]:
    return list(np.roll(Rotation.from_matrix(matrix[:3, :3]).as_quat(), 1))


class FakeTables:
    """The nuScenes tables of the fixture sample, rebuilt from its info JSON (the devkit ``NuScenes``
    interface that ``load_nuscenes_sample`` uses: ``get``, ``get_sample_data_path``, ``box_velocity``).
    Quaternions come from scipy, independent of the loader's conversion."""

    CATEGORY = {"car": "vehicle.car", "truck": "vehicle.truck", "trailer": "vehicle.trailer",
                "bus": "vehicle.bus.rigid", "construction_vehicle": "vehicle.construction",
                "bicycle": "vehicle.bicycle", "motorcycle": "vehicle.motorcycle",
                "pedestrian": "human.pedestrian.adult", "traffic_cone": "movable_object.trafficcone",
                "barrier": "movable_object.barrier", IGNORE: "animal"}

    def __init__(self, root: Path):
        self.root = root
        sample = json.loads((root / "sample_info.json").read_text())["sample"]
        names = {v: k for k, v in json.loads((root / "sample_info.json").read_text())["metainfo"]["categories"].items()}
        self.tables: dict[str, dict[str, dict]] = {t: {} for t in (
            "sample", "sample_data", "calibrated_sensor", "ego_pose", "sample_annotation", "instance", "category")}
        lidar2ego, ego2global = np.array(sample["lidar_points"]["lidar2ego"]), np.array(sample["ego2global"])
        lidar2global = ego2global @ lidar2ego
        self._add_sensor("LIDAR_TOP", lidar2ego, ego2global, sample["lidar_points"]["lidar_path"], 1532402927647951)
        for cam, rec in sample["images"].items():
            cam2ego, lidar2cam = np.array(rec["cam2ego"]), np.array(rec["lidar2cam"])
            cam_ego2global = lidar2global @ np.linalg.inv(lidar2cam) @ np.linalg.inv(cam2ego)
            self._add_sensor(cam, cam2ego, cam_ego2global, rec["img_path"], int(rec["timestamp"] * 1e6),
                             camera_intrinsic=rec["cam2img"])
        self.velocity = {}
        for i, inst in enumerate(sample["instances"]):
            x, y, z, length, width, height, yaw = inst["bbox_3d"]
            rot = lidar2global[:3, :3] @ Rotation.from_euler("z", yaw).as_matrix()
            name = names.get(inst["bbox_label"], IGNORE)
            self.tables["category"][f"c{i}"] = {"token": f"c{i}", "name": self.CATEGORY[name]}
            self.tables["instance"][f"i{i}"] = {"token": f"i{i}", "category_token": f"c{i}"}
            self.tables["sample_annotation"][f"a{i}"] = {
                "token": f"a{i}", "instance_token": f"i{i}", "translation": list((lidar2global @ [x, y, z, 1])[:3]),
                "size": [width, length, height], "rotation": _wxyz(rot),
                "num_lidar_pts": inst["num_lidar_pts"], "num_radar_pts": inst["num_radar_pts"], "attribute_tokens": []}
            self.velocity[f"a{i}"] = lidar2global[:3, :3] @ [*inst["velocity"], 0.0]
        self.tables["sample"][sample["token"]] = {
            "token": sample["token"], "timestamp": 1532402927647951, "anns": list(self.tables["sample_annotation"]),
            "data": {sensor: f"sd_{sensor}" for sensor in ("LIDAR_TOP", *sample["images"])}}
        self.sample = list(self.tables["sample"].values())

    def _add_sensor(self, sensor, to_ego, ego_to_global, filename, timestamp, **extra):
        self.tables["calibrated_sensor"][f"cs_{sensor}"] = {
            "token": f"cs_{sensor}", "sensor_token": f"s_{sensor}", "rotation": _wxyz(to_ego),
            "translation": list(to_ego[:3, 3]), "camera_intrinsic": [], **extra}
        self.tables["ego_pose"][f"ep_{sensor}"] = {"token": f"ep_{sensor}", "rotation": _wxyz(ego_to_global),
                                                   "translation": list(ego_to_global[:3, 3]), "timestamp": timestamp}
        self.tables["sample_data"][f"sd_{sensor}"] = {
            "token": f"sd_{sensor}", "calibrated_sensor_token": f"cs_{sensor}", "ego_pose_token": f"ep_{sensor}",
            "timestamp": timestamp, "filename": f"samples/{sensor}/{filename}"}

    def write(self, dataroot: Path, version: str = "v1.0-mini") -> None:
        """Dump the tables in the official layout (``dataroot/<version>/*.json``) with the fields the
        devkit's ``NuScenes`` indexes, and link the fixture's ``samples/``."""
        (dataroot / version).mkdir(parents=True)
        (dataroot / "samples").symlink_to(self.root / "samples")
        (dataroot / "maps").mkdir()
        (dataroot / "maps" / "prior.png").write_bytes(b"")
        (token,) = self.tables["sample"]
        tables = {name: list(rows.values()) for name, rows in self.tables.items()}
        for row in tables["sample"]:
            row.update(prev="", next="", scene_token="scene0")
        for row in tables["sample_data"]:
            row.update(sample_token=token, is_key_frame=True, prev="", next="", fileformat="", width=0, height=0)
        for row in tables["sample_annotation"]:
            row.update(sample_token=token, prev="", next="", visibility_token="", attribute_tokens=[])
        channels = [row["sensor_token"][2:] for row in tables["calibrated_sensor"]]
        tables["sensor"] = [{"token": f"s_{c}", "channel": c, "modality": "lidar" if c == "LIDAR_TOP" else "camera"}
                            for c in channels]
        tables["log"] = [{"token": "log0", "logfile": "", "vehicle": "", "date_captured": "", "location": ""}]
        tables["scene"] = [{"token": "scene0", "log_token": "log0", "nbr_samples": 1, "first_sample_token": token,
                            "last_sample_token": token, "name": "scene-0", "description": ""}]
        tables["map"] = [{"token": "map0", "log_tokens": ["log0"], "category": "semantic_prior",
                          "filename": "maps/prior.png"}]
        tables["attribute"], tables["visibility"] = [], []
        for name, rows in tables.items():
            (dataroot / version / f"{name}.json").write_text(json.dumps(rows))

    def get(self, table, token):
        return self.tables[table][token]

    def get_sample_data_path(self, token):
        return str(self.root / self.tables["sample_data"][token]["filename"])

    def box_velocity(self, token):
        return self.velocity[token]


def assert_same_sample(loaded, frame, velocity: bool = True):
    assert np.array_equal(loaded.points, frame.points)
    for cam in CAMERAS:
        assert np.allclose(loaded.calib.cameras[cam].lidar2cam, frame.calib.cameras[cam].lidar2cam, atol=1e-6)
        assert np.allclose(loaded.calib.cameras[cam].cam2img, frame.calib.cameras[cam].cam2img)
        assert np.array_equal(loaded.images[cam], frame.images[cam])
    assert np.allclose(loaded.calib.lidar2ego, frame.calib.lidar2ego, atol=1e-6)
    got, want = loaded.boxes.tensor, frame.boxes.tensor
    assert np.allclose(got[:, :6], want[:, :6], atol=1e-3)
    assert np.allclose(np.cos(got[:, 6] - want[:, 6]), 1.0, atol=1e-6)
    assert loaded.labels["name"].tolist() == frame.labels["name"].tolist()
    expected_label = [DETECTION_CLASSES.index(n) if n != IGNORE else -1 for n in frame.labels["name"]]
    assert loaded.labels["bbox_label"].tolist() == expected_label
    if velocity:
        assert np.allclose(loaded.labels["velocity"], frame.labels["velocity"], atol=1e-6, equal_nan=True)


def test_table_layout_reader_matches_the_info_record(frame, nuscenes_fixture_root):
    """Going through global poses and quaternions reproduces mmdet3d's lidar2cam and LiDAR-frame boxes."""
    ds = NuScenesDataset(nuscenes_fixture_root, nusc=FakeTables(nuscenes_fixture_root))
    assert len(ds) == 1 and ds.frame_ids == [frame.frame_id]
    assert_same_sample(ds[frame.frame_id], frame)


def test_official_layout_through_the_devkit(frame, nuscenes_fixture_root, tmp_path):
    """The real ``nuscenes.nuscenes.NuScenes`` on tables written in the official layout (when the
    optional devkit is installed). A lone keyframe has no velocity (the devkit gives NaN)."""
    pytest.importorskip("nuscenes.nuscenes")
    FakeTables(nuscenes_fixture_root).write(tmp_path)
    ds = NuScenesDataset(tmp_path, "v1.0-mini")
    assert_same_sample(ds[0], frame, velocity=False)
    assert np.isnan(ds[0].labels["velocity"]).all()


def test_devkit_missing_message(nuscenes_fixture_root, monkeypatch):
    """The devkit is an optional extra: without it (its modules made unimportable here), a clear install hint."""
    for name in [m for m in sys.modules if m == "nuscenes" or m.startswith("nuscenes.")] + ["nuscenes"]:
        monkeypatch.setitem(sys.modules, name, None)  # `import nuscenes...` now raises ImportError
    with pytest.raises(ImportError, match=r"bfr\[nuscenes\]"):
        NuScenesDataset(nuscenes_fixture_root)


def test_bad_sample_info(nuscenes_fixture_root, tmp_path):
    info = json.loads((nuscenes_fixture_root / "sample_info.json").read_text())
    del info["sample"]["instances"][3]["bbox_3d"]
    path = tmp_path / "sample_info.json"
    path.write_text(json.dumps(info))
    with pytest.raises(DataFormatError, match=r"sample_info\.json: missing field sample\.instances\[3\]\.'bbox_3d'"):
        read_sample_info(path, data_root=nuscenes_fixture_root, load_images=False)
    path.write_text("{\n  \"sample\": \n")
    with pytest.raises(DataFormatError, match=r"sample_info\.json:3: not valid JSON"):
        read_sample_info(path)
