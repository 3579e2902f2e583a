"""``bfr corrupt``: the written KITTI-C copy reads back as the registry's output, byte for byte;
resume skips finished work; workers do not change bytes; ``bfr corrupt show`` renders a figure."""
from __future__ import annotations

import argparse
import json

import numpy as np
import pytest
from PIL import Image

from bfr.cli import build_parser, main
from bfr.corrupt import apply
from bfr.corrupt.cli import parse_severities
from bfr.data.kitti import KittiDataset, kittic_frame_dir


def _run(fixture, out, *extra: str) -> int:
    return main(["corrupt", "--data", str(fixture), "--out", str(out), "--workers", "1", *extra])


@pytest.fixture(scope="module")
def written(kitti_fixture_root, tmp_path_factory):
    out = tmp_path_factory.mktemp("kittic")
    assert _run(kitti_fixture_root, out, "--names", "gaussian_c,density", "--severities", "1-2",
                "--seed", "4") == 0
    return out


def test_parse_severities():
    assert parse_severities("1-5") == (1, 2, 3, 4, 5)
    assert parse_severities("1,3,5") == (1, 3, 5)
    assert parse_severities("2") == (2,)
    assert parse_severities("1-2,5") == (1, 2, 5)
    with pytest.raises(ValueError, match="expected"):
        parse_severities("one")
    with pytest.raises(ValueError, match="the range 5-1 selects nothing"):
        parse_severities("5-1")


def test_copy_reads_back_as_the_registry_output(written, kitti_fixture_root):
    clean = KittiDataset(kitti_fixture_root, split="val")
    for name, modality_part in (("gaussian_c", "image_2"), ("density", "velodyne")):
        for s in (1, 2):
            ds = KittiDataset(written, split="val", corruption=name, severity=s)
            assert len(ds) == 2
            for fid in ("000000", "000008"):
                expect = apply(clean[fid], name, s, seed=4)
                got = ds[fid]
                assert np.array_equal(got.images["image_2"], expect.images["image_2"])
                assert np.array_equal(got.points, expect.points)
                assert (kittic_frame_dir(written, name, s) / modality_part).is_dir()
    # a camera corruption writes only images; the LiDAR one its points and labels
    assert not (kittic_frame_dir(written, "gaussian_c", 1) / "velodyne").exists()
    assert not (kittic_frame_dir(written, "density", 1) / "image_2").exists()
    labels = KittiDataset(written, split="val", corruption="density", severity=2)["000008"].labels
    assert np.array_equal(labels["name"], clean["000008"].labels["name"])
    manifest = json.loads((written / "kitti_c" / "manifest.json").read_text())
    source = manifest.pop("source")  # what the copy was made from: the root and each frame's files
    assert manifest == {"seed": 4, "split": "val", "corruptions": {"density": [1, 2], "gaussian_c": [1, 2]}}
    assert source["data"] == str(kitti_fixture_root.resolve()) and set(source["frames"]) == {"000000", "000008"}


def test_names_comma_separated_like_grid(written, kitti_fixture_root):
    """``--names a,b`` (the grid's spelling) plans a job per name: both removed outputs come back, byte for
    byte."""
    victims = [kittic_frame_dir(written, "gaussian_c", 1) / "image_2" / "000008.png",
               kittic_frame_dir(written, "density", 1) / "velodyne" / "000008.bin"]
    before = {v: v.read_bytes() for v in victims}
    for v in victims:
        v.unlink()
    assert _run(kitti_fixture_root, written, "--names", "gaussian_c,density", "--severities", "1-2",
                "--seed", "4") == 0
    assert all(v.is_file() and v.read_bytes() == before[v] for v in victims)


def test_resume_skips_finished_and_redoes_missing(written, kitti_fixture_root):
    files = sorted(p for p in (written / "kitti_c").rglob("*") if p.is_file() and p.suffix != ".json")
    stamps = {p: p.stat().st_mtime_ns for p in files}
    victim = kittic_frame_dir(written, "density", 2) / "velodyne" / "000008.bin"
    victim.unlink()  # as if the run had been killed before this file
    assert _run(kitti_fixture_root, written, "--names", "gaussian_c,density", "--severities", "1-2",
                "--seed", "4") == 0
    assert victim.is_file()
    redone = kittic_frame_dir(written, "density", 2)
    others = [p for p in files if not (p.is_relative_to(redone) and p.stem == "000008")]
    assert len(others) == len(files) - 2  # velodyne + label_2 of the unfinished (frame, corruption, severity)
    assert all(p.stat().st_mtime_ns == stamps[p] for p in others)
    expect = apply(KittiDataset(kitti_fixture_root, split="val")["000008"], "density", 2, seed=4)
    got = KittiDataset(written, split="val", corruption="density", severity=2)["000008"]
    assert np.array_equal(got.points, expect.points)


def test_another_seed_is_refused_unless_overwrite(written, kitti_fixture_root):
    with pytest.raises(ValueError, match="seed 4"):
        _run(kitti_fixture_root, written, "--names", "gaussian_c", "--severities", "1", "--seed", "5")


