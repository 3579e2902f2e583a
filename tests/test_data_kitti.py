"""KITTI readers, writers, KittiDataset, KITTI-C layouts and bad-input errors, on the real fixtures."""
from __future__ import annotations

import filecmp
import shutil

import numpy as np
import pytest

from bfr.data import DataFormatError, Frame
from bfr.data import kitti


@pytest.fixture(scope="module")
def dataset(kitti_fixture_root):
    return kitti.KittiDataset(kitti_fixture_root, split="val")


def test_load_every_frame(dataset):
    assert len(dataset) == 2 and dataset.frame_ids == ["000000", "000008"]
    sizes = {"000000": (800, (370, 1224), ["Pedestrian"], 0), "000008": (17238, (375, 1242), ["Car"] * 6, 4)}
    for frame in dataset:
        n_points, shape, names, n_dontcare = sizes[frame.frame_id]
        assert isinstance(frame, Frame)
        assert frame.points.shape == (n_points, 4) and frame.points.dtype == np.float32
        assert frame.images["image_2"].shape == (*shape, 3) and frame.images["image_2"].dtype == np.uint8
        assert frame.meta["image_shape"] == shape and frame.meta["forward_axis"] == "x"
        assert frame.labels["name"].tolist() == names and len(frame.boxes) == len(names)
        assert frame.meta["dontcare_bbox"].shape == (n_dontcare, 4)
        assert isinstance(frame.calib, kitti.KittiCalib)
        assert (frame.points[:, 3] >= 0).all() and (frame.points[:, 3] <= 1).all()
    by_id = dataset["000008"]
    assert np.array_equal(by_id.points, dataset[1].points) and np.array_equal(by_id.points, dataset[-1].points)
    with pytest.raises(KeyError, match="000123"):
        dataset["000123"]


def test_read_label_values(kitti_fixture_root):
    annos = kitti.read_label(kitti_fixture_root / "training" / "label_2" / "000008.txt")
    assert len(annos["name"]) == 10 and (annos["name"] == "DontCare").sum() == 4
    # First line: Car 0.88 3 -0.69 0.00 192.37 402.31 374.00 1.60 1.57 3.23 -2.70 1.74 3.68 -1.29
    assert annos["truncated"][0] == 0.88 and annos["occluded"][0] == 3 and annos["alpha"][0] == -0.69
    assert annos["bbox"][0].tolist() == [0.0, 192.37, 402.31, 374.0]
    assert annos["dimensions"][0].tolist() == [3.23, 1.60, 1.57]  # l, h, w
    assert annos["location"][0].tolist() == [-2.70, 1.74, 3.68] and annos["rotation_y"][0] == -1.29
    assert annos["occluded"].dtype.kind == "i" and (annos["score"] == 0).all()
    # DontCare sentinels.
    assert annos["location"][-1].tolist() == [-1000] * 3 and annos["occluded"][-1] == -1


def test_frame_annos_are_the_label_file_rows(dataset, kitti_fixture_root):
    for fid in dataset.frame_ids:
        annos = kitti.frame_annos(dataset[fid])
        file_rows = kitti.read_label(kitti_fixture_root / "training" / "label_2" / f"{fid}.txt")
        assert set(annos) == set(file_rows)
        for key, rows in file_rows.items():
            assert np.array_equal(annos[key], rows), (fid, key)


def test_frame_boxes_match_labels(dataset):
    frame = dataset["000008"]
    dims, loc, rot_y = frame.boxes.to_kitti_camera(frame.calib)
    assert np.allclose(dims, frame.labels["dimensions"], atol=1e-5)
    assert np.allclose(loc, frame.labels["location"], atol=1e-5)
    assert np.allclose(rot_y, frame.labels["rotation_y"], atol=1e-6)


def test_label_files_round_trip_byte_identical(kitti_eval_vectors, kitti_fixture_root):
    """Ground-truth (2 decimals) and result files (16 columns) of the evaluator test vectors and the
    fixtures' labels are reproduced byte for byte by read_label -> format_label."""
    files = [(p, False, None) for p in (kitti_fixture_root / "training" / "label_2").glob("*.txt")]
    for name in ("set_a", "set_b"):
        files += [(p, False, None) for p in sorted((kitti_eval_vectors / name / "gt").glob("*.txt"))]
        files += [(p, True, 2) for p in sorted((kitti_eval_vectors / name / "dt").glob("*.txt"))]
    assert len(files) == 1202
    for path, result, decimals in files:
        annos = kitti.read_label(path)
        assert kitti.format_label(annos, result=result, decimals=decimals) == path.read_text(), path
    scored = kitti.read_label(kitti_eval_vectors / "set_a" / "dt" / "000000.txt")
    assert scored["score"][0] == 0.2771


