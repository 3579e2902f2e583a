"""``bfr data info`` on the real fixtures and on a broken copy."""
from __future__ import annotations

import shutil

from bfr.cli import main


def test_data_info_kitti(kitti_fixture_root, capsys):
    assert main(["data", "info", str(kitti_fixture_root)]) == 0
    out = capsys.readouterr().out
    assert "frames: 2\n" in out and "min 800, max 17238" in out
    assert "objects: Car 6, Pedestrian 1" in out and "370x1224 (1), 375x1242 (1)" in out
    assert "points inside image_2: 99.8%" in out  # (17221/17238 + 798/800) / 2


def test_data_info_nuscenes(nuscenes_fixture_root, capsys):
    assert main(["data", "info", str(nuscenes_fixture_root / "sample_info.json"), "--no-images"]) == 0
    out = capsys.readouterr().out
    assert "points per frame: mean 34688" in out and "pedestrian 30" in out and "CAM_BACK 900x1600" in out


def test_data_info_names_the_bad_file(kitti_fixture_root, tmp_path, capsys):
    root = tmp_path / "kitti"
    shutil.copytree(kitti_fixture_root, root)
    label = root / "training" / "label_2" / "000008.txt"
    lines = label.read_text().splitlines(keepends=True)
    label.chmod(0o644)
    label.write_text("".join(lines[:2]) + lines[2].replace("1.44", "x1.44") + "".join(lines[3:]))
    assert main(["data", "info", str(root), "--no-images"]) == 1
    assert "000008.txt:3: column 10 (width) is not a number: 'x1.44'" in capsys.readouterr().out
