"""Repair training (``bfr repair``): BFR-C, BFR-L or BFR-CL through the frozen host's own loss.

Only the repair parameters are in AdamW, with the paper's per-branch learning rates (§4.1: BFR-C
4.63e-4, BFR-L 2e-4; BFR-CL keeps both groups, no joint retuning). Each training frame is corrupted
by the :class:`~bfr.corrupt.sampler.CorruptionSampler` (camera p = 0.8 from the 12-family image mix
at severities 1-3, two composed with p = 0.3; LiDAR p = 0.5), whose clean indicators m_C / m_L feed
the clean-residual terms; the model never sees what was applied. The objective is the host's
detection loss plus the auxiliary terms of §3.4 with the paper's weights. Host normalization stays in
eval mode throughout (``RepairedHost.train``).

Single process, or ``torchrun --nproc_per_node N -m bfr.cli repair ...``: the objective is wrapped in
``DistributedDataParallel`` (gloo on CPU, nccl on CUDA), frames are split by a ``DistributedSampler``
and rank 0 writes the checkpoints.

Output folder::

    OUT/epoch_002/repair.safetensors, repair.json   the repair after epoch 2 (``bfr.load_repair`` reads it)
    OUT/epoch_002/optimizer.safetensors, state.json AdamW moments; epoch, step, loss history
    OUT/latest.json                                 {"epoch": 2, "dir": "epoch_002"} (atomic pointer)
"""
from __future__ import annotations

import dataclasses
import json
import logging
import os
import sys
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from torch import nn

import bfr
from bfr.corrupt.registry import parse_severities
from bfr.corrupt.sampler import CorruptionRecord, CorruptionSampler, EpochCorruption
from bfr.data._io import atomic_write_text, state_dict_bytes
from bfr.data.dataset import FrameDataset
from bfr.data.frame import Frame
from bfr.repair.losses import camera_residual_loss, lidar_losses
from bfr.runs import check_resumable, latest_checkpoint, read_checkpoint, save_checkpoint
from bfr.training.loop import RECORD_FIELDS, FitState, fit

log = logging.getLogger(__name__)

VARIANTS = ("c", "l", "cl")


@dataclasses.dataclass
class RepairTrainConfig:
    """Everything a repair training run depends on (saved in every checkpoint's ``state.json``).

    Attributes:
        host: host checkpoint folder (``bfr.models.checkpoint.load_host``). data: KITTI-layout root.
        variant: ``c`` (BFR-C), ``l`` (BFR-L) or ``cl`` (both, jointly). out: checkpoint folder.
        epochs: passes over the training frames (paper: 6). batch_size: frames per step and process.
        lr_camera / lr_lidar: per-branch AdamW learning rates (paper §4.1), camera_residual_weight:
            lambda_C of eq. 8, bottleneck: BFR-C bottleneck b; each replaces that field of the host's
            recipe (``CameraRepairConfig.lr`` / ``residual_weight`` / ``bottleneck``,
            ``LidarRepairConfig.lr``), None keeps the recipe's. The optimizer reads them from the
            repair's config, which is what ``repair.json`` saves. weight_decay: AdamW decay.
        camera_p / compose_p / lidar_p / severities: the corruption sampler (paper §4.1).
        split: ImageSets split to train on. holdout: the last N frames
        of ``split`` are left out of training (for choosing hyperparameters, never the reported val).
        max_frames: use only the first N frames (0: all). max_steps: stop after N optimizer steps
        (0: run every epoch). seed: corruption draws, frame order, repair initialization.
        threads: torch CPU threads per process. workers: DataLoader worker processes.
    """

    host: str
    data: str
    variant: str = "cl"
    out: str = "runs/repair"
    epochs: int = 6
    batch_size: int = 4
    lr_camera: float | None = None
    lr_lidar: float | None = None
    weight_decay: float = 0.01
    camera_p: float = 0.8
    compose_p: float = 0.3
    lidar_p: float = 0.5
    severities: tuple[int, ...] = (1, 2, 3)
    camera_residual_weight: float | None = None
    bottleneck: int | None = None
    split: str = "train"
    holdout: int = 0
    max_frames: int = 0
    max_steps: int = 0
    seed: int = 0
    threads: int = 2
    workers: int = 0
    grad_clip: float = 10.0

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(f"variant must be one of {VARIANTS}, got {self.variant!r}")
        self.severities = tuple(int(s) for s in self.severities)

    def repair_config(self, host: nn.Module) -> bfr.RepairConfig:
        """The host's recipe for ``variant`` with this run's repair hyperparameters in it."""
        from bfr.host.recipes import recipe_for_host

        config = recipe_for_host(host, self.variant, self.bottleneck)
        camera = {"lr": self.lr_camera, "residual_weight": self.camera_residual_weight}
        lidar = {"lr": self.lr_lidar}
        return bfr.RepairConfig(
            camera=config.camera and dataclasses.replace(
                config.camera, **{k: v for k, v in camera.items() if v is not None}),
            lidar=[dataclasses.replace(c, **{k: v for k, v in lidar.items() if v is not None}) for c in config.lidar])