def test_result_file_default_precision(tmp_path):
    """Detections without truncated / occluded get OpenPCDet's "-1 -1" and 4 decimals."""
    annos = {"name": np.array(["Car"]), "alpha": np.array([-1.5]), "bbox": np.array([[1, 2, 3, 4.56789]]),
             "dimensions": np.array([[3.9, 1.5, 1.6]]), "location": np.array([[1, 1.65, 20]]),
             "rotation_y": np.array([0.25]), "score": np.array([0.87654])}
    path = kitti.write_result(tmp_path / "000001.txt", annos)
    assert path.read_text() == ("Car -1 -1 -1.5000 1.0000 2.0000 3.0000 4.5679 1.5000 1.6000 3.9000 "
                                "1.0000 1.6500 20.0000 0.2500 0.8765\n")
    back = kitti.read_label(path)
    assert back["score"].tolist() == [0.8765] and back["dimensions"].tolist() == [[3.9, 1.5, 1.6]]


def test_write_dataset_and_read_back(dataset, kitti_fixture_root, tmp_path):
    first, second = tmp_path / "a", tmp_path / "b"
    for frame in dataset:
        kitti.write_frame(first, frame)
    kitti.write_imagesets(first, {"val": dataset.frame_ids})
    # Text and binary files equal the official ones byte for byte; PNG pixels are identical.
    assert filecmp.cmp(first / "ImageSets" / "val.txt", kitti_fixture_root / "ImageSets" / "val.txt", shallow=False)
    for part, ext in (("velodyne", "bin"), ("calib", "txt"), ("label_2", "txt")):
        for fid in dataset.frame_ids:
            assert filecmp.cmp(first / "training" / part / f"{fid}.{ext}",
                               kitti_fixture_root / "training" / part / f"{fid}.{ext}", shallow=False), (part, fid)
    reread = kitti.KittiDataset(first, "val")
    for original, frame in zip(dataset, reread):
        assert np.array_equal(original.images["image_2"], frame.images["image_2"])
        assert np.array_equal(original.points, frame.points)
        assert np.array_equal(original.boxes.tensor, frame.boxes.tensor)
        kitti.write_frame(second, frame)
    kitti.write_imagesets(second, {"val": reread.frame_ids})
    written = sorted(p.relative_to(first) for p in first.rglob("*") if p.is_file())
    assert len(written) == 9
    assert written == sorted(p.relative_to(second) for p in second.rglob("*") if p.is_file())
    for rel in written:
        assert filecmp.cmp(first / rel, second / rel, shallow=False), rel


def test_kittic_project_layout(dataset, kitti_fixture_root, tmp_path):
    root = tmp_path / "kitti"
    shutil.copytree(kitti_fixture_root, root)
    for frame in dataset:
        corrupted = frame.replace(points=frame.points + np.float32([0, 0, 1, 0]),
                                  images={"image_2": 255 - frame.images["image_2"]})
        kitti.write_kittic_frame(root, "fog", 3, corrupted)
    assert (root / "kitti_c" / "fog" / "3" / "velodyne" / "000008.bin").is_file()
    assert kitti.kittic_frame_dir(root, "fog", 3) == root / "kitti_c" / "fog" / "3"
    ds = kitti.KittiDataset(root, "val", corruption="fog", severity=3)
    for clean, frame in zip(dataset, ds):
        assert np.array_equal(frame.points[:, 2], clean.points[:, 2] + 1)
        assert np.array_equal(frame.images["image_2"], 255 - clean.images["image_2"])
        assert np.array_equal(frame.boxes.tensor, clean.boxes.tensor)  # labels and calib shared
        assert frame.meta["corruption"] == "fog" and frame.meta["severity"] == 3
    # A corruption folder that lacks one frame's file is an error, never a silent clean fallback.
    (root / "kitti_c" / "fog" / "3" / "velodyne" / "000008.bin").unlink()
    with pytest.raises(DataFormatError, match=r"val\.txt:2: frame id '000008'.*kitti_c/fog/3/velodyne"):
        kitti.KittiDataset(root, "val", corruption="fog", severity=3)
    with pytest.raises(FileNotFoundError, match="no KITTI-C folder for corruption 'snow' severity 1"):
        kitti.KittiDataset(root, "val", corruption="snow", severity=1)


def test_kittic_release_layout(dataset, kitti_fixture_root, tmp_path):
    """A KITTI-C release unpacked elsewhere: <kittic_root>/<corruption>/<severity>/velodyne/..."""
    release = tmp_path / "KITTI-C"
    for frame in dataset:
        kitti.write_frame(release / "gaussian_noise" / "2", frame.replace(points=frame.points * 2),
                          split=None, parts=("velodyne",))
    ds = kitti.KittiDataset(kitti_fixture_root, "val", corruption="gaussian_noise", severity=2, kittic_root=release)
    frame = ds["000008"]
    assert np.array_equal(frame.points, dataset["000008"].points * 2)
    assert frame.meta["paths"]["image_2"] == kitti_fixture_root / "training" / "image_2" / "000008.png"


# ----- bad input ----------------------------------------------------------------------------------
def test_bad_bin_size(tmp_path):
    path = tmp_path / "000001.bin"
    path.write_bytes(b"\0" * 20)
    with pytest.raises(DataFormatError, match=r"000001\.bin: size 20 bytes is not a multiple of 16"):
        kitti.read_points(path)
    assert kitti.read_points(path, num_features=5).shape == (1, 5)


