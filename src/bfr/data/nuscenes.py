"""nuScenes samples as ``Frame`` objects: from an mmdet3d-style info record (the shared fixture's
``sample_info.json``) or from the official table layout through ``nuscenes-devkit``.

Conventions (nuScenes devkit ``nuscenes.py`` / ``utils/data_classes.py``; mmdet3d v1.1 info files):
LIDAR_TOP points are float32 (x, y, z, intensity 0-255, ring index) with x right, **y forward**, z up;
boxes are ``Boxes3D`` in the LiDAR frame with geometric-centre z, ``l`` along the heading (devkit
``size`` is w, l, h), yaw from the box rotation expressed in the LiDAR frame. The camera chain is
mmdet3d's: ``lidar2cam = inv(cam2ego) · inv(ego2global@cam) · ego2global@lidar · lidar2ego``.
"""
from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from bfr.data._io import TEXT_ENCODING, atomic_write_text, path_inside
from bfr.data.boxes import Boxes3D
from bfr.data.calib import NuScenesCalib, NuScenesCameraCalib
from bfr.data.errors import DataFormatError
from bfr.data.frame import Frame, FrameSource
from bfr.data.kitti import read_image, read_image_shape, read_points

log = logging.getLogger(__name__)

#: The six cameras in nuScenes / mmdet3d order.
CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
#: The ten detection classes (evaluation.md §5.1), in mmdet3d's label order.
DETECTION_CLASSES = ("car", "truck", "trailer", "bus", "construction_vehicle", "bicycle", "motorcycle",
                     "pedestrian", "traffic_cone", "barrier")
#: nuScenes category -> detection class (devkit ``eval/detection/utils.category_to_detection_name``);
#: other categories are not detection targets.
CATEGORY_TO_DETECTION = {
    "movable_object.barrier": "barrier", "vehicle.bicycle": "bicycle", "vehicle.bus.bendy": "bus",
    "vehicle.bus.rigid": "bus", "vehicle.car": "car", "vehicle.construction": "construction_vehicle",
    "vehicle.motorcycle": "motorcycle", "human.pedestrian.adult": "pedestrian",
    "human.pedestrian.child": "pedestrian", "human.pedestrian.construction_worker": "pedestrian",
    "human.pedestrian.police_officer": "pedestrian", "movable_object.trafficcone": "traffic_cone",
    "vehicle.trailer": "trailer", "vehicle.truck": "truck",
}
#: Class name given to boxes whose category is not a detection class (mmdet3d label -1).
IGNORE = "ignore"
#: The tables ``nuscenes.NuScenes`` loads from ``DATAROOT/<version>/<table>.json``.
TABLES = ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose", "log",
          "scene", "sample", "sample_data", "sample_annotation", "map")
#: File at a dataset root naming the scenes of each split (``{"train": [scene name, ...], ...}``), for
#: datasets whose scene names are not in the devkit's split lists (``bfr sim --format nuscenes``).
SPLITS_FILE = "splits.json"


def _field(record: Mapping[str, Any], key: str, path: Path, where: str) -> Any:
    if key not in record:
        raise DataFormatError(path, f"missing field {where}{key!r}")
    return record[key]


def _labels(names: Any, bbox_label: Any, velocity: Any, num_lidar: Any, num_radar: Any, valid: Any,
            attribute: Any = None) -> dict:
    """The per-box label arrays of a nuScenes frame (M rows each); ``attribute``: the nuScenes attribute
    name of each box ('' where it has none or the source does not say)."""
    return {
        "name": np.array(names, dtype="<U32"),
        "attribute": np.array([""] * len(names) if attribute is None else attribute, dtype="<U32"),
        "bbox_label": np.array(bbox_label, dtype=np.int64),
        "velocity": np.array(velocity, dtype=np.float64).reshape(-1, 2),
        "num_lidar_pts": np.array(num_lidar, dtype=np.int64),
        "num_radar_pts": np.array(num_radar, dtype=np.int64),
        "valid": np.array(valid, dtype=bool),
    }


