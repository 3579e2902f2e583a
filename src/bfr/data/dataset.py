"""Frames for PyTorch: a ``torch`` Dataset with
per-sample deterministic randomness, and ``collate_frames`` for variable point / box counts.

Seeding: the generator a transform receives depends only on ``(seed, epoch, index)``
(``numpy.random.default_rng([seed, epoch, index])``), never on which worker process loads the
sample, so a batch is the same with 0 or 8 DataLoader workers and across runs.
"""
from __future__ import annotations

import random
from typing import Any, Callable, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from bfr.data.frame import Frame, FrameSource


Transform = Callable[[Frame, np.random.Generator], Frame]


class FrameDataset(Dataset):
    """A ``torch.utils.data.Dataset`` of frames from any indexable ``source`` (``KittiDataset``,
    ``NuScenesDataset``, a list of frames), optionally passed through ``transform(frame, rng)``
    (an augmentation, the training corruption sampler) with ``rng = default_rng([seed, epoch, index])``.

    ``indices`` restricts the dataset to those positions of ``source`` (default: all). Call
    ``set_epoch`` before each epoch's iterator is created (with ``persistent_workers=True`` the workers
    keep the epoch they were started with); a transform with a ``set_epoch`` method is told as well.
    """

    def __init__(self, source: Sequence[Frame], transform: Transform | None = None, seed: int = 0,
                 indices: Sequence[int] | None = None):
        self.source, self.transform, self.seed, self.epoch = source, transform, int(seed), 0
        self.indices = list(range(len(source)) if indices is None else indices)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)
        if hasattr(self.transform, "set_epoch"):
            self.transform.set_epoch(self.epoch)

    def rng_for(self, index: int) -> np.random.Generator:
        """The generator of sample ``index`` in the current epoch."""
        return np.random.default_rng([self.seed, self.epoch, int(index)])

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, index: int) -> Any:
        frame = self.source[self.indices[index]]
        return frame if self.transform is None else self.transform(frame, self.rng_for(index))


def seed_worker(worker_id: int) -> None:
    """``DataLoader(worker_init_fn=seed_worker)``: seed Python's and numpy's global generators from
    the worker's torch seed, for third-party code that draws from them (the project's own
    randomness uses ``FrameDataset.rng_for``)."""
    seed = torch.initial_seed() % 2**32
    random.seed(seed)
    np.random.seed(seed)


def collate_frames(frames: Sequence[Frame]) -> dict[str, Any]:
    """Batch B frames with different point and box counts.

    Returns:
        ``points``: (sum N_b, 1 + C) float32, column 0 the frame's index in the batch (OpenPCDet layout);
        ``num_points``: (B,) int64;
        ``images``: camera -> (B, 3, H_max, W_max) uint8, each image at the top-left, zero padding below
        and right (so pixel coordinates and calibration stay valid); ``image_shape``: camera -> (B, 2)
        int64 original (H, W). Every frame must have the same cameras.
        ``boxes``: (B, M_max, 7) float32 zero-padded, ``box_mask``: (B, M_max) bool, ``num_boxes``: (B,);
        ``frame_ids``: list of str; ``frames``: the frames (calibration, labels, meta).
    """
    if not frames:
        raise ValueError("collate_frames needs at least one frame")
    widths = {f.points.shape[1] for f in frames}
    if len(widths) != 1:
        raise ValueError(f"frames have different point widths {sorted(widths)}: "
                         + ", ".join(f"{f.frame_id}: C={f.points.shape[1]}" for f in frames))
    points = torch.cat([
        torch.cat([torch.full((len(f.points), 1), float(b)), torch.from_numpy(np.asarray(f.points, np.float32))], 1)
        for b, f in enumerate(frames)
    ])
    cameras = list(frames[0].images)
    for f in frames:
        if list(f.images) != cameras:
            raise ValueError(f"frame {f.frame_id} has cameras {list(f.images)}, the batch has {cameras}")
    images, image_shape = {}, {}
    for cam in cameras:
        shapes = np.array([f.images[cam].shape[:2] for f in frames], dtype=np.int64)
        batch = torch.zeros((len(frames), 3, *shapes.max(axis=0)), dtype=torch.uint8)
        for b, f in enumerate(frames):
            h, w = shapes[b]
            batch[b, :, :h, :w] = torch.from_numpy(np.ascontiguousarray(f.images[cam])).permute(2, 0, 1)
        images[cam], image_shape[cam] = batch, torch.from_numpy(shapes)
    box_arrays = [np.zeros((0, 7), np.float32) if f.boxes is None else np.asarray(f.boxes, np.float32) for f in frames]
    num_boxes = torch.tensor([len(b) for b in box_arrays], dtype=torch.int64)
    boxes = torch.zeros((len(frames), int(num_boxes.max()), 7), dtype=torch.float32)
    for b, array in enumerate(box_arrays):
        boxes[b, : len(array)] = torch.from_numpy(array)
    return {
        "points": points, "num_points": torch.tensor([len(f.points) for f in frames], dtype=torch.int64),
        "images": images, "image_shape": image_shape,
        "boxes": boxes, "box_mask": torch.arange(boxes.shape[1])[None, :] < num_boxes[:, None], "num_boxes": num_boxes,
        "frame_ids": [f.frame_id for f in frames], "frames": list(frames),
    }
