"""KITTI evaluator speed on a KITTI-val-sized set (3,769 frames; Car, Pedestrian, Cyclist).

    .venv/bin/python benchmarks/kitti_eval.py [--frames 3769] [--root DIR] [--baseline-frames 150]

Generates (once, cached under ``--root``) a synthetic label_2 / result folder pair with the object
statistics of KITTI val (about 4 Cars, 1 Pedestrian, 0.3 Cyclists, Vans, Trucks and DontCare regions
per frame, projected through the calibration of the real KITTI fixture frame), then times
``bfr eval kitti`` stages: reading the files, overlaps + matching for the three classes. The
baseline measured in the same run is a literal per-frame, per-threshold loop port of the reference
algorithm (``tests/_kitti_loop_reference.py``) on the first ``--baseline-frames`` frames, compared
with this evaluator on the same frames; the issue's figure for the reference CPU port on the full
set (~50 s) is printed for context, it is not measured here.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from bfr.data.boxes import Boxes3D
from bfr.data.kitti import (boxes_to_annos, concat_annos, dontcare_annos, read_calib, read_label, write_label,
                            write_result)
from bfr.eval.kitti import KittiEvaluator

REPO = Path(__file__).resolve().parents[1]
CALIB = REPO.parent / "shared" / "fixtures" / "kitti" / "training" / "calib" / "000000.txt"
IMAGE_SHAPE = (375, 1242)
#: class -> (mean objects per frame, mean l, w, h in metres): KITTI train label statistics, rounded.
CLASS_STATS = {
    "Car": (3.8, (3.9, 1.6, 1.5)), "Pedestrian": (0.6, (0.8, 0.6, 1.75)), "Cyclist": (0.2, (1.76, 0.6, 1.74)),
    "Van": (0.4, (5.1, 1.9, 2.2)), "Truck": (0.15, (10.1, 2.6, 3.3)),
}
REFERENCE_CPU_SECONDS = 50.0  # the reference evaluator's CPU port on this set size, 2 cores


def _frame(rng: np.random.Generator, calib) -> tuple[dict, dict]:
    """Ground truth and jittered detections (misses, false positives, scores) of one frame."""
    names, boxes = [], []
    for name, (mean, lwh) in CLASS_STATS.items():
        n = rng.poisson(mean)
        x = rng.uniform(4, 60, n)
        y = rng.uniform(-0.45, 0.45, n) * x
        dims = np.asarray(lwh) * rng.uniform(0.85, 1.15, (n, 3))
        z = -1.7 + dims[:, 2] / 2
        boxes.append(np.column_stack([x, y, z, dims, rng.uniform(-np.pi, np.pi, n)]))
        names += [name] * n
    gt_boxes = np.concatenate(boxes)
    truncated = np.round(np.clip(rng.exponential(0.08, len(names)), 0, 0.9), 2)
    occluded = rng.choice(4, len(names), p=[0.55, 0.25, 0.15, 0.05])
    gt = boxes_to_annos(Boxes3D(gt_boxes), names, calib, image_shape=IMAGE_SHAPE,
                        truncated=truncated, occluded=occluded)
    regions = rng.poisson(1.2)
    u = rng.uniform(0, 1150, regions)
    v = rng.uniform(140, 220, regions)
    gt = concat_annos(gt, dontcare_annos(np.column_stack([u, v, u + rng.uniform(8, 80, regions),
                                                          v + rng.uniform(8, 40, regions)])))
    hit = rng.random(len(names)) > 0.15
    det = gt_boxes[hit].copy()
    det[:, :3] += rng.normal(0, 0.06, (len(det), 3)) * (1 + det[:, :1] / 40)
    det[:, 3:6] *= rng.normal(1, 0.03, (len(det), 3))
    det[:, 6] += rng.normal(0, 0.03, len(det))
    det_names = list(np.array(names)[hit])
    n_fp = rng.poisson(2.0)
    fp_class = rng.choice(["Car", "Pedestrian", "Cyclist"], n_fp, p=[0.6, 0.25, 0.15])
    fp = [[rng.uniform(4, 60), rng.uniform(-20, 20), -1.0, *CLASS_STATS[c][1], rng.uniform(-np.pi, np.pi)]
          for c in fp_class]
    det = np.concatenate([det, np.asarray(fp, dtype=np.float64).reshape(-1, 7)])
    det_names += list(fp_class)
    scores = np.concatenate([rng.beta(5, 2, int(hit.sum())), rng.beta(2, 4, n_fp)])
    dt = boxes_to_annos(Boxes3D(det), det_names, calib, image_shape=IMAGE_SHAPE, scores=scores)
    return gt, dt


def generate(root: Path, frames: int = 3769, seed: int = 0) -> list[str]:
    """Write ``root/{gt,dt}/%06d.txt`` and ``root/ids.txt`` (skipped when already generated)."""
    marker = root / "generated.json"
    params = {"frames": frames, "seed": seed, "version": 3}
    ids = [f"{i:06d}" for i in range(frames)]
    if marker.exists() and json.loads(marker.read_text()) == params:
        return ids
    calib = read_calib(CALIB)
    rng = np.random.default_rng(seed)
    (root / "gt").mkdir(parents=True, exist_ok=True)
    (root / "dt").mkdir(parents=True, exist_ok=True)
    for i in ids:
        gt, dt = _frame(rng, calib)
        write_label(root / "gt" / f"{i}.txt", gt)
        write_result(root / "dt" / f"{i}.txt", dt)
    (root / "ids.txt").write_text("\n".join(ids) + "\n")
    marker.write_text(json.dumps(params))
    return ids


def _timed(fn):
    t = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=3769, help="frames in the generated set (default 3769)")
    parser.add_argument("--root", type=Path, default=Path("/tmp/bfr_kitti_val_like"),
                        help="folder of the generated set (reused when it exists)")
    parser.add_argument("--baseline-frames", type=int, default=150,
                        help="frames on which the loop-port baseline is timed (default 150)")
    parser.add_argument("--repeat", type=int, default=3, help="timed repetitions of the evaluation (best kept)")
    args = parser.parse_args(argv)
    classes = ("Car", "Pedestrian", "Cyclist")
    ids, t_gen = _timed(lambda: generate(args.root, args.frames))
    (gt, dt), t_read = _timed(lambda: ([read_label(args.root / "gt" / f"{i}.txt") for i in ids],
                                       [read_label(args.root / "dt" / f"{i}.txt") for i in ids]))
    best = np.inf
    for _ in range(args.repeat):
        res, t_eval = _timed(lambda: KittiEvaluator(gt, dt, classes).result())
        best = min(best, t_eval)
    n_gt = sum(int((a["name"] != "DontCare").sum()) for a in gt)
    n_dt = sum(len(a["name"]) for a in dt)

    sys.path.insert(0, str(REPO / "tests"))
    from _kitti_loop_reference import loop_reference_result

    k = args.baseline_frames
    ref, t_loop = _timed(lambda: loop_reference_result(gt[:k], dt[:k], classes))
    small, t_small = _timed(lambda: KittiEvaluator(gt[:k], dt[:k], classes).result())
    same = all(np.allclose(ref[m], small.ap_r40[m], atol=1e-4) for m in ref)

    print(f"KITTI evaluation, {len(ids)} frames, {n_gt} objects, {n_dt} detections, classes {', '.join(classes)}")
    print(f"{'stage':<44}{'seconds':>10}")
    print(f"{'generate set (cached after the first run)':<44}{t_gen:>10.2f}")
    print(f"{'read label + result files':<44}{t_read:>10.2f}")
    print(f"{'evaluate (overlaps + matching), best of ' + str(args.repeat):<44}{best:>10.2f}")
    print(f"{'total (read + evaluate)':<44}{t_read + best:>10.2f}")
    print(f"{'loop-port baseline, first ' + str(k) + ' frames':<44}{t_loop:>10.2f}")
    print(f"{'this evaluator, same ' + str(k) + ' frames':<44}{t_small:>10.2f}")
    print(f"ratio on {k} frames (loop port / this): {t_loop / t_small:.1f}x; identical AP_R40: {same}")
    print(f"full set vs the issue's reference CPU figure (~{REFERENCE_CPU_SECONDS:.0f} s, not measured here): "
          f"{REFERENCE_CPU_SECONDS / (t_read + best):.1f}x; target <= 5 s: {'met' if t_read + best <= 5 else 'MISSED'}")
    print(f"Car_3d/moderate_R40 = {res.ret_dict()['Car_3d/moderate_R40']:.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
