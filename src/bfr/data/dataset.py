"""Frames for PyTorch: a ``torch`` Dataset with per-sample deterministic randomness. A batch is a list of
frames (``DataLoader(collate_fn=list)``); a host's ``preprocess`` turns it into tensors.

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

from bfr.data.frame import Frame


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
