"""Training sampler: the paper's probabilities (§4.1), independence of the modalities, determinism
from (seed, frame id, epoch), and that it applies exactly what it reports."""
from __future__ import annotations

import hashlib
import subprocess
import sys

import numpy as np
import pytest

from bfr.corrupt import apply, info, names
from bfr.corrupt.sampler import TRAINING_IMAGE_MIX, CorruptionSampler
from bfr.data import Frame
from bfr.data.kitti import KittiDataset

N_DRAWS = 4000


def _binomial_ok(count: int, n: int, p: float, z: float = 4.5) -> bool:
    return abs(count - n * p) <= z * np.sqrt(n * p * (1 - p))


@pytest.fixture(scope="module")
def records():
    sampler = CorruptionSampler(seed=7)
    return [sampler.draw(f"{i:06d}", epoch=0) for i in range(N_DRAWS)]


def _frame(fid: str = "000123") -> Frame:
    g = np.random.default_rng(0)
    pts = np.concatenate([g.uniform(-40, 40, (3000, 3)), g.uniform(0, 1, (3000, 1))], 1).astype(np.float32)
    return Frame(fid, pts, {"image_2": g.integers(0, 256, (48, 80, 3), dtype=np.uint8)},
                 meta={"forward_axis": "x"})


def test_mix_is_twelve_camera_families():
    assert len(TRAINING_IMAGE_MIX) == 12 == len(set(TRAINING_IMAGE_MIX))
    assert all(info(n).modality == "camera" for n in TRAINING_IMAGE_MIX)
    assert set(names("image-mix")) == set(TRAINING_IMAGE_MIX)  # the registry suite of the mix


def test_default_lidar_pool_is_the_kittic_lidar_rows():
    expected = {"density", "cutout", "crosstalk", "gaussian_l", "uniform_l", "impulse_l", "local_density",
                "local_cutout", "local_gaussian", "local_uniform", "local_impulse"}
    assert set(CorruptionSampler().lidar_names) == expected


def test_paper_probabilities(records):
    cam = [r for r in records if not r.camera_clean]
    assert _binomial_ok(len(cam), N_DRAWS, 0.8)
    assert _binomial_ok(sum(len(r.camera) == 2 for r in cam), len(cam), 0.3)
    assert _binomial_ok(sum(not r.lidar_clean for r in records), N_DRAWS, 0.5)
    assert all(len(r.camera) <= 2 and len(r.lidar) <= 1 for r in records)


def test_modalities_drawn_independently(records):
    both = sum((not r.camera_clean) and (not r.lidar_clean) for r in records)
    assert _binomial_ok(both, N_DRAWS, 0.8 * 0.5)
    # LiDAR rate is the same whether or not the camera was corrupted
    cam_clean = [r for r in records if r.camera_clean]
    assert _binomial_ok(sum(not r.lidar_clean for r in cam_clean), len(cam_clean), 0.5)


def test_families_and_severities_uniform(records):
    applied = [a for r in records for a in r.camera]
    counts = {n: sum(a.name == n for a in applied) for n in TRAINING_IMAGE_MIX}
    assert all(_binomial_ok(c, len(applied), 1 / 12) for c in counts.values()), counts
    sev = [a.severity for r in records for a in r.camera + r.lidar]
    assert set(sev) == {1, 2, 3}
    assert all(_binomial_ok(sev.count(s), len(sev), 1 / 3) for s in (1, 2, 3))
    assert all(r.camera[0].name != r.camera[1].name for r in records if len(r.camera) == 2)


def test_draw_is_deterministic_and_order_free():
    a, b = CorruptionSampler(seed=3), CorruptionSampler(seed=3)
    ids = [f"{i:06d}" for i in range(50)]
    forward = [a.draw(i, 2) for i in ids]
    backward = [b.draw(i, 2) for i in reversed(ids)][::-1]
    assert forward == backward
    assert [a.draw(i, 3) for i in ids] != forward  # a new epoch, a new draw
    assert [CorruptionSampler(seed=4).draw(i, 2) for i in ids] != forward