class RepairObjective(nn.Module):
    """Host detection loss + the repairs' auxiliary terms; the module DDP wraps.

    ``forward(batch, camera_clean (B,) bool, lidar_clean (B,) bool) -> (total, {name: term})``.
    """

    def __init__(self, repaired: bfr.RepairedHost) -> None:
        super().__init__()
        self.repaired = repaired

    def forward(self, batch: Any, camera_clean: torch.Tensor, lidar_clean: torch.Tensor) -> Any:
        out = self.repaired.loss(batch)
        det, terms = out if isinstance(out, tuple) else (out, {})
        terms = {f"det/{k}": v for k, v in terms.items()}
        terms["det"] = det
        aux: dict[str, torch.Tensor] = {}
        camera, lidar = self.repaired.camera_branch, self.repaired.lidar_branches
        if camera is not None and camera.config.residual_weight:
            aux["camera_residual"] = camera_residual_loss(camera.module.deltas, camera_clean,
                                                          camera.config.residual_weight)
        for i, branch in enumerate(lidar):
            for name, value in lidar_losses(branch.module, branch.config, lidar_clean).items():
                aux[f"{name}/{i}" if len(lidar) > 1 else name] = value
        total = det + sum(aux.values()) if aux else det
        terms.update(aux)
        return total, terms


