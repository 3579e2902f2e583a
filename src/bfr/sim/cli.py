"""``bfr sim``: write the synthetic KITTI-format world (the project's embedded default dataset)."""
from __future__ import annotations

import argparse
import logging

log = logging.getLogger(__name__)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sim", help="generate the synthetic KITTI-format dataset",
        description="Generate a synthetic street world in the exact KITTI object layout "
        "(training/{velodyne,image_2,calib,label_2}, ImageSets/{train,dev,val,trainval}.txt): an "
        "HDL-64E-like ray-cast LiDAR scan and a 1242x375 image_2 render of the same scene per frame, "
        "with KITTI labels. Each split has its own frame stream (ids 0xxxxx train, 1xxxxx dev, 2xxxxx "
        "val), so no dev or val frame is ever a training frame, whatever the sizes; frame i of a split "
        "depends only on (seed, split, i). Finished frames are skipped, so an interrupted run resumes "
        "where it stopped.",
    )
    p.add_argument("--out", required=True, help="dataset root to write (created if missing)")
    p.add_argument("--train", type=int, required=True, help="number of training frames (ids 000000 ..)")
    p.add_argument("--val", type=int, required=True, help="number of validation frames (ids 200000 ..)")
    p.add_argument("--dev", type=int, default=0,
                   help="number of dev frames for model selection, in neither train nor val (ids 100000 ..; "
                   "default: 0)")
    p.add_argument("--seed", type=int, default=0, help="world seed; same seed, same files (default: 0)")
    p.add_argument("--workers", type=int, default=1,
                   help="parallel worker processes (default: 1; each frame is independent)")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        from bfr.sim.generate import write_dataset  # heavy imports (embreex, trimesh) only when used
    except ImportError as exc:
        raise SystemExit(f"bfr sim needs the 'sim' extra (trimesh, embreex): pip install 'bfr[sim]' ({exc})") from exc

    if min(args.train, args.val, args.dev) < 0 or args.workers < 1:
        raise SystemExit("bfr sim: --train, --dev and --val must be >= 0 and --workers >= 1")
    stats = write_dataset(args.out, args.train, args.val, seed=args.seed, workers=args.workers,
                          progress=not args.no_progress, n_dev=args.dev)
    log.info("bfr sim: %d frames generated, %d already present, in %s", stats["generated"], stats["skipped"], args.out)
    return 0
