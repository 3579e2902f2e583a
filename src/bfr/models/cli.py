"""``bfr eval-host``: a host checkpoint's KITTI AP or nuScenes mAP / NDS on a dataset split, clean and with
a modality zeroed (``bfr.eval.hosts``). It lives beside the hosts it loads: the evaluators (``bfr.eval``)
score detections whoever made them and import no model.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from bfr.cli_fields import bounded
from bfr.data._io import atomic_write_text
from bfr.data.layout import MANIFEST, NUSCENES, open_split


def register(sub: argparse._SubParsersAction) -> None:
    e = sub.add_parser(
        "eval-host", help="a host checkpoint's KITTI AP or nuScenes mAP / NDS, clean and with a modality zeroed",
        description="Evaluate a host checkpoint (host.safetensors + host.json) on a dataset split: a KITTI-layout "
        "root with the official KITTI protocol (bfr.eval.kitti; prints the moderate 3D / BEV AP), a nuScenes "
        "release with the devkit's mAP / NDS (bfr.eval.nuscenes). Clean, with every camera image black (the "
        "camera ablation) and, for a nuScenes host, with an empty point cloud (the LiDAR ablation). Writes all "
        "metrics as JSON.")
    e.add_argument("--host", required=True, help="host checkpoint folder, or a shipped host's name (`bfr models`)")
    e.add_argument("--data", required=True, help="dataset root: KITTI layout or a nuScenes release (v1.0-*/)")
    e.add_argument("--split", default="val", help="split: KITTI ImageSets/<split>.txt or a nuScenes scene split "
                   "(default val)")
    e.add_argument("--max-frames", type=bounded(int, min=0), default=0,
                   help="use only the first N frames (default 0: all)")
    e.add_argument("--no-camera-ablation", action="store_true", help="skip the modality-zeroed evaluations")
    e.add_argument("--probes", action="store_true", help="also evaluate with one constant intensity for every "
                   "return and with every image replaced by its mean colour (default: off)")
    e.add_argument("--out", default=None, help="write the metrics JSON here (default: print only)")
    e.add_argument("--threads", type=bounded(int, min=1), default=2, help="torch CPU threads (default 2)")
    e.set_defaults(func=run_eval_host)


def run_eval_host(args: argparse.Namespace) -> int:
    """``bfr eval-host``."""
    import torch

    from bfr.eval.hosts import evaluate_host, host_ablations
    from bfr.models.checkpoint import load_host

    torch.set_num_threads(args.threads)
    host = load_host(args.host)
    ds = open_split(args.data, args.split)
    frames = [ds[i] for i in range(len(ds) if not args.max_frames else min(args.max_frames, len(ds)))]
    classes = tuple(host.config.classes)
    nuscenes = host.DETECTIONS == "nuscenes"
    ablations = [] if args.no_camera_ablation else host_ablations(host)
    ablations += [a for a in host_ablations(host, probes=True) if args.probes and a not in ablations]
    results = {name: evaluate_host(host, frames, classes=classes, ablation=None if name == "clean" else name)
               for name in ["clean", *ablations]}
    for name, metrics in results.items():
        shown = ([("mAP", metrics["mean_ap"] * 100), ("NDS", metrics["nd_score"] * 100)] if nuscenes else
                 [(k, metrics[f"{c}_{k}/moderate_R40"]) for c in classes for k in ("3d", "bev")])
        print(f"{name:19s} " + "  ".join(f"{k} {v:.2f}" for k, v in shown))
    if args.out:
        record = {"host": args.host, "data": args.data, "split": args.split, "frames": len(frames)}
        manifest = Path(args.data) / MANIFEST
        if manifest.is_file():  # a generated world: record what regenerates its frames
            world = json.loads(manifest.read_text())
            record["world_seed"], record["world"] = world["seed"], world.get("world", 3)
            if world.get("format") == NUSCENES:
                record.update({k: world[k] for k in ("format", "samples_per_scene", "image_scale")})
        atomic_write_text(args.out, json.dumps({**record, **results}, indent=2) + "\n")
    return 0