def distributed_context() -> tuple[int, int, torch.device]:
    """(rank, world size, device); initializes the process group under torchrun."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not dist.is_initialized():
        backend = "nccl" if torch.cuda.is_available() else "gloo"
        dist.init_process_group(backend)
    rank = dist.get_rank() if dist.is_initialized() else 0
    if torch.cuda.is_available():
        local = int(os.environ.get("LOCAL_RANK", "0"))
        torch.cuda.set_device(local)
        return rank, world, torch.device("cuda", local)
    return rank, world, torch.device("cpu")


def build_optimizer(repaired: bfr.RepairedHost, weight_decay: float) -> torch.optim.AdamW:
    """AdamW over the repair only: one group per branch at the learning rate of its config."""
    groups = []
    for b in repaired.branches:
        params = [p for p in b.module.parameters() if p.requires_grad]
        groups.append({"params": params, "lr": b.lr, "initial_lr": b.lr, "name": b.name})
    return torch.optim.AdamW(groups, weight_decay=weight_decay)


#: Fields a resumed run may change: where it writes, how long it runs, how many cores it uses.
RESUME_MAY_CHANGE = {"out", "epochs", "max_steps", "threads", "workers"}


def train_repair(cfg: RepairTrainConfig, resume: bool = True, command: str | None = None) -> bfr.RepairedHost:
    """Train (or resume) a repair on a frozen host; returns the repaired host after the last epoch."""
    from bfr.data.kitti import KittiDataset
    from bfr.models.checkpoint import load_host

    torch.set_num_threads(cfg.threads)
    rank, world, device = distributed_context()
    torch.manual_seed(cfg.seed)
    out = Path(cfg.out)
    host = load_host(cfg.host).to(device)
    repaired = bfr.attach(host, cfg.repair_config(host)).to(device)
    opt = build_optimizer(repaired, cfg.weight_decay)
    state = FitState()
    last = latest_checkpoint(out) if resume else None
    if last is not None:
        check_resumable(last, "config", cfg, RESUME_MAY_CHANGE)  # --no-resume starts over
        loaded = bfr.load_repair(load_host(cfg.host).to(device), last)  # refuses another host
        repaired.repairs.load_state_dict(loaded.repairs.state_dict())
        saved = read_checkpoint(last, opt)
        state = FitState(saved["epoch"], saved["step"], saved["history"])
        if rank == 0:
            log.info("resuming %s from %s (epoch %d, step %d)", cfg.variant, last, state.epoch, state.step)

    frames = KittiDataset(cfg.data, split=cfg.split)
    n = len(frames) - cfg.holdout
    if cfg.max_frames:
        n = min(n, cfg.max_frames)
    if n <= 0:
        raise ValueError(f"{cfg.data}: split {cfg.split!r} leaves no training frame "
                         f"({len(frames)} frames, holdout {cfg.holdout})")
    sampler = CorruptionSampler(cfg.seed, camera_p=cfg.camera_p, compose_p=cfg.compose_p,
                                lidar_p=cfg.lidar_p, severities=cfg.severities)
    data = FrameDataset(frames, EpochCorruption(sampler), seed=cfg.seed, indices=range(n))
    dist_sampler = (torch.utils.data.distributed.DistributedSampler(data, world, rank, seed=cfg.seed)
                    if world > 1 else None)
    objective: nn.Module = RepairObjective(repaired)
    if world > 1:
        objective = nn.parallel.DistributedDataParallel(
            objective, device_ids=[device.index] if device.type == "cuda" else None,
            find_unused_parameters=True, broadcast_buffers=False)
    trainable = repaired.parameter_counts()[0]
    if rank == 0:
        log.info("training BFR-%s on %s: %d frames x %d epochs, %d trainable params, world size %d, "
                 "corruption p camera %.2f / lidar %.2f", cfg.variant.upper(), cfg.host, n, cfg.epochs,
                 trainable, world, cfg.camera_p, cfg.lidar_p)

    def batches(epoch: int) -> torch.utils.data.DataLoader:
        data.set_epoch(epoch)
        if dist_sampler is not None:
            dist_sampler.set_epoch(epoch)
        return torch.utils.data.DataLoader(
            data, batch_size=cfg.batch_size, shuffle=dist_sampler is None, sampler=dist_sampler,
            num_workers=cfg.workers, collate_fn=list, generator=torch.Generator().manual_seed(cfg.seed * 1000 + epoch))

    def step(items: list[tuple[Frame, CorruptionRecord]]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        batch = host.preprocess([f for f, _ in items])
        camera_clean = torch.tensor([r.camera_clean for _, r in items], device=device)
        lidar_clean = torch.tensor([r.lidar_clean for _, r in items], device=device)
        return objective(batch, camera_clean, lidar_clean)

    def end_epoch(state: FitState, record: dict[str, Any]) -> None:
        if rank == 0:
            log.info("epoch %d: %s", state.epoch, ", ".join(
                f"{k} {v:.4f}" for k, v in sorted(record.items()) if k not in RECORD_FIELDS))
            saved = {**dataclasses.asdict(state), "config": dataclasses.asdict(cfg),
                     "command": command or " ".join(sys.argv)}
            save_checkpoint(out, saved, repaired.save_repair, opt)
        if world > 1:
            dist.barrier()

    fit(state, cfg.epochs, batches, step, opt, repaired.trainable_parameters(), end_epoch,
        grad_clip=cfg.grad_clip, max_steps=cfg.max_steps, train_mode=repaired.train,
        desc=f"BFR-{cfg.variant.upper()} epoch", progress=rank == 0)
    if world > 1:
        check_ranks_agree(repaired, out, rank)
    repaired.eval()
    return repaired


def check_ranks_agree(repaired: bfr.RepairedHost, out: Path, rank: int) -> None:
    """Gather every rank's repair-weight digest and host fingerprint; rank 0 writes ``OUT/ranks.json``
    and raises if DDP left the ranks with different repairs or any host changed."""
    import hashlib

    from bfr.host.freeze import fingerprint

    digest = hashlib.sha256(state_dict_bytes(repaired.repairs))
    mine = {"rank": rank, "repair_sha256": digest.hexdigest(), "host_fingerprint": fingerprint(repaired.host)}
    gathered: list[Any] = [None] * dist.get_world_size()
    dist.all_gather_object(gathered, mine)
    if rank == 0:
        atomic_write_text(out / "ranks.json", json.dumps(gathered, indent=2) + "\n")
    if len({g["repair_sha256"] for g in gathered}) != 1 or len({g["host_fingerprint"] for g in gathered}) != 1:
        raise RuntimeError(f"distributed ranks disagree after training: {gathered}")


# --- CLI ------------------------------------------------------------------------------------------


def register(sub: Any) -> None:
    p = sub.add_parser(
        "repair", help="train a BFR repair on a frozen host",
        description="Train BFR-C, BFR-L or BFR-CL through a frozen host's detection loss. Only the repair "
        "is optimized; host weights and normalization statistics never change. Under torchrun the repair "
        "is trained with DistributedDataParallel. A killed run resumes from its last epoch.")
    d = RepairTrainConfig("", "")
    p.add_argument("--host", required=True, help="host checkpoint folder (from `bfr train-host`)")
    p.add_argument("--data", required=True, help="KITTI-layout dataset root (training/, ImageSets/)")
    p.add_argument("--variant", choices=VARIANTS, default=d.variant, help="c = BFR-C, l = BFR-L, cl = both")
    p.add_argument("--out", default=None, help="checkpoint folder (default: runs/repair-<variant>)")
    p.add_argument("--epochs", type=int, default=d.epochs, help=f"epochs (default {d.epochs}, as the paper)")
    p.add_argument("--batch-size", type=int, default=d.batch_size, help="frames per step and process")
    cam, lid = bfr.CameraRepairConfig.__dataclass_fields__, bfr.LidarRepairConfig.__dataclass_fields__
    p.add_argument("--lr-camera", type=float, default=None,
                   help=f"BFR-C learning rate (default: the recipe's, {cam['lr'].default} as the paper)")
    p.add_argument("--lr-lidar", type=float, default=None,
                   help=f"BFR-L learning rate (default: the recipe's, {lid['lr'].default} as the paper)")
    p.add_argument("--camera-p", type=float, default=d.camera_p, help="probability of a camera corruption")
    p.add_argument("--compose-p", type=float, default=d.compose_p, help="probability of composing two")
    p.add_argument("--lidar-p", type=float, default=d.lidar_p, help="probability of a LiDAR corruption")
    p.add_argument("--severities", default="1-3", help="training severities, e.g. 1-3 or 1,2")
    p.add_argument("--camera-residual-weight", type=float, default=None,
                   help="lambda_C of the clean-camera residual (default: the recipe's, "
                   f"{cam['residual_weight'].default} on the KITTI hosts as the paper)")
    p.add_argument("--bottleneck", type=int, default=None,
                   help=f"BFR-C bottleneck width (default: the recipe's, {cam['bottleneck'].default})")
    p.add_argument("--split", default=d.split, help="ImageSets split to train on")
    p.add_argument("--holdout", type=int, default=0, help="leave the last N frames out (model selection)")
    p.add_argument("--max-frames", type=int, default=0, help="train on the first N frames only")
    p.add_argument("--max-steps", type=int, default=0, help="stop after N optimizer steps (smoke runs)")
    p.add_argument("--seed", type=int, default=0, help="seed of corruptions, order and initialization")
    p.add_argument("--threads", type=int, default=d.threads, help="torch CPU threads per process")
    p.add_argument("--workers", type=int, default=0, help="DataLoader worker processes")
    p.add_argument("--no-resume", action="store_true", help="start over even if OUT has a checkpoint")
    p.set_defaults(func=run)


def run(args: Any) -> int:
    cfg = RepairTrainConfig(
        host=args.host, data=args.data, variant=args.variant, out=args.out or f"runs/repair-{args.variant}",
        epochs=args.epochs, batch_size=args.batch_size, lr_camera=args.lr_camera, lr_lidar=args.lr_lidar,
        camera_p=args.camera_p, compose_p=args.compose_p, lidar_p=args.lidar_p,
        severities=parse_severities(args.severities), camera_residual_weight=args.camera_residual_weight,
        bottleneck=args.bottleneck, split=args.split, holdout=args.holdout, max_frames=args.max_frames,
        max_steps=args.max_steps, seed=args.seed, threads=args.threads, workers=args.workers)
    train_repair(cfg, resume=not args.no_resume, command="bfr " + " ".join(sys.argv[1:]))
    return 0
