"""FrameDataset seeding on small synthetic frames: per sample, never per worker."""
from __future__ import annotations

import numpy as np
from torch.utils.data import DataLoader

from bfr.data import Boxes3D, Frame
from bfr.data.dataset import FrameDataset, seed_worker


def drop_half(frame: Frame, rng: np.random.Generator) -> Frame:
    """A random transform: keep a random half of the points."""
    keep = rng.random(len(frame.points)) < 0.5
    return frame.replace(points=frame.points[keep])


def small_frames(count: int = 6) -> list[Frame]:
    gen = np.random.default_rng(7)
    return [Frame(frame_id=f"{i:06d}", points=gen.normal(size=(50 + 10 * i, 4)).astype(np.float32),
                  images={"image_2": np.full((4 + i % 2, 6, 3), i, np.uint8)},
                  boxes=Boxes3D(gen.normal(size=(i % 3, 7)))) for i in range(count)]


def test_seeding_is_per_sample_not_per_worker():
    source = small_frames()
    dataset = FrameDataset(source, transform=drop_half, seed=3)

    def run(workers: int) -> list[np.ndarray]:
        loader = DataLoader(dataset, batch_size=2, num_workers=workers, collate_fn=list, worker_init_fn=seed_worker)
        return [frame.points for batch in loader for frame in batch]

    serial, parallel = run(0), run(2)
    assert len(serial) == 6 and all(np.array_equal(s, p) for s, p in zip(serial, parallel))
    # The realization is the one default_rng([seed, epoch, index]) gives.
    keep = np.random.default_rng([3, 0, 1]).random(len(source[1].points)) < 0.5
    assert np.array_equal(serial[1], source[1].points[keep])
    # Another epoch or seed draws differently; the input frames are never modified.
    dataset.set_epoch(1)
    assert not np.array_equal(run(0)[0], serial[0])
    assert not np.array_equal(FrameDataset(source, drop_half, seed=4)[1].points,
                              FrameDataset(source, drop_half, seed=3)[1].points)
    assert np.array_equal(source[1].points, small_frames()[1].points)