def read_sample_info(
    path: str | os.PathLike, data_root: str | os.PathLike | None = None, *, load_images: bool = True,
    nonfinite: str = "raise",
) -> Frame:
    """Read an mmdet3d v1.1-style info JSON (``{"metainfo": ..., "sample": {...}}``, the layout of the
    shared fixture) into a ``Frame``: points (N, 5), the six camera images, ``NuScenesCalib``, the
    annotated boxes, ``labels`` (``name``, ``attribute`` (all '': info files carry none),
    ``bbox_label``, ``velocity`` (M, 2) LiDAR frame, ``num_lidar_pts``, ``num_radar_pts``, ``valid``) and
    ``meta`` (``forward_axis="y"``, token, timestamps, ``cam_instances``). Files are looked up under
    ``data_root/samples/<sensor>/`` (``data_root`` defaults to the JSON's folder)."""
    path = Path(path)
    root = Path(data_root) if data_root is not None else path.parent
    try:
        info = json.loads(path.read_text(encoding=TEXT_ENCODING))
    except json.JSONDecodeError as exc:
        raise DataFormatError(path, f"not valid JSON: {exc.msg}", exc.lineno) from None
    sample = _field(info, "sample", path, "")
    categories = _field(_field(info, "metainfo", path, ""), "categories", path, "metainfo.")
    label_names = {int(v): k for k, v in categories.items()}
    lidar = _field(sample, "lidar_points", path, "sample.")
    num_features = int(lidar.get("num_pts_feats", 5))
    lidar_path = path_inside(root / "samples" / "LIDAR_TOP", _field(lidar, "lidar_path", path, "sample.lidar_points."),
                             f"{path}: sample.lidar_points.lidar_path")
    points = read_points(lidar_path, num_features, nonfinite=nonfinite)
    images, cameras, image_meta = {}, {}, {}
    for cam, record in _field(sample, "images", path, "sample.").items():
        where = f"sample.images.{cam}."
        cameras[cam] = NuScenesCameraCalib(
            cam2img=_field(record, "cam2img", path, where), lidar2cam=_field(record, "lidar2cam", path, where),
            cam2ego=_field(record, "cam2ego", path, where))
        image_path = path_inside(root / "samples" / cam, _field(record, "img_path", path, where),
                                 f"{path}: {where}img_path")
        if load_images:
            images[cam] = read_image(image_path)
        image_meta[cam] = {"path": image_path, "timestamp": record.get("timestamp"),
                           "sample_data_token": record.get("sample_data_token"),
                           "shape": images[cam].shape[:2] if load_images else read_image_shape(image_path)}
    calib = NuScenesCalib(lidar2ego=_field(lidar, "lidar2ego", path, "sample.lidar_points."),
                          ego2global=_field(sample, "ego2global", path, "sample."), cameras=cameras)
    instances = _field(sample, "instances", path, "sample.")
    for i, inst in enumerate(instances):
        for key in ("bbox_3d", "bbox_label"):
            _field(inst, key, path, f"sample.instances[{i}].")
    bbox_label = [int(inst["bbox_label"]) for inst in instances]
    labels = _labels(
        names=[label_names.get(lab, IGNORE) for lab in bbox_label], bbox_label=bbox_label,
        velocity=[inst.get("velocity", [np.nan, np.nan])[:2] for inst in instances],
        num_lidar=[inst.get("num_lidar_pts", -1) for inst in instances],
        num_radar=[inst.get("num_radar_pts", -1) for inst in instances],
        valid=[bool(inst.get("bbox_3d_isvalid", True)) for inst in instances],
    )
    meta = {
        "dataset": "nuscenes", "forward_axis": "y", "token": sample.get("token"),
        "timestamp": sample.get("timestamp"), "version": info["metainfo"].get("version"),
        "cameras": image_meta, "cam_instances": sample.get("cam_instances", {}),
        "image_shape": {cam: m["shape"] for cam, m in image_meta.items()},
    }
    boxes = Boxes3D(np.array([inst["bbox_3d"][:7] for inst in instances], dtype=np.float64).reshape(-1, 7))
    return Frame(frame_id=str(sample.get("token", path.stem)), points=points, images=images, calib=calib,
                 boxes=boxes, labels=labels, meta=meta)