def test_workers_give_the_same_bytes(kitti_fixture_root, tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    args = ["--names", "uniform_c,crosstalk", "--severities", "3"]
    assert _run(kitti_fixture_root, a, *args) == 0
    assert main(["corrupt", "--data", str(kitti_fixture_root), "--out", str(b), "--workers", "2", *args]) == 0
    fa = sorted(p.relative_to(a) for p in (a / "kitti_c").rglob("*") if p.is_file())
    fb = sorted(p.relative_to(b) for p in (b / "kitti_c").rglob("*") if p.is_file())
    assert fa == fb and len(fa) >= 7
    assert all((a / p).read_bytes() == (b / p).read_bytes() for p in fa)


def test_moved_boxes_rewrite_the_labels(kitti_fixture_root, tmp_path):
    assert _run(kitti_fixture_root, tmp_path, "--names", "rotation", "--severities", "5", "--frame-ids", "000008") == 0
    clean = KittiDataset(kitti_fixture_root, split="val")["000008"]
    expect = apply(clean, "rotation", 5, seed=0)
    folder = kittic_frame_dir(tmp_path, "rotation", 5) / "label_2" / "000008.txt"
    assert folder.is_file()
    from bfr.data.kitti import read_label

    annos = read_label(folder)
    keep = annos["name"] != "DontCare"
    # label files keep 2 decimals: locations agree to 0.005 m, yaw to 0.005 rad
    loc = annos["location"][keep]
    from bfr.data.boxes import Boxes3D

    back = Boxes3D.from_kitti_camera(annos["dimensions"][keep], loc, annos["rotation_y"][keep], clean.calib)
    assert np.allclose(back.tensor[:, :3], expect.boxes.tensor[:, :3], atol=0.01)
    assert np.array_equal(annos["bbox"][keep], clean.labels["bbox"])


def test_a_failing_corruption_names_frame_and_entry(kitti_fixture_root, tmp_path):
    # MultiCorrupt temporal misalignment needs the previous sample, which KITTI frames do not carry
    with pytest.raises(RuntimeError, match=r"frame 00000[08], mc_temporal_misalignment severity 1: ValueError"):
        _run(kitti_fixture_root, tmp_path, "--names", "mc_temporal_misalignment", "--severities", "1")
    # the manifest was written before any frame: a resume with another seed is refused
    with pytest.raises(ValueError, match="seed 0"):
        _run(kitti_fixture_root, tmp_path, "--names", "gaussian_c", "--severities", "1", "--seed", "2")


def test_unknown_frame_and_name(kitti_fixture_root, tmp_path):
    with pytest.raises(KeyError, match="val.txt"):
        _run(kitti_fixture_root, tmp_path, "--names", "gaussian_c", "--frame-ids", "999999")
    with pytest.raises(KeyError, match="unknown corruption"):
        _run(kitti_fixture_root, tmp_path, "--names", "no_such_corruption")


def test_show_renders_clean_beside_corrupted(kitti_fixture_root, tmp_path):
    out = tmp_path / "show" / "density.png"
    assert main(["corrupt", "show", "--data", str(kitti_fixture_root), "--frame", "000008",
                 "--name", "density", "--severity", "5", "--out", str(out), "--dpi", "40"]) == 0
    img = np.asarray(Image.open(out).convert("RGB"))
    assert img.shape[0] > 200 and img.shape[1] > 400
    assert img.std() > 10  # not a blank canvas
    assert not list(out.parent.glob(".*tmp*"))  # the temporary file was renamed


def test_show_a_nuscenes_sample(nuscenes_fixture_root, tmp_path):
    out = tmp_path / "drop.png"
    assert main(["corrupt", "show", "--data", str(nuscenes_fixture_root), "--name", "camera_view_drop",
                 "--severity", "1", "--out", str(out), "--dpi", "30"]) == 0
    img = np.asarray(Image.open(out).convert("RGB"))
    # CAM_FRONT is shown and view drop blacks it out: the right-hand image panel holds a black block
    assert (img.max(axis=2) < 10).mean() > 0.02
    with pytest.raises(SystemExit, match="--frame is required"):
        main(["corrupt", "show", "--data", str(tmp_path), "--name", "density", "--out", str(out)])


def test_every_flag_has_help():
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices["corrupt"]
    show = next(a for a in sub._actions if isinstance(a, argparse._SubParsersAction)).choices["show"]
    for p in (sub, show):
        for action in p._actions:
            if action.option_strings:
                assert action.help, f"{action.option_strings} has no help"


def test_corrupt_list_names_every_kitti_c_corruption(capsys):
    kitti_c = {  # the 20 corruptions of the KITTI-C benchmark (Dong et al., CVPR 2023)
        "snow", "rain", "fog", "strong_sunlight", "density", "cutout", "crosstalk", "gaussian_l", "uniform_l",
        "impulse_l", "gaussian_c", "uniform_c", "impulse_c", "moving_object", "motion_blur", "local_density",
        "local_cutout", "local_gaussian", "local_uniform", "local_impulse",
    }
    assert main(["corrupt", "list", "--suite", "kitti-c"]) == 0
    rows = [line.split() for line in capsys.readouterr().out.splitlines()]
    assert {r[0] for r in rows} == kitti_c and len(rows) == 20
    assert all(r[1] in ("camera", "lidar", "both") and r[3] == "1,2,3,4,5" for r in rows)

