"""KITTI evaluator speed on a KITTI-val-sized set (3,769 frames; Car, Pedestrian, Cyclist).

    .venv/bin/python benchmarks/kitti_eval.py [--frames 3769] [--root DIR] [--baseline-frames N]

Generates (once, cached under ``--root``) a synthetic label_2 / result folder pair with the object
statistics of KITTI val (about 4 Cars, 1 Pedestrian, 0.3 Cyclists, Vans, Trucks and DontCare regions
per frame, projected through the calibration of the real KITTI fixture frame), then times
``bfr eval kitti`` stages: reading the files, overlaps + matching for the three classes, and the
whole command in a fresh process. The baseline, measured in the same run on the same frames (the
first 500 by default, ``--baseline-frames 0`` for all), is a literal per-frame, per-threshold
loop port of the official algorithm (``tests/_kitti_loop_reference.py``); the benchmark checks that
both give the same AP_R40 to 1e-4. Wall and CPU seconds are printed; the targets are judged on CPU
seconds, which a machine shared with other jobs does not inflate.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from bfr.data.boxes import Boxes3D
from bfr.data.kitti import (boxes_to_annos, concat_annos, dontcare_annos, read_calib, read_label, write_label,
                            write_result)
from bfr.eval.kitti import KittiEvaluator

REPO = Path(__file__).resolve().parents[1]
CALIB = REPO / "tests" / "data" / "fixtures" / "kitti" / "training" / "calib" / "000000.txt"
IMAGE_SHAPE = (375, 1242)
#: class -> (mean objects per frame, mean l, w, h in metres): KITTI train label statistics, rounded.
CLASS_STATS = {
    "Car": (3.8, (3.9, 1.6, 1.5)), "Pedestrian": (0.6, (0.8, 0.6, 1.75)), "Cyclist": (0.2, (1.76, 0.6, 1.74)),
    "Van": (0.4, (5.1, 1.9, 2.2)), "Truck": (0.15, (10.1, 2.6, 3.3)),
}
#: What the speed target asks of ``bfr eval kitti`` on this set: at least 10x the official algorithm, <= 5 s.
TARGET_SECONDS, TARGET_RATIO = 5.0, 10.0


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
    """(result, wall seconds, CPU seconds of this process)."""
    t, c = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - t, time.process_time() - c


def _child_seconds(args: list[str]) -> tuple[float, float]:
    """(wall, CPU) seconds of ``python ARGS`` in a fresh interpreter (start-up and imports included;
    CPU = user + system time of the child)."""
    env = dict(os.environ, PYTHONPATH=str(REPO / "src") + os.pathsep + os.environ.get("PYTHONPATH", ""))
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    subprocess.run([sys.executable, *args], check=True, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wall = time.perf_counter() - t
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def _cli_seconds(root: Path) -> tuple[float, float]:
    """(wall, CPU) seconds of ``bfr eval kitti`` on the set in a fresh interpreter."""
    return _child_seconds(["-m", "bfr.cli", "eval", "kitti", "--gt", str(root / "gt"), "--dt", str(root / "dt")])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=3769, help="frames in the generated set (default 3769)")
    parser.add_argument("--root", type=Path, default=Path("/tmp/bfr_kitti_val_like"),
                        help="folder of the generated set (reused when it exists; default /tmp/bfr_kitti_val_like)")
    parser.add_argument("--baseline-frames", type=int, default=500,
                        help="frames on which the loop-port baseline runs, 0 for all (default 500; all 3,769 take "
                        "several CPU minutes)")
    parser.add_argument("--repeat", type=int, default=3,
                        help="timed repetitions of the evaluation and of the command (best kept; default 3)")
    args = parser.parse_args(argv)
    classes = ("Car", "Pedestrian", "Cyclist")
    ids, t_gen, _ = _timed(lambda: generate(args.root, args.frames))
    (gt, dt), read_wall, read_cpu = _timed(lambda: ([read_label(args.root / "gt" / f"{i}.txt") for i in ids],
                                                    [read_label(args.root / "dt" / f"{i}.txt") for i in ids]))
    evals = [_timed(lambda: KittiEvaluator(gt, dt, classes).result()) for _ in range(args.repeat)]
    res = evals[0][0]
    eval_wall, eval_cpu = min(e[1] for e in evals), min(e[2] for e in evals)
    cli = [_cli_seconds(args.root) for _ in range(args.repeat)]
    cli_wall, cli_cpu = min(c[0] for c in cli), min(c[1] for c in cli)
    # baseline for the start-up: what importing torch alone costs (the command must not pay it)
    imp = [_child_seconds(["-c", "import torch"]) for _ in range(args.repeat)]
    torch_wall, torch_cpu = min(c[0] for c in imp), min(c[1] for c in imp)
    n_gt = sum(int((a["name"] != "DontCare").sum()) for a in gt)
    n_dt = sum(len(a["name"]) for a in dt)

    sys.path.insert(0, str(REPO / "tests"))
    from _kitti_loop_reference import loop_reference_result

    k = args.baseline_frames or len(ids)
    ref, loop_wall, loop_cpu = _timed(lambda: loop_reference_result(gt[:k], dt[:k], classes))
    small, small_wall, small_cpu = _timed(lambda: KittiEvaluator(gt[:k], dt[:k], classes).result())
    same = all(np.allclose(ref[m], small.ap_r40[m], atol=1e-4) for m in ref)
    # the loop port's cost is linear in frames (per frame and threshold, at most 41 thresholds)
    full_loop_cpu = loop_cpu * len(ids) / k

    print(f"KITTI evaluation, {len(ids)} frames, {n_gt} objects, {n_dt} detections, classes {', '.join(classes)}")
    print(f"{'stage':<52}{'wall s':>9}{'CPU s':>9}")
    rows = [("read label + result files", read_wall, read_cpu),
            (f"evaluate (overlaps + matching), best of {args.repeat}", eval_wall, eval_cpu),
            ("total (read + evaluate)", read_wall + eval_wall, read_cpu + eval_cpu),
            (f"bfr eval kitti, fresh process, best of {args.repeat}", cli_wall, cli_cpu),
            (f"python -c 'import torch', best of {args.repeat}", torch_wall, torch_cpu),
            (f"official algorithm (loop port), {k} frames", loop_wall, loop_cpu),
            (f"this evaluator, same {k} frames", small_wall, small_cpu)]
    for name, wall, cpu in rows:
        print(f"{name:<52}{wall:>9.2f}{cpu:>9.2f}")
    print(f"generate set (cached after the first run): {t_gen:.2f} s")
    print(f"bfr eval kitti / python -c 'import torch' (CPU): {cli_cpu / torch_cpu:.2f}x")
    print(f"identical AP_R40 (1e-4) on {k} frames: {same}")
    print(f"ratio official algorithm / this evaluator, same {k} frames (CPU): {loop_cpu / small_cpu:.1f}x")
    scale = "measured" if k == len(ids) else f"scaled linearly from {k} frames"
    for what, cpu in (("read + evaluate", read_cpu + eval_cpu), ("the bfr eval kitti command", cli_cpu)):
        ok = cpu <= TARGET_SECONDS and full_loop_cpu / cpu >= TARGET_RATIO
        print(f"official algorithm on {len(ids)} frames ({full_loop_cpu:.0f} CPU s, {scale}) / {what} "
              f"({cpu:.2f} CPU s): {full_loop_cpu / cpu:.1f}x; target >= {TARGET_RATIO:.0f}x and <= "
              f"{TARGET_SECONDS:.0f} s: {'met' if ok else 'MISSED'}")
    print(f"Car_3d/moderate_R40 = {res.ret_dict()['Car_3d/moderate_R40']:.4f}")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
