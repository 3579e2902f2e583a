"""FrameDataset seeding and collate_frames on the real KITTI frames and small synthetic frames."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from bfr.data import Boxes3D, Frame
from bfr.data.dataset import FrameDataset, collate_frames, seed_worker
from bfr.data.kitti import KittiDataset


def drop_half(frame: Frame, rng: np.random.Generator) -> Frame:
    """A random transform: keep a random half of the points."""
    keep = rng.random(len(frame.points)) < 0.5
    return frame.replace(points=frame.points[keep])


def small_frames(count: int = 6) -> list[Frame]:
    gen = np.random.default_rng(7)
    return [Frame(frame_id=f"{i:06d}", points=gen.normal(size=(50 + 10 * i, 4)).astype(np.float32),
                  images={"image_2": np.full((4 + i % 2, 6, 3), i, np.uint8)},
                  boxes=Boxes3D(gen.normal(size=(i % 3, 7)))) for i in range(count)]


def test_collate_real_frames(kitti_fixture_root):
    frames = list(KittiDataset(kitti_fixture_root, "val"))
    batch = collate_frames(frames)
    assert batch["points"].shape == (800 + 17238, 5) and batch["points"].dtype == torch.float32
    assert batch["num_points"].tolist() == [800, 17238]
    assert batch["points"][:800, 0].eq(0).all() and batch["points"][800:, 0].eq(1).all()
    assert torch.equal(batch["points"][800:, 1:], torch.from_numpy(frames[1].points))
    images = batch["images"]["image_2"]
    assert images.shape == (2, 3, 375, 1242) and images.dtype == torch.uint8
    assert batch["image_shape"]["image_2"].tolist() == [[370, 1224], [375, 1242]]
    assert torch.equal(images[0, :, :370, :1224], torch.from_numpy(frames[0].images["image_2"]).permute(2, 0, 1))
    assert images[0, :, 370:].eq(0).all() and images[0, :, :, 1224:].eq(0).all()
    assert batch["boxes"].shape == (2, 6, 7) and batch["num_boxes"].tolist() == [1, 6]
    assert batch["box_mask"].tolist() == [[True] + [False] * 5, [True] * 6]
    assert batch["boxes"][0, 1:].eq(0).all()
    assert torch.equal(batch["boxes"][1], torch.from_numpy(frames[1].boxes.tensor))
    assert batch["frame_ids"] == ["000000", "000008"]


def test_collate_rejects_mixed_frames():
    a, b = small_frames(2)
    with pytest.raises(ValueError, match="different point widths"):
        collate_frames([a, b.replace(points=np.zeros((3, 5), np.float32))])
    with pytest.raises(ValueError, match="has cameras"):
        collate_frames([a, b.replace(images={})])


def test_seeding_is_per_sample_not_per_worker():
    source = small_frames()
    dataset = FrameDataset(source, transform=drop_half, seed=3)

    def run(workers: int) -> list[torch.Tensor]:
        loader = DataLoader(dataset, batch_size=2, num_workers=workers, collate_fn=collate_frames,
                            worker_init_fn=seed_worker)
        return [batch["points"] for batch in loader]

    serial, parallel = run(0), run(2)
    assert len(serial) == 3 and all(torch.equal(s, p) for s, p in zip(serial, parallel))
    # The realization is the one default_rng([seed, epoch, index]) gives.
    keep = np.random.default_rng([3, 0, 1]).random(len(source[1].points)) < 0.5
    assert torch.equal(serial[0][serial[0][:, 0] == 1, 1:], torch.from_numpy(source[1].points[keep]))
    # Another epoch or seed draws differently; the input frames are never modified.
    dataset.set_epoch(1)
    assert not torch.equal(run(0)[0], serial[0])
    assert not np.array_equal(FrameDataset(source, drop_half, seed=4)[1].points,
                              FrameDataset(source, drop_half, seed=3)[1].points)
    assert np.array_equal(source[1].points, small_frames()[1].points)