# ----- official table layout (nuscenes-devkit) ----------------------------------------------------
def quaternion_to_matrix(quaternion: Any) -> np.ndarray:
    """(3, 3) rotation of a unit quaternion given as nuScenes stores it: (w, x, y, z)."""
    w, x, y, z = np.asarray(quaternion, dtype=np.float64) / np.linalg.norm(quaternion)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def pose_matrix(record: Mapping[str, Any]) -> np.ndarray:
    """(4, 4) transform of a ``calibrated_sensor`` or ``ego_pose`` record (``rotation`` w, x, y, z and
    ``translation``): sensor -> ego, or ego -> global."""
    matrix = np.eye(4)
    matrix[:3, :3] = quaternion_to_matrix(record["rotation"])
    matrix[:3, 3] = record["translation"]
    return matrix


def matrix_to_quaternion(matrix: Any) -> np.ndarray:
    """(4,) unit quaternion (w, x, y, z), w >= 0, of the rotation part of a (3, 3) or (4, 4) matrix;
    the inverse of ``quaternion_to_matrix``. Shepperd's method (J. Guidance and Control 1(3), 1978):
    the largest of the four squared components is taken from the diagonal, the others from the
    off-diagonal sums and differences, which keeps it exact near 180-degree rotations."""
    m = np.asarray(matrix, dtype=np.float64)[:3, :3]
    trace = np.trace(m)
    squares = [1 + trace, 1 + 2 * m[0, 0] - trace, 1 + 2 * m[1, 1] - trace, 1 + 2 * m[2, 2] - trace]
    i = int(np.argmax(squares))
    big = 0.5 * np.sqrt(squares[i])
    f = 0.25 / big
    if i == 0:
        q = [big, (m[2, 1] - m[1, 2]) * f, (m[0, 2] - m[2, 0]) * f, (m[1, 0] - m[0, 1]) * f]
    elif i == 1:
        q = [(m[2, 1] - m[1, 2]) * f, big, (m[0, 1] + m[1, 0]) * f, (m[0, 2] + m[2, 0]) * f]
    elif i == 2:
        q = [(m[0, 2] - m[2, 0]) * f, (m[0, 1] + m[1, 0]) * f, big, (m[1, 2] + m[2, 1]) * f]
    else:
        q = [(m[1, 0] - m[0, 1]) * f, (m[0, 2] + m[2, 0]) * f, (m[1, 2] + m[2, 1]) * f, big]
    q = np.asarray(q) / np.linalg.norm(q)
    return -q if q[0] < 0 else q


def yaw_quaternion(yaw: float) -> list[float]:
    """(w, x, y, z) of a rotation by ``yaw`` about +z (an upright box's ``rotation``)."""
    return [float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2))]


def table_file(nusc: Any, table: str) -> Path:
    """The file a table of ``nusc`` was read from (``DATAROOT/<version>/<table>.json``)."""
    return Path(getattr(nusc, "dataroot", ".")) / getattr(nusc, "version", "") / f"{table}.json"


def get_record(nusc: Any, table: str, token: str, named_by: str) -> dict[str, Any]:
    """``nusc.get(table, token)``; a token the table lacks is a ``DataFormatError`` naming the table's
    file, the token and the record that names it (``named_by``)."""
    try:
        return nusc.get(table, token)
    except KeyError:
        raise DataFormatError(table_file(nusc, table), f"no record {token!r} (named by {named_by})") from None


