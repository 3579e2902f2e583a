"""``bfr eval kitti``: the official KITTI evaluation of a result folder against a label folder (the
detections of any detector; ``bfr eval-host``, in :mod:`bfr.models.cli`, scores a host checkpoint).

    bfr eval kitti --gt DIR --dt DIR [--ids FILE] [--classes Car,Pedestrian,Cyclist] [--json OUT]
                   [--compare DIR --key Car_3d/moderate_R40 --bootstrap 1000 --seed 0]

Prints the KITTI-format table (AP11 and AP_R40, both overlap sets), on stderr a note for every
class and difficulty with fewer than 41 ground truths (AP_R40 is then capped below 100,
``bfr.eval.kitti.ap_r40_ceiling``), and writes OpenPCDet's ``ret_dict`` as JSON (atomically).
With ``--compare`` it also evaluates a second result folder on the same frames and prints the
paired-bootstrap difference of ``--key`` with its 95 % interval.
"""
from __future__ import annotations

import argparse
import json
import logging
import re
import sys
from pathlib import Path

from tqdm import tqdm

from bfr.cli_fields import bounded
from bfr.data._io import TEXT_ENCODING, atomic_write_text
from bfr.data.errors import DataFormatError
from bfr.data.kitti import read_imageset, read_label
from bfr.eval.bootstrap import paired_bootstrap
from bfr.eval.kitti import KittiEvalInputError, KittiEvaluator, parse_key

log = logging.getLogger(__name__)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval", help="evaluate detections (KITTI)", description="Evaluate detections.")
    evals = p.add_subparsers(dest="eval_command", metavar="BENCHMARK", required=True)
    k = evals.add_parser(
        "kitti", help="official KITTI 3D object evaluation (AP11 / AP_R40)",
        description="Official KITTI object evaluation (OpenPCDet kitti_object_eval_python semantics): "
        "bbox / bev / 3d / aos AP11 and AP_R40, easy / moderate / hard, strict and loose overlaps.")
    k.add_argument("--gt", required=True, type=Path,
                   help="folder of ground-truth label_2 files <id>.txt (15 columns)")
    k.add_argument("--dt", required=True, type=Path,
                   help="folder of result files <id>.txt (16 columns, last = score); one per frame, "
                   "empty when the frame has no detections")
    k.add_argument("--ids", type=Path, default=None,
                   help="file with one frame id per line (e.g. ImageSets/val.txt); default: every "
                   "<id>.txt of --gt, which must be exactly the files of --dt")
    k.add_argument("--classes", default="Car,Pedestrian,Cyclist",
                   help="comma-separated classes to evaluate (Car, Pedestrian, Cyclist, Van, "
                   "Person_sitting, Truck); default Car,Pedestrian,Cyclist")
    k.add_argument("--json", type=Path, default=None,
                   help="write the result dict (ret_dict) here as JSON (default: print only)")
    k.add_argument("--compare", type=Path, default=None,
                   help="a second result folder: report the paired-bootstrap AP difference (compare - dt; "
                   "default: none)")
    k.add_argument("--key", default="Car_3d/moderate_R40",
                   help="metric compared with --compare (default Car_3d/moderate_R40; also e.g. "
                   "Pedestrian_bev/hard_AP11, or Car_3d@0.5/moderate_R40 for the loose 0.5 IoU threshold)")
    k.add_argument("--bootstrap", type=bounded(int, min=1), default=1000,
                   help="bootstrap resamples for --compare (default 1000)")
    k.add_argument("--seed", type=bounded(int, min=0), default=0, help="bootstrap seed (default 0)")
    k.set_defaults(func=run)


