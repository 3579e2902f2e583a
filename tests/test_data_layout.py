"""One rule for what a dataset root holds (``bfr.data.layout.detect``): the grid, the trainings and the readers
of a split see the same format and release of the same root."""
from __future__ import annotations

import json
from types import SimpleNamespace

import pytest

from bfr.bench.grid import KittiFormat, NuScenesFormat, format_of, layout_of
from bfr.corrupt.sampler import suite_lidar_names
from bfr.data.kitti import KittiDataset
from bfr.data.layout import MANIFEST, DataLayout, detect, open_split
from bfr.training.corrupted import training_lidar_names


def release(root, *versions):
    for version in versions:
        (root / version).mkdir(parents=True)
        (root / version / "sample.json").write_text("[]")
    return root


def grid_view(root, **kw):
    """What ``bfr grid`` / ``bfr diagnose`` read of a root: their format and release."""
    cfg = SimpleNamespace(data=str(root), version=kw.pop("version", None), **kw)
    return format_of(cfg), layout_of(cfg)


def test_every_command_sees_one_format(tmp_path, kitti_fixture_root):
    # a release folder of any name holding sample.json (not only v1.0-*): nuScenes to the grid and the trainings
    root = release(tmp_path / "tables", "bfr-release")
    assert detect(root) == DataLayout("nuscenes", "bfr-release")
    assert grid_view(root) == (NuScenesFormat, DataLayout("nuscenes", "bfr-release"))
    assert training_lidar_names(root) == suite_lidar_names("nuscenes-c")
    # the KITTI fixture: KITTI to all of them
    assert detect(kitti_fixture_root) == DataLayout("kitti")
    assert grid_view(kitti_fixture_root)[0] is KittiFormat
    assert training_lidar_names(kitti_fixture_root) == suite_lidar_names("kitti-c")
    assert isinstance(open_split(kitti_fixture_root, "val"), KittiDataset)


def test_a_generated_worlds_manifest_comes_first(tmp_path):
    root = release(tmp_path / "world", "v1.0-bfr-sim")
    (root / MANIFEST).write_text(json.dumps({"seed": 0, "format": "kitti"}))
    assert detect(root) == DataLayout("kitti")
    assert grid_view(root)[0] is KittiFormat and training_lidar_names(root) == suite_lidar_names("kitti-c")
    (root / MANIFEST).write_text(json.dumps({"seed": 0, "format": "nuscenes"}))
    assert detect(root) == DataLayout("nuscenes", "v1.0-bfr-sim")
    (root / MANIFEST).write_text(json.dumps({"seed": 0}))  # worlds written before the format was recorded
    assert detect(root).format == "kitti"
    assert detect(root, format="nuscenes") == DataLayout("nuscenes", "v1.0-bfr-sim")  # a given format wins


def test_errors_name_the_root_and_what_to_do(tmp_path):
    root = release(tmp_path / "two", "v1.0-mini", "v1.0-trainval")
    with pytest.raises(ValueError, match=r"two: several nuScenes releases \['v1.0-mini', 'v1.0-trainval'\] "
                                         r"\(folders holding sample.json\); point at a root with one$"):
        detect(root)
    with pytest.raises(ValueError, match="point at a root with one or name one with --version"):
        layout_of(SimpleNamespace(data=str(root), version=None))
    assert detect(root, version="v1.0-mini") == DataLayout("nuscenes", "v1.0-mini")
    with pytest.raises(ValueError, match="--version v1.0-mini given for KITTI data"):
        layout_of(SimpleNamespace(data=str(root), version="v1.0-mini", format="kitti"))
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / MANIFEST).write_text(json.dumps({"format": "nuscenes"}))
    with pytest.raises(ValueError, match="no nuScenes release"):
        detect(empty)
    (empty / MANIFEST).write_text(json.dumps({"format": "waymo"}))
    with pytest.raises(ValueError, match="dataset format 'waymo'; expected one of kitti, nuscenes"):
        detect(empty)
    (empty / MANIFEST).write_text("[1, 2]")
    with pytest.raises(ValueError, match="not a bfr sim manifest"):
        detect(empty)