def sample_data_path(nusc: Any, token: str) -> Path:
    """The file of the ``sample_data`` record ``token``: ``DATAROOT/<filename>``, refused when the
    filename leads outside the dataset root."""
    record = get_record(nusc, "sample_data", token, "a sample")
    if not hasattr(nusc, "dataroot"):  # a stand-in for the devkit that knows its files itself
        return Path(nusc.get_sample_data_path(token))
    return path_inside(nusc.dataroot, record["filename"],
                       f"{table_file(nusc, 'sample_data')}: record {token!r} filename")


def load_nuscenes_sample(nusc: Any, sample_token: str, *, load_images: bool = True, nonfinite: str = "raise") -> Frame:
    """Read one sample of the official table layout into a ``Frame`` (same fields as
    ``read_sample_info``). ``nusc`` is a ``nuscenes.nuscenes.NuScenes`` (only its ``get``,
    ``dataroot`` / ``get_sample_data_path`` and ``box_velocity`` are used). Boxes: every
    ``sample_annotation`` of the sample, moved from the global frame into the LiDAR frame; class names
    via ``CATEGORY_TO_DETECTION`` (``IGNORE`` for other categories). A token no table holds, or a file
    outside the dataset root, is a ``DataFormatError`` naming the table and the record."""
    sample = get_record(nusc, "sample", sample_token, "the split")
    lidar_sd = get_record(nusc, "sample_data", sample["data"]["LIDAR_TOP"], f"sample {sample_token!r}")
    where = f"sample_data {lidar_sd['token']!r}"
    lidar2ego = pose_matrix(get_record(nusc, "calibrated_sensor", lidar_sd["calibrated_sensor_token"], where))
    ego2global = pose_matrix(get_record(nusc, "ego_pose", lidar_sd["ego_pose_token"], where))
    lidar2global = ego2global @ lidar2ego
    points = read_points(sample_data_path(nusc, lidar_sd["token"]), 5, nonfinite=nonfinite)
    images, cameras, image_meta = {}, {}, {}
    for cam in CAMERAS:
        if cam not in sample["data"]:
            continue
        sd = get_record(nusc, "sample_data", sample["data"][cam], f"sample {sample_token!r}")
        where = f"sample_data {sd['token']!r}"
        sensor = get_record(nusc, "calibrated_sensor", sd["calibrated_sensor_token"], where)
        cam2ego = pose_matrix(sensor)
        cam_ego2global = pose_matrix(get_record(nusc, "ego_pose", sd["ego_pose_token"], where))
        lidar2cam = np.linalg.inv(cam2ego) @ np.linalg.inv(cam_ego2global) @ lidar2global
        cameras[cam] = NuScenesCameraCalib(cam2img=sensor["camera_intrinsic"], lidar2cam=lidar2cam, cam2ego=cam2ego)
        image_path = sample_data_path(nusc, sd["token"])
        if load_images:
            images[cam] = read_image(image_path)
        image_meta[cam] = {"path": image_path, "timestamp": sd["timestamp"] / 1e6, "sample_data_token": sd["token"],
                           "shape": images[cam].shape[:2] if load_images else read_image_shape(image_path)}
    global2lidar = np.linalg.inv(lidar2global)
    rows, names, attributes, velocity, num_lidar, num_radar = [], [], [], [], [], []
    for ann_token in sample["anns"]:
        ann = get_record(nusc, "sample_annotation", ann_token, f"sample {sample_token!r}")
        where = f"sample_annotation {ann_token!r}"
        attributes.append(get_record(nusc, "attribute", ann["attribute_tokens"][0], where)["name"]
                          if ann["attribute_tokens"] else "")
        instance = get_record(nusc, "instance", ann["instance_token"], where)
        category = get_record(nusc, "category", instance["category_token"],
                              f"instance {ann['instance_token']!r}")["name"]
        rotation = global2lidar[:3, :3] @ quaternion_to_matrix(ann["rotation"])
        center = global2lidar[:3, :3] @ np.asarray(ann["translation"]) + global2lidar[:3, 3]
        width, length, height = ann["size"]
        rows.append([*center, length, width, height, np.arctan2(rotation[1, 0], rotation[0, 0])])
        names.append(CATEGORY_TO_DETECTION.get(category, IGNORE))
        velocity.append((global2lidar[:3, :3] @ np.asarray(nusc.box_velocity(ann_token), dtype=np.float64))[:2])
        num_lidar.append(ann["num_lidar_pts"])
        num_radar.append(ann["num_radar_pts"])
    class_index = {name: i for i, name in enumerate(DETECTION_CLASSES)}
    labels = _labels(names, [class_index.get(n, -1) for n in names], velocity, num_lidar, num_radar,
                     valid=np.add(num_lidar, num_radar, dtype=np.int64) > 0, attribute=attributes)
    meta = {
        "dataset": "nuscenes", "forward_axis": "y", "token": sample_token, "timestamp": sample["timestamp"] / 1e6,
        "cameras": image_meta, "image_shape": {cam: m["shape"] for cam, m in image_meta.items()},
    }
    calib = NuScenesCalib(lidar2ego=lidar2ego, ego2global=ego2global, cameras=cameras)
    return Frame(frame_id=sample_token, points=points, images=images, calib=calib,
                 boxes=Boxes3D(np.array(rows, dtype=np.float64).reshape(-1, 7)), labels=labels, meta=meta)