def _frame_ids(gt_dir: Path, dt_dirs: list[Path], ids_file: Path | None) -> list[str]:
    for folder in [gt_dir, *dt_dirs]:
        if not folder.is_dir():
            raise FileNotFoundError(f"{folder}: not a folder")
    if ids_file is not None:
        ids = read_imageset(ids_file)
        for folder in [gt_dir, *dt_dirs]:
            missing = [i for i in ids if not (folder / f"{i}.txt").is_file()]
            if missing:
                raise DataFormatError(folder, f"{len(missing)} frame(s) listed in {ids_file} have no file here, "
                                      f"e.g. {missing[0]}.txt")
        return ids

    def stems(folder: Path) -> set[str]:
        return {p.stem for p in folder.glob("*.txt") if re.fullmatch(r"\d+", p.stem)}

    ids = stems(gt_dir)
    if not ids:
        raise DataFormatError(gt_dir, "no label files <id>.txt")
    for folder in dt_dirs:
        other = stems(folder)
        if other != ids:
            only_gt, only_dt = sorted(ids - other), sorted(other - ids)
            raise DataFormatError(
                folder, f"frame ids differ from {gt_dir}: {len(only_gt)} only in the ground truth"
                f"{' (e.g. ' + only_gt[0] + ')' if only_gt else ''}, {len(only_dt)} only in the detections"
                f"{' (e.g. ' + only_dt[0] + ')' if only_dt else ''}; pass --ids to evaluate a subset")
    return sorted(ids)


def _first_line(path: Path) -> tuple[int, int] | None:
    """(line number, column count) of the first non-blank line, None for an empty file."""
    with open(path, encoding=TEXT_ENCODING) as fh:
        for n, text in enumerate(fh, start=1):
            if text.split():
                return n, len(text.split())
    return None


def _read(folder: Path, ids: list[str], result: bool, desc: str) -> list[dict]:
    annos = []
    for i in tqdm(ids, desc=desc, unit="frame", leave=False):
        path = folder / f"{i}.txt"
        anno = read_label(path)
        if result and len(anno["name"]):
            line, cols = _first_line(path)
            if cols != 16:
                raise DataFormatError(path, f"a result file needs 16 columns (the last is the score), got {cols}",
                                      line)
        annos.append(anno)
    return annos


def _line_of(path: Path, row: int) -> int:
    """File line number of the ``row``-th object (blank lines are skipped by the reader)."""
    with open(path, encoding=TEXT_ENCODING) as fh:
        seen = -1
        for n, text in enumerate(fh, start=1):
            seen += bool(text.split())
            if seen == row:
                return n
    return row + 1


def _evaluator(gt, dt, classes, gt_dir: Path, dt_dir: Path, ids: list[str]) -> KittiEvaluator:
    try:
        return KittiEvaluator(gt, dt, classes)
    except KittiEvalInputError as err:
        if err.frame is None:
            raise
        path = (gt_dir if err.side == "gt" else dt_dir) / f"{ids[err.frame]}.txt"
        line = _line_of(path, err.row) if err.row is not None else None
        raise DataFormatError(path, str(err).split(": ", 1)[-1], line) from None


def run(args: argparse.Namespace) -> int:
    classes = [c.strip() for c in args.classes.split(",") if c.strip()]
    if args.compare is not None:
        parse_key(args.key)  # fail before reading anything
    dt_dirs = [args.dt] + ([args.compare] if args.compare is not None else [])
    ids = _frame_ids(args.gt, dt_dirs, args.ids)
    gt = _read(args.gt, ids, False, "ground truth")
    dt = _read(args.dt, ids, True, "detections")
    log.info("evaluating %d frames of %s against %s, classes %s", len(ids), args.dt, args.gt, ", ".join(classes))
    result = _evaluator(gt, dt, classes, args.gt, args.dt, ids).result()
    print(result.table(), end="")
    for note in result.ceiling_notes():  # on stderr: stdout stays the reference's table
        print(f"note: {note}", file=sys.stderr)
    out = result.ret_dict()
    if args.compare is not None:
        other = _read(args.compare, ids, True, "compared detections")
        _evaluator(gt, other, classes, args.gt, args.compare, ids)  # names a bad file before bootstrapping
        delta = paired_bootstrap(gt, dt, other, args.key, n=args.bootstrap, seed=args.seed, progress=True)
        print(f"{args.key}: {args.compare} - {args.dt} = {delta.delta:+.4f} "
              f"(95% bootstrap CI [{delta.lo:+.4f}, {delta.hi:+.4f}], {args.bootstrap} frame resamples, "
              f"seed {args.seed})")
        out["paired_bootstrap"] = {"key": args.key, "delta": delta.delta, "lo": delta.lo, "hi": delta.hi,
                                   "n": args.bootstrap, "seed": args.seed, "a": str(args.dt), "b": str(args.compare)}
    if args.json is not None:
        atomic_write_text(args.json, json.dumps(out, indent=1, sort_keys=True) + "\n")
        log.info("wrote %s", args.json)
    return 0
