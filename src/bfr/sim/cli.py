"""``bfr sim``: write the synthetic KITTI-format world (the project's embedded default dataset)."""
from __future__ import annotations

import argparse
import dataclasses
import logging

from bfr.cli_fields import add_config_arguments, config_field, config_from_args

log = logging.getLogger(__name__)


@dataclasses.dataclass
class SimConfig:
    """What ``bfr sim`` writes; each field's ``help`` is its flag's help."""

    out: str = config_field(help="dataset root to write (created if missing)")
    train: int = config_field(help="number of training frames (ids 000000 ..)")
    val: int = config_field(help="number of validation frames (ids 200000 ..)")
    dev: int = config_field(0, help="number of dev frames for model selection, in neither train nor val "
                            "(ids 100000 ..)")
    seed: int = config_field(0, help="world seed; same seed, same files")
    workers: int = config_field(1, help="parallel worker processes (each frame is independent)")
    progress: bool = config_field(True, help="show the progress bar")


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
    add_config_arguments(p, SimConfig)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        from bfr.sim.generate import write_dataset  # heavy imports (embreex, trimesh) only when used
    except ImportError as exc:
        raise SystemExit(f"bfr sim needs the 'sim' extra (trimesh, embreex): pip install 'bfr[sim]' ({exc})") from exc

    cfg = config_from_args(SimConfig, args)
    if min(cfg.train, cfg.val, cfg.dev) < 0 or cfg.workers < 1:
        raise SystemExit("bfr sim: --train, --dev and --val must be >= 0 and --workers >= 1")
    stats = write_dataset(cfg.out, cfg.train, cfg.val, seed=cfg.seed, workers=cfg.workers,
                          progress=cfg.progress, n_dev=cfg.dev)
    log.info("bfr sim: %d frames generated, %d already present, in %s", stats["generated"], stats["skipped"], cfg.out)
    return 0