def read_splits(path: str | os.PathLike) -> dict[str, list[str]]:
    """``SPLITS_FILE``: split name -> scene names."""
    path = Path(path)
    try:
        splits = json.loads(path.read_text(encoding=TEXT_ENCODING))
    except json.JSONDecodeError as exc:
        raise DataFormatError(path, f"not valid JSON: {exc.msg}", exc.lineno) from None
    if not isinstance(splits, dict) or not all(isinstance(v, list) for v in splits.values()):
        raise DataFormatError(path, "expected an object of split name -> list of scene names")
    return splits


def split_scenes(dataroot: str | os.PathLike, split: str) -> list[str]:
    """Scene names of ``split``: from ``DATAROOT/splits.json`` (``SPLITS_FILE``, :func:`read_splits`) when
    the root has one, else the devkit's official splits (``nuscenes.utils.splits.create_splits_scenes``:
    train, val, test, mini_train, mini_val, ...)."""
    path = Path(dataroot) / SPLITS_FILE
    if path.is_file():
        splits = read_splits(path)
        if split not in splits:
            raise DataFormatError(path, f"unknown nuScenes split {split!r}; valid: {', '.join(sorted(splits))}")
    else:
        from nuscenes.utils.splits import create_splits_scenes

        splits = create_splits_scenes()
        if split not in splits:
            raise ValueError(f"unknown nuScenes split {split!r} in the devkit's official splits; "
                             f"valid: {', '.join(sorted(splits))}")
    return list(splits[split])


def scene_sample_tokens(nusc: Any, scenes: list[str]) -> list[str]:
    """Sample tokens of the named scenes, scene by scene in the order given, each scene's samples in time
    order (its ``first_sample_token`` then ``next``). Scenes the release does not hold are skipped: an
    official split names the scenes of every release (v1.0-mini holds 10 of them)."""
    by_name, tokens = {scene["name"]: scene for scene in nusc.scene}, []
    for name in scenes:
        token = by_name[name]["first_sample_token"] if name in by_name else ""
        while token:
            tokens.append(token)
            token = nusc.get("sample", token)["next"]
    return tokens