def test_nonfinite_points(tmp_path):
    points = np.arange(40, dtype=np.float32).reshape(10, 4)
    points[3, 1], points[7, 3] = np.nan, np.inf
    path = kitti.write_points(tmp_path / "000002.bin", points)
    with pytest.raises(DataFormatError, match=r"000002\.bin: 2 of 10 points have NaN/inf values \(first at row 3\)"):
        kitti.read_points(path)
    with pytest.warns(UserWarning, match="dropped 2 of 10 points"):
        kept = kitti.read_points(path, nonfinite="drop")
    assert np.array_equal(kept, np.delete(points, [3, 7], axis=0))


@pytest.mark.parametrize("line, message", [
    ("Car 0.00 0 1.0 1 2 3 4 1.5 1.6 3.9 1 2 3", r":2: expected 15 columns like the first line, got 14"),
    ("Car 0.00 0 1.0 1 2 3 4 1.5 wide 3.9 1 2 3 0.1", r":2: column 10 \(width\) is not a number: 'wide'"),
    ("Car 0.00 0.5 1.0 1 2 3 4 1.5 1.6 3.9 1 2 3 0.1", r":2: column 3 \(occluded\) is not an integer"),
])
def test_bad_label_lines(tmp_path, line, message):
    path = tmp_path / "000003.txt"
    path.write_text("Car 0.00 0 1.0 1 2 3 4 1.5 1.6 3.9 1 2 3 0.1\n" + line + "\n")
    with pytest.raises(DataFormatError, match=r"000003\.txt" + message):
        kitti.read_label(path)
    path.write_text("Car 0.00 0 1.0\n")
    with pytest.raises(DataFormatError, match=r"000003\.txt:1: expected 15 \(label\) or 16 \(result\) columns, got 4"):
        kitti.read_label(path)


def test_empty_label_file(tmp_path):
    path = tmp_path / "000004.txt"
    path.write_text("")
    annos = kitti.read_label(path)
    assert annos["bbox"].shape == (0, 4) and annos["dimensions"].shape == (0, 3) and len(annos["name"]) == 0
    assert kitti.format_label(annos) == ""


def test_bad_calib(kitti_fixture_root, tmp_path):
    text = (kitti_fixture_root / "training" / "calib" / "000008.txt").read_text().splitlines(keepends=True)
    path = tmp_path / "000005.txt"
    path.write_text("".join(line for line in text if not line.startswith("Tr_velo_to_cam")))
    with pytest.raises(DataFormatError, match=r"000005\.txt: missing calib key\(s\): Tr_velo_to_cam"):
        kitti.read_calib(path)
    path.write_text("".join(text[:4]) + "R0_rect: 1 0 0 0 1 0 0 0\n" + "".join(text[5:]))
    with pytest.raises(DataFormatError, match=r"000005\.txt:5: R0_rect needs 9 numbers \(3x3\), got 8"):
        kitti.read_calib(path)
    path.write_text("".join(text[:2]) + "P2: " + "x " * 12 + "\n" + "".join(text[3:]))
    with pytest.raises(DataFormatError, match=r"000005\.txt:3: P2 has a non-numeric value"):
        kitti.read_calib(path)


def test_bad_image(tmp_path):
    path = tmp_path / "000006.png"
    path.write_bytes(b"\x89PNG\r\n\x1a\n this is not an image")
    with pytest.raises(DataFormatError, match=r"000006\.png: cannot decode image"):
        kitti.read_image(path)
    with pytest.raises(DataFormatError, match=r"000006\.png: cannot decode image"):
        kitti.read_image_shape(path)


def test_imageset_id_without_files(kitti_fixture_root, tmp_path):
    root = tmp_path / "kitti"
    shutil.copytree(kitti_fixture_root, root)
    (root / "ImageSets" / "val.txt").write_text("000000\n\n000008\n000042\n")
    with pytest.raises(DataFormatError, match=r"val\.txt:4: frame id '000042' is listed but .*velodyne/000042\.bin"):
        kitti.KittiDataset(root, "val")
    (root / "ImageSets" / "val.txt").write_text("000000\n000008\n000000\n")
    with pytest.raises(DataFormatError, match=r"val\.txt:3: frame id '000000' repeats line 1"):
        kitti.KittiDataset(root, "val")
    with pytest.raises(FileNotFoundError, match=r"ImageSets/train\.txt: no ImageSets file for split 'train'"):
        kitti.KittiDataset(root, "train")


def test_testing_split_has_no_labels(kitti_fixture_root, tmp_path):
    """Split "test" reads ``testing/`` and needs no label_2 (the KITTI test set has none)."""
    root = tmp_path / "kitti"
    for part in ("velodyne", "image_2", "calib"):
        shutil.copytree(kitti_fixture_root / "training" / part, root / "testing" / part)
    kitti.write_imagesets(root, {"test": ["000008"]})
    frame = kitti.KittiDataset(root, "test", load_images=False)["000008"]
    assert frame.boxes is None and frame.labels is None and frame.images == {}
    assert frame.meta["image_shape"] == (375, 1242) and frame.points.shape == (17238, 4)
