"""``bfr train-host`` (train a reference fusion host on a KITTI-layout dataset, see ``bfr.training.host``)
and ``bfr eval-host`` (its KITTI AP, clean and with the camera zeroed)."""
from __future__ import annotations

import argparse
import json
import shlex
from pathlib import Path

from bfr.training.host import HostTrainConfig, train_host


def register(sub: argparse._SubParsersAction) -> None:
    d = HostTrainConfig(data="")
    p = sub.add_parser(
        "train-host", help="train a reference camera-LiDAR fusion host (PointFusionHost / BEVFusionHost)",
        description="Train PointFusionHost (MVX-Net analogue) or BEVFusionHost (BEVFusion/MoME analogue) with "
        "AdamW + cosine schedule and flip/rotation/scaling augmentation; writes an atomic checkpoint "
        "(safetensors + JSON) after every epoch and resumes from the newest one with --resume.")
    p.add_argument("--data", required=True, help="KITTI-layout dataset root (training/, ImageSets/)")
    p.add_argument("--model", choices=("pointfusion", "bevfusion"), default=d.model, help="which host to train")
    p.add_argument("--epochs", type=int, default=d.epochs, help=f"total epochs of the schedule (default {d.epochs})")
    p.add_argument("--out", default=d.out, help=f"checkpoint folder (default {d.out})")
    p.add_argument("--seed", type=int, default=d.seed, help="seed of init, frame order and augmentation")
    p.add_argument("--lidar-only", action="store_true", help="build the LiDAR-only twin (no image branch)")
    p.add_argument("--resume", action="store_true", help="continue from the newest checkpoint in --out")
    p.add_argument("--resume-from", default=None, metavar="DIR",
                   help="continue from this epoch folder (e.g. a shipped src/bfr/assets/hosts/*-wip) instead of "
                   "the newest in --out; the training config must match the one saved there")
    p.add_argument("--stop-after-epoch", type=int, default=None,
                   help="end this run after that many epochs of the schedule (resume later with --resume)")
    p.add_argument("--batch-size", type=int, default=d.batch_size, help=f"frames per step (default {d.batch_size})")
    p.add_argument("--lr", type=float, default=d.lr, help=f"peak AdamW learning rate (default {d.lr})")
    p.add_argument("--weight-decay", type=float, default=d.weight_decay, help="AdamW weight decay")
    p.add_argument("--warmup-steps", type=int, default=d.warmup_steps, help="linear warm-up steps")
    p.add_argument("--max-train-frames", type=int, default=0, help="use only the first N train frames (0: all)")
    p.add_argument("--val-frames", type=int, default=d.val_frames,
                   help=f"evaluate on the first N val frames after each epoch (0: never; default {d.val_frames})")
    p.add_argument("--train-split", default=d.train_split, help="ImageSets split to train on")
    p.add_argument("--val-split", default=d.val_split, help="ImageSets split to validate on")
    p.add_argument("--threads", type=int, default=d.threads, help="torch CPU threads (default 2)")
    p.add_argument("--no-augment", action="store_true", help="disable flip / rotation / scaling augmentation")
    p.add_argument("--host-config", default="{}",
                   help='JSON object of HostConfig overrides, e.g. \'{"image_size": [96, 320]}\'')
    p.set_defaults(func=run)

    e = sub.add_parser(
        "eval-host", help="KITTI Car AP_R40 of a host checkpoint, clean and with the camera zeroed",
        description="Evaluate a host checkpoint (host.safetensors + host.json) on a KITTI-layout split with "
        "the official KITTI protocol (bfr.eval.kitti): clean, and with every camera image black (the camera "
        "ablation). Prints the moderate 3D / BEV AP and writes all metrics as JSON.")
    e.add_argument("--host", required=True, help="host checkpoint folder")
    e.add_argument("--data", required=True, help="KITTI-layout dataset root")
    e.add_argument("--split", default="val", help="ImageSets split (default val)")
    e.add_argument("--frames", type=int, default=0, help="use only the first N frames (0: all)")
    e.add_argument("--no-camera-ablation", action="store_true", help="skip the camera-zeroed evaluation")
    e.add_argument("--out", default=None, help="write the metrics JSON here (default: print only)")
    e.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    e.set_defaults(func=run_eval)


def run_eval(args: argparse.Namespace) -> int:
    import torch

    from bfr.data._io import atomic_write_text
    from bfr.data.kitti import KittiDataset
    from bfr.eval.hosts import evaluate_host
    from bfr.models.checkpoint import load_host
    from bfr.sim import MANIFEST

    torch.set_num_threads(args.threads)
    host = load_host(args.host)
    ds = KittiDataset(args.data, split=args.split)
    frames = [ds[i] for i in range(len(ds) if not args.frames else min(args.frames, len(ds)))]
    classes = tuple(host.config.classes)
    results = {"clean": evaluate_host(host, frames, classes=classes)}
    if host.config.use_camera and not args.no_camera_ablation:
        results["camera_zeroed"] = evaluate_host(host, frames, classes=classes, camera_off=True)
    for name, metrics in results.items():
        print(f"{name:14s} " + "  ".join(f"{k} {metrics[f'{c}_{k}/moderate_R40']:.2f}"
                                          for c in classes for k in ("3d", "bev")))
    if args.out:
        record = {"host": args.host, "data": args.data, "split": args.split, "frames": len(frames)}
        manifest = Path(args.data) / MANIFEST
        if manifest.is_file():  # a generated world: record its seed so the frames can be regenerated
            record["world_seed"] = json.loads(manifest.read_text())["seed"]
        atomic_write_text(args.out, json.dumps({**record, **results}, indent=2) + "\n")
    return 0


def command_line(cfg: HostTrainConfig) -> str:
    """The ``bfr train-host`` command that reproduces ``cfg`` (flags that differ from the defaults)."""
    default = HostTrainConfig(data=cfg.data)
    flags = {"data": cfg.data, "model": cfg.model, "epochs": cfg.epochs, "out": cfg.out, "seed": cfg.seed}
    for name in ("batch_size", "lr", "weight_decay", "warmup_steps", "max_train_frames", "val_frames",
                 "train_split", "val_split", "threads"):
        if getattr(cfg, name) != getattr(default, name):
            flags[name] = getattr(cfg, name)
    parts = ["bfr", "train-host"] + [f"--{k.replace('_', '-')} {shlex.quote(str(v))}" for k, v in flags.items()]
    parts += ["--lidar-only"] * cfg.lidar_only + ["--no-augment"] * (not cfg.augment)
    if cfg.host:
        parts.append("--host-config " + shlex.quote(json.dumps(cfg.host, sort_keys=True)))
    return " ".join(parts)


def run(args: argparse.Namespace) -> int:
    try:
        overrides = json.loads(args.host_config)
    except json.JSONDecodeError as e:
        raise SystemExit(f"--host-config: invalid JSON ({e.msg} at column {e.colno})")
    cfg = HostTrainConfig(
        data=args.data, model=args.model, epochs=args.epochs, out=args.out, seed=args.seed,
        lidar_only=args.lidar_only, batch_size=args.batch_size, lr=args.lr, weight_decay=args.weight_decay,
        warmup_steps=args.warmup_steps, max_train_frames=args.max_train_frames, val_frames=args.val_frames,
        train_split=args.train_split, val_split=args.val_split, threads=args.threads,
        augment=not args.no_augment, host=overrides)
    train_host(cfg, resume=args.resume, command=command_line(cfg), stop_after_epoch=args.stop_after_epoch,
               resume_from=args.resume_from)
    return 0
