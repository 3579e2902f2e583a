"""Inputs that cannot be right are refused (or warned about) with the file named, and output
folders that this tool did not write are never written into."""
from __future__ import annotations

import shutil

import pytest
from PIL import Image

from bfr.cli import main
from bfr.data._io import OutputFolderError
from bfr.data.errors import DataFormatError
from bfr.data.kitti import KittiDataset, read_calib, read_label


@pytest.fixture()
def root(kitti_fixture_root, tmp_path):
    """A writable copy of the two real KITTI fixture frames."""
    out = tmp_path / "kitti"
    shutil.copytree(kitti_fixture_root, out)
    return out


def replace_in_line(path, lineno: int, column: int, value: str) -> None:
    lines = path.read_text().splitlines()
    tokens = lines[lineno - 1].split()
    tokens[column] = value
    lines[lineno - 1] = " ".join(tokens)
    path.write_text("\n".join(lines) + "\n")


def test_nan_in_p2_is_refused_naming_file_line_and_key(root, capsys):
    calib = root / "training" / "calib" / "000008.txt"
    replace_in_line(calib, 3, 1, "nan")  # P2's f_u
    with pytest.raises(DataFormatError, match=r"000008.txt:3: P2 has a NaN or inf value"):
        read_calib(calib)
    assert main(["data", "info", str(root), "--no-images"]) == 1
    assert "000008.txt:3: P2 has a NaN or inf value" in capsys.readouterr().out


def test_image_that_does_not_fit_its_calibration(root, capsys):
    image = root / "training" / "image_2" / "000008.png"
    rgb = Image.open(image).convert("RGB")
    rgb.resize((rgb.width // 2, rgb.height // 2)).save(image)  # half size: c_u 609.6 of W 621
    assert main(["data", "info", str(root), "--no-images"]) == 0
    out = capsys.readouterr().out
    assert "warning: " in out and "000008.png: image is 187x621, but the P2 principal point (609.6, 172.9)" in out
    rgb.resize((300, 100)).save(image)  # the principal point lies outside the image
    with pytest.raises(DataFormatError, match=r"000008.png: image is 100x300, .* lies outside it"):
        KittiDataset(root, "val", load_images=False)["000008"]


@pytest.mark.parametrize("value, message", [("nan", "non-finite value 'nan'"), ("-1.50", "negative dimensions")])
def test_bad_label_dimensions_are_refused_by_dataset_info_and_corrupt(root, tmp_path, capsys, value, message):
    label = root / "training" / "label_2" / "000008.txt"
    replace_in_line(label, 2, 9, value)  # the second object's width
    with pytest.raises(DataFormatError, match=r"000008.txt:2: column 10 \(width\)"):
        KittiDataset(root, "val")["000008"]
    assert main(["data", "info", str(root), "--no-images"]) == 1
    assert message in capsys.readouterr().out
    with pytest.raises(DataFormatError, match=message):
        main(["corrupt", "--data", str(root), "--out", str(tmp_path / "c"), "--names", "density",
              "--severities", "1", "--workers", "1"])


def test_dontcare_rows_keep_their_sentinels(kitti_fixture_root):
    annos = read_label(kitti_fixture_root / "training" / "label_2" / "000008.txt")
    assert (annos["dimensions"][annos["name"] == "DontCare"] == -1).all()


def test_lowercase_or_unknown_class_is_warned_about(root):
    label = root / "training" / "label_2" / "000008.txt"
    replace_in_line(label, 1, 0, "car")
    replace_in_line(label, 2, 0, "Lorry")
    with pytest.warns(UserWarning) as caught:
        annos = read_label(label)
    messages = [str(w.message) for w in caught]
    assert any("000008.txt:1: class 'car' is not a KITTI class (did you mean 'Car'?)" in m for m in messages)
    assert any("000008.txt:2: class 'Lorry' is not a KITTI class (known: Car," in m for m in messages)
    assert annos["name"][0] == "car"  # kept as written, not silently renamed


def test_empty_point_file_is_reported_not_averaged_to_nan(root, capsys):
    (root / "training" / "velodyne" / "000000.bin").write_bytes(b"")
    with _no_runtime_warning():
        assert main(["data", "info", str(root), "--no-images"]) == 0
    out = capsys.readouterr().out
    assert "nan" not in out
    assert "points inside image_2: 99.9%" in out  # 17221 / 17238 of the frame that has points
    assert "warning: 1 frame(s) have no points, e.g. " in out and "000000.bin" in out


class _no_runtime_warning:
    """Fail on a RuntimeWarning (numpy's 'Mean of empty slice') inside the block."""

    def __enter__(self):
        import warnings

        self._ctx = warnings.catch_warnings()
        self._ctx.__enter__()
        warnings.simplefilter("error", RuntimeWarning)

    def __exit__(self, *exc):
        return self._ctx.__exit__(*exc)


def test_sim_refuses_a_kitti_root(root):
    from bfr.sim.generate import write_dataset

    before = (root / "ImageSets" / "val.txt").read_text()
    with pytest.raises(OutputFolderError, match="not empty and not written by bfr sim"):
        write_dataset(root, n_train=1, n_val=1, progress=False)
    assert (root / "ImageSets" / "val.txt").read_text() == before
    assert sorted(p.name for p in root.iterdir()) == ["ImageSets", "training"]


def test_corrupt_refuses_another_kitti_root_as_output(root, kitti_fixture_root, tmp_path):
    target = tmp_path / "other"
    shutil.copytree(kitti_fixture_root, target)
    (target / "ImageSets" / "val.txt").write_text("000008\n")
    with pytest.raises(OutputFolderError, match="not empty and not written by bfr corrupt"):
        main(["corrupt", "--data", str(root), "--out", str(target), "--names", "density", "--severities", "1",
              "--workers", "1"])
    assert (target / "ImageSets" / "val.txt").read_text() == "000008\n"
    assert not (target / "kitti_c").exists()
    # into the source root itself, or a folder of its own, it still writes
    assert main(["corrupt", "--data", str(root), "--out", str(root), "--names", "density", "--severities", "1",
                 "--workers", "1"]) == 0
    assert main(["corrupt", "--data", str(root), "--out", str(root), "--names", "density", "--severities", "2",
                 "--workers", "1"]) == 0
    assert KittiDataset(root, "val", corruption="density", severity=2).frame_ids == ["000000", "000008"]


def test_a_frame_id_that_leaves_the_folder_is_refused(root, tmp_path):
    (root / "ImageSets" / "val.txt").write_text("000008\n../../../../escaped\n")
    with pytest.raises(DataFormatError, match=r"val.txt:2: frame id '../../../../escaped' cannot be a file name"):
        KittiDataset(root, "val")
    with pytest.raises(DataFormatError, match="cannot be a file name"):
        main(["corrupt", "--data", str(root), "--out", str(tmp_path / "c"), "--names", "density",
              "--severities", "1", "--workers", "1"])
    assert not list(tmp_path.rglob("escaped*"))