def test_applies_exactly_what_it_records():
    sampler = CorruptionSampler(seed=11)
    frame = _frame()
    pristine = _frame()
    seen = set()
    for epoch in range(40):
        out, rec = sampler(frame, epoch)
        ref = frame
        for a in rec.camera + rec.lidar:  # independent replay through the registry
            ref = apply(ref, a.name, a.severity, seed=a.seed)
        assert np.array_equal(out.points, ref.points)
        assert np.array_equal(out.images["image_2"], ref.images["image_2"])
        if rec.camera_clean:
            assert out.images["image_2"] is frame.images["image_2"]
        else:
            assert not np.array_equal(out.images["image_2"], frame.images["image_2"])
        if rec.lidar_clean:
            assert out.points is frame.points
        seen.add((rec.camera_clean, rec.lidar_clean))
    assert len(seen) == 4  # every clean / corrupted combination occurred
    assert np.array_equal(frame.points, pristine.points)  # the input is never modified
    assert np.array_equal(frame.images["image_2"], pristine.images["image_2"])


def test_record_to_dict_has_clean_masks():
    d = CorruptionSampler(seed=0).draw("000001", 0).to_dict()
    assert set(d) == {"frame_id", "epoch", "camera", "lidar", "camera_clean", "lidar_clean"}
    assert d["camera_clean"] == (d["camera"] == [])


def test_same_bytes_in_another_process(kitti_fixture_root):
    frame = KittiDataset(kitti_fixture_root, split="val")["000008"]

    def digest(f: Frame) -> str:
        return hashlib.sha256(f.points.tobytes() + f.images["image_2"].tobytes()).hexdigest()

    here = digest(CorruptionSampler(seed=5, camera_p=1.0, lidar_p=1.0)(frame, 1)[0])
    code = (
        "import hashlib; from bfr.data.kitti import KittiDataset; from bfr.corrupt.sampler import CorruptionSampler\n"
        f"f = KittiDataset({str(kitti_fixture_root)!r}, split='val')['000008']\n"
        "o = CorruptionSampler(seed=5, camera_p=1.0, lidar_p=1.0)(f, 1)[0]\n"
        "print(hashlib.sha256(o.points.tobytes() + o.images['image_2'].tobytes()).hexdigest())\n"
    )
    there = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert there == here


def test_paper_recipes():
    kitti, nus = CorruptionSampler.paper("kitti", seed=1), CorruptionSampler.paper("nuscenes", seed=1)
    assert (kitti.camera_p, kitti.compose_p, kitti.lidar_p, kitti.severities) == (0.8, 0.3, 0.5, (1, 2, 3))
    assert (nus.camera_p, nus.lidar_p, nus.severities) == (0.3, 0.3, (1, 2, 3))
    assert {"fov_lost", "motion_compensation"} <= set(nus.lidar_names)  # nuScenes-C LiDAR rows
    assert "fov_lost" not in kitti.lidar_names
    with pytest.raises(ValueError, match="known: kitti, nuscenes"):
        CorruptionSampler.paper("waymo")


def test_bad_configuration_is_rejected():
    with pytest.raises(ValueError, match="modality 'lidar'"):
        CorruptionSampler(camera_names=["gaussian_l", "gaussian_c"])
    with pytest.raises(ValueError, match="modality 'camera'"):
        CorruptionSampler(lidar_names=["gaussian_c"])
    with pytest.raises(ValueError, match="probability"):
        CorruptionSampler(camera_p=1.5)
    with pytest.raises(ValueError, match="severity"):
        CorruptionSampler(severities=(6,))
    with pytest.raises(KeyError, match="unknown corruption"):
        CorruptionSampler(lidar_names=["no_such_thing"])