class NuScenesDataset(FrameSource):
    """Samples of a nuScenes release in the official table layout (``DATAROOT/<version>/*.json``,
    ``DATAROOT/samples/``) through ``nuscenes-devkit`` (optional extra ``bfr[nuscenes]``).

    ``ds[i]`` or ``ds[sample_token]`` -> ``Frame`` (``load_nuscenes_sample``); ``frame_ids`` are the
    sample tokens, ``sample_tokens`` restricts and orders them (default: the ``sample`` table's order),
    or ``split`` picks the samples of that split's scenes (:func:`split_scenes`).
    """

    def __init__(self, dataroot: str | os.PathLike, version: str = "v1.0-mini", *,
                 sample_tokens: list[str] | None = None, split: str | None = None, load_images: bool = True,
                 nusc: Any = None):
        if split is not None and sample_tokens is not None:
            raise ValueError("NuScenesDataset: give sample_tokens or split, not both")
        if nusc is None:
            try:
                from nuscenes.nuscenes import NuScenes
            except ImportError as exc:
                raise ImportError(
                    "reading the nuScenes table layout needs nuscenes-devkit: pip install 'bfr[nuscenes]' "
                    "(it pins numpy<2; in a numpy-2 environment use pip install --no-deps nuscenes-devkit "
                    "plus pyquaternion, opencv-python-headless, shapely, scikit-learn, descartes, cachetools)"
                ) from exc
            try:
                nusc = NuScenes(version=version, dataroot=str(dataroot), verbose=False)
            except KeyError as exc:  # the devkit indexes the tables and names only the token it missed
                raise dangling_reference(Path(dataroot) / version, str(exc.args[0] if exc.args else exc)) from None
        self.nusc = nusc
        self.load_images = load_images
        if split is not None:
            scenes = split_scenes(dataroot, split)
            if (Path(dataroot) / SPLITS_FILE).is_file():  # the root's own split names only its own scenes
                missing = sorted(set(scenes) - {scene["name"] for scene in nusc.scene})
                if missing:
                    raise DataFormatError(Path(dataroot) / SPLITS_FILE, f"split {split!r} names {len(missing)} "
                                          f"scene(s) that {version}/scene.json does not hold, e.g. {missing[0]!r}")
            sample_tokens = scene_sample_tokens(nusc, scenes)
            if not sample_tokens:
                raise ValueError(f"nuScenes {version} at {dataroot}: no scene of split {split!r} is in this release")
        tokens = list(sample_tokens) if sample_tokens is not None else [s["token"] for s in nusc.sample]
        super().__init__(tokens, f"nuScenes {version} at {dataroot}" + (f" ({split})" if split else ""))
        log.info("nuScenes %s %s: %d samples", dataroot, version, len(self.frame_ids))

    def load(self, token: str) -> Frame:
        """The sample ``token`` (``ds[i]`` / ``ds[token]``)."""
        return load_nuscenes_sample(self.nusc, token, load_images=self.load_images)


def dangling_reference(tables: Path, token: str) -> DataFormatError:
    """The error of a token that a record of the tables in ``tables`` names but no table holds: the
    table file, the record and its field (or, when no record names it, the token alone)."""
    for table in TABLES:
        path = tables / f"{table}.json"
        records = json.loads(path.read_text(encoding=TEXT_ENCODING)) if path.is_file() else []
        for record in records if isinstance(records, list) else []:
            for key, value in record.items():
                if (key.endswith("_token") and value == token) or (key.endswith("_tokens") and token in value):
                    return DataFormatError(path, f"record {record.get('token')!r}: {key} {token!r} is in no table")
    return DataFormatError(tables, f"token {token!r} is named by a record but held by no table")


def write_tables(root: str | os.PathLike, version: str, tables: Mapping[str, list[dict]]) -> dict[str, Path]:
    """Write the ``TABLES`` of a nuScenes release as ``root/<version>/<table>.json``, each atomically."""
    missing = [name for name in TABLES if name not in tables]
    if missing:
        raise ValueError(f"nuScenes tables missing: {', '.join(missing)}")
    folder = Path(root) / version
    return {name: atomic_write_text(folder / f"{name}.json", json.dumps(tables[name], indent=0) + "\n")
            for name in TABLES}
