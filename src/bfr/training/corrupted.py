"""What repair training (``bfr repair``) and full fine-tuning (``bfr finetune``) share: the host they
start from, the training frames, the corruption sampler drawn on them and the schedule.

Both draw each training frame's corruption from the same :class:`~bfr.corrupt.sampler.CorruptionSampler`
(keyed by seed, frame id and epoch), visit the frames in the same seeded order and batch them the same
way, so two runs with the same fields here see identical corrupted batches and differ only in what
they train.
"""
from __future__ import annotations

import dataclasses
from typing import Callable

import torch

from bfr.cli_fields import check_fields, config_field
from bfr.corrupt.registry import parse_severities
from bfr.corrupt.sampler import CorruptionSampler, EpochCorruption, suite_lidar_names
from bfr.data.dataset import FrameDataset
from bfr.data.layout import NUSCENES, detect, open_split
from bfr.runs import KEEP_EPOCHS_HELP

#: Fields a resumed run may change: where it writes, how long it runs, how many cores it uses, how many epoch
#: folders it keeps.
RESUME_MAY_CHANGE = {"out", "epochs", "max_steps", "threads", "workers", "keep_epochs"}


@dataclasses.dataclass
class CorruptedTrainingConfig:
    """The host, the frames, the corruption sampler and the schedule of a training on corrupted frames
    (each field's ``help`` is its flag's help); the trainings add what they optimize."""

    host: str = config_field(help="host checkpoint folder (from `bfr train-host`), or a shipped host's name "
                             "(`bfr models`)")
    data: str = config_field(help="dataset root: KITTI layout (training/, ImageSets/) or a nuScenes release (v1.0-*/)")
    out: str = config_field("runs/train", help="checkpoint folder")
    epochs: int = config_field(6, help="passes over the training frames (6 as the paper)", min=1)
    batch_size: int = config_field(4, help="frames per step and process", min=1)
    weight_decay: float = config_field(0.01, help="AdamW weight decay", min=0)
    camera_p: float = config_field(0.8, help="probability of a camera corruption (paper §4.1)", min=0, max=1)
    compose_p: float = config_field(0.3, help="probability of composing a second camera corruption", min=0, max=1)
    lidar_p: float = config_field(0.5, help="probability of a LiDAR corruption", min=0, max=1)
    severities: tuple[int, ...] = config_field((1, 2, 3), help="training severities, e.g. 1-3 or 1,2",
                                               parse=parse_severities, min=1)
    split: str = config_field("train", help="split to train on (KITTI: ImageSets/<split>.txt; nuScenes: a scene split)")
    holdout: int = config_field(0, help="leave the last N frames of the split out (model selection)", min=0)
    max_frames: int = config_field(0, help="train on the first N frames only (0: all)", min=0)
    max_steps: int = config_field(0, help="stop after N optimizer steps (0: every epoch; smoke runs)", min=0)
    seed: int = config_field(0, help="seed of corruptions, frame order and initialization", min=0)
    threads: int = config_field(2, help="torch CPU threads per process", min=1)
    workers: int = config_field(0, help="DataLoader worker processes", min=0)
    grad_clip: float = config_field(10.0, help="gradient norm clip of the trained parameters (0: off)", min=0)
    keep_epochs: int = config_field(2, help=KEEP_EPOCHS_HELP, min=0)

    def __post_init__(self) -> None:
        check_fields(self)


def training_lidar_names(root: str) -> list[str]:
    """The LiDAR corruptions training draws from: the LiDAR entries of the benchmark suite of the
    dataset at ``root`` (:func:`bfr.data.layout.detect`), ``nuscenes-c`` for a nuScenes release and ``kitti-c``
    otherwise (paper §4.1, as :meth:`CorruptionSampler.paper`)."""
    return suite_lidar_names("nuscenes-c" if detect(root).format == NUSCENES else "kitti-c")


def corrupted_batches(cfg: CorruptedTrainingConfig, rank: int = 0, world: int = 1
                      ) -> tuple[int, Callable[[int], torch.utils.data.DataLoader]]:
    """(number of training frames, ``batches(epoch)``): the epoch's DataLoader of lists of
    ``(corrupted frame, CorruptionRecord)``, shuffled with a generator seeded by (seed, epoch), or
    split over ``world`` processes by a ``DistributedSampler``."""
    frames = open_split(cfg.data, cfg.split)
    n = len(frames) - cfg.holdout
    if cfg.max_frames:
        n = min(n, cfg.max_frames)
    if n <= 0:
        raise ValueError(f"{cfg.data}: split {cfg.split!r} leaves no training frame "
                         f"({len(frames)} frames, holdout {cfg.holdout})")
    sampler = CorruptionSampler(cfg.seed, camera_p=cfg.camera_p, compose_p=cfg.compose_p,
                                lidar_p=cfg.lidar_p, severities=cfg.severities,
                                lidar_names=training_lidar_names(cfg.data))
    data = FrameDataset(frames, EpochCorruption(sampler), seed=cfg.seed, indices=range(n))
    dist_sampler = (torch.utils.data.distributed.DistributedSampler(data, world, rank, seed=cfg.seed)
                    if world > 1 else None)

    def batches(epoch: int) -> torch.utils.data.DataLoader:
        data.set_epoch(epoch)
        if dist_sampler is not None:
            dist_sampler.set_epoch(epoch)
        return torch.utils.data.DataLoader(
            data, batch_size=cfg.batch_size, shuffle=dist_sampler is None, sampler=dist_sampler,
            num_workers=cfg.workers, collate_fn=list, generator=torch.Generator().manual_seed(cfg.seed * 1000 + epoch))

    return n, batches
