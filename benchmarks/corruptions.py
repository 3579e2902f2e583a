"""Median time of every registered corruption at every severity on a ~120k-point frame and a
375 x 1242 image, against the targets and the reference implementation's figures.

The frame: an HDL-64E-like full scan (64 beams x 1900 azimuth steps = 121,600 rays over a ground
plane and far walls, 10 car boxes with points on their surfaces), the real KITTI image and
calibration of fixture 000008. Reference figures are those of docs/reference-implementations.md,
'Reference run times' (measured on 2 cores): LISA rain / snow 14 s, Hahner fog 0.7 s, object-level
ops 1 s for 10 boxes, KITTI-C zoom motion blur 0.29 s (s=1) to 1.46 s (s=5). Baselines measured in
this same run, on this machine: a copy of the frame's arrays (a memory-bandwidth yardstick) and the
reference's algorithms where they are cheap to replay: zoom blur with ``scipy.ndimage.zoom`` per
layer, and the reference's per-point Python in-box test for one box.

    .venv/bin/python benchmarks/corruptions.py             # all entries, 5 repeats
    .venv/bin/python benchmarks/corruptions.py --quick     # 2 repeats, severities 1 and max
    .venv/bin/python benchmarks/corruptions.py --names fog zoom_blur --json out.json
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import scipy.ndimage as ndi

from bfr.bench.profile import median_ms as shared_median_ms
from bfr.corrupt import apply, info, names
from bfr.data import Frame
from bfr.data.boxes import Boxes3D
from bfr.data.kitti import read_calib, read_image

FIXTURES = Path(__file__).resolve().parents[1] / "tests" / "data" / "fixtures" / "kitti" / "training"

#: Targets (ms, median): LiDAR 50 (rain / snow / fog 150), camera 100; an entry of modality "both"
#: has the sum of its two parts' targets; calibration entries the LiDAR target.
LIDAR_MS, WEATHER_LIDAR_MS, CAMERA_MS = 50.0, 150.0, 100.0
#: Reference run times (seconds per frame, 2 cores; docs/reference-implementations.md), by entry name.
REFERENCE_S = {"rain": 14.0, "snow": 14.0, "fog": 0.7}
OBJECT_LEVEL = ("moving_object", "local_density", "local_cutout", "local_gaussian", "local_uniform",
                "local_impulse", "shear", "scale", "rotation")
ZOOM_REFERENCE_S = {1: 0.29, 5: 1.46}  # KITTI-C motion blur, measured at s=1 and s=5 only
#: The reference run time of the zoom blur at s=5 (21 scipy.ndimage.zoom layers) on an idle
#: 2-core machine: this run's replay of the same algorithm measures how loaded this machine is.
SCIPY_ZOOM_S5_IDLE_MS = 1460.0


def target_ms(name: str) -> float:
    modality = info(name).modality
    lidar = WEATHER_LIDAR_MS if name in ("rain", "snow", "fog") else LIDAR_MS
    return {"lidar": lidar, "camera": CAMERA_MS, "both": lidar + CAMERA_MS, "calibration": LIDAR_MS}[modality]


def reference_s(name: str, severity: int) -> float | None:
    if name in REFERENCE_S:
        return REFERENCE_S[name]
    if name in OBJECT_LEVEL:
        return 1.0
    if name == "motion_blur":
        lo, hi = ZOOM_REFERENCE_S[1], ZOOM_REFERENCE_S[5]
        return lo + (hi - lo) * (severity - 1) / 4  # linear between the two measured ends
    return None


def scan_frame(seed: int = 0) -> Frame:
    """The benchmark frame (see the module doc)."""
    g = np.random.default_rng(seed)
    elev = np.deg2rad(np.linspace(2.0, -24.9, 64))
    azim = np.linspace(-np.pi, np.pi, 1900, endpoint=False)
    el, az = np.meshgrid(elev, azim, indexing="ij")
    el, az = el.ravel(), az.ravel()
    r = np.where(el < -0.01, 1.73 / np.tan(-np.minimum(el, -0.01)), 0.0)
    far = (r <= 0) | (r > 80)
    r[far] = g.uniform(20, 80, far.sum())
    r += g.normal(0, 0.02, r.shape)
    xyz = np.column_stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)])
    boxes = np.column_stack([g.uniform(8, 40, 10), g.uniform(-8, 8, 10), np.full(10, -0.93),
                             g.uniform(3.5, 4.5, 10), g.uniform(1.6, 1.9, 10), g.uniform(1.4, 1.7, 10),
                             g.uniform(-np.pi, np.pi, 10)])
    on_boxes = []
    for b in boxes:  # 400 points on the faces of each box
        local = g.uniform(-0.5, 0.5, (400, 3))
        axis = g.integers(0, 3, 400)
        local[np.arange(400), axis] = np.sign(local[np.arange(400), axis]) * 0.5
        local *= b[3:6]
        c, s = np.cos(b[6]), np.sin(b[6])
        on_boxes.append(local @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]]) + b[:3])
    xyz = np.concatenate([xyz[: len(xyz) - 4000], *on_boxes])
    intensity = np.clip(g.beta(2, 5, len(xyz)) * (1.2 - np.linalg.norm(xyz, axis=1) / 100), 0, 1)
    points = np.column_stack([xyz, intensity]).astype(np.float32)
    image = read_image(FIXTURES / "image_2" / "000008.png")
    calib = read_calib(FIXTURES / "calib" / "000008.txt")
    meta = {"dataset": "kitti", "forward_axis": "x", "image_shape": image.shape[:2]}
    # the previous sample (MultiCorrupt temporal misalignment swaps it in): the same scan, jittered
    prev = Frame("bench-prev", points + g.normal(0, 0.05, points.shape).astype(np.float32),
                 {"image_2": image[:, ::-1].copy()}, calib=calib, boxes=Boxes3D(boxes),
                 meta=dict(meta, prev_frame=None))
    return Frame("bench", points, {"image_2": image}, calib=calib, boxes=Boxes3D(boxes),
                 meta=dict(meta, prev_frame=prev))


def median_ms(fn, repeats: int) -> float:
    """Median ms of ``fn`` after a warm-up (the shared timer of ``bfr.bench.profile``)."""
    return shared_median_ms([fn], repeats)[0]


def scipy_zoom_blur(image: np.ndarray, factors) -> np.ndarray:
    """The reference algorithm (KITTI-C zoom blur): per factor a centre crop zoomed by scipy.ndimage.zoom."""
    x = image / 255.0
    h, w = x.shape[:2]
    acc = x.copy()
    for z in factors:
        ch, cw = int(np.ceil(h / z)), int(np.ceil(w / z))
        t, l = (h - ch) // 2, (w - cw) // 2
        up = ndi.zoom(x[t:t + ch, l:l + cw], (z, z, 1), order=1)
        th, tw = (up.shape[0] - h) // 2, (up.shape[1] - w) // 2
        acc += up[th:th + h, tw:tw + w]
    return (np.clip(acc / (len(factors) + 1), 0, 1) * 255).astype(np.uint8)


def loop_in_box(points: np.ndarray, box: np.ndarray) -> int:
    """The reference's per-point in-box test (``bbox_util.py``) for one box; returns the count inside."""
    cx, cy, cz, dx, dy, dz, yaw = (float(v) for v in box)
    c, s = np.cos(yaw), np.sin(yaw)
    n = 0
    for x, y, z in points[:, :3].tolist():
        sx, sy, sz = x - cx, y - cy, z - cz
        if abs(sz) <= dz / 2 and abs(sx * c + sy * s) <= dx / 2 and abs(sy * c - sx * s) <= dy / 2:
            n += 1
    return n


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=5, help="timed calls per entry and severity (default 5)")
    parser.add_argument("--quick", action="store_true", help="2 repeats, severities 1 and max only")
    parser.add_argument("--names", nargs="+", help="only these entries (default: every registry entry)")
    parser.add_argument("--json", help="also write the rows to this JSON file")
    args = parser.parse_args(argv)
    repeats = 2 if args.quick else args.repeats
    frame = scan_frame()
    print(f"frame: {len(frame.points)} points, image {frame.images['image_2'].shape}, {len(frame.boxes)} boxes")

    from bfr.corrupt.camera import kittic_zoom_factors, zoom_blur

    image, f5 = frame.images["image_2"], kittic_zoom_factors(0.10)
    base = {
        "frame_copy": median_ms(lambda: (frame.points.copy(), image.copy()), repeats),
        "scipy_zoom_blur_s5": median_ms(lambda: scipy_zoom_blur(image, f5), max(1, repeats // 2)),
        "zoom_blur_s5": median_ms(lambda: zoom_blur(image, f5), repeats),
        "loop_in_box_1": median_ms(lambda: loop_in_box(frame.points, frame.boxes.tensor[0]), 1),
    }
    yard_factors = f5[-1:]  # one reference layer (z = 1.1), re-timed before every entry

    def load_now() -> float:
        one = median_ms(lambda: scipy_zoom_blur(image, yard_factors), 2)
        return max(1.0, one / (SCIPY_ZOOM_S5_IDLE_MS / len(f5)))

    load = max(1.0, base["scipy_zoom_blur_s5"] / SCIPY_ZOOM_S5_IDLE_MS)
    print(f"baselines (this run): frame copy {base['frame_copy']:.2f} ms; zoom blur s5 (21 layers): "
          f"reference scipy.ndimage.zoom {base['scipy_zoom_blur_s5']:.0f} ms vs ours {base['zoom_blur_s5']:.0f} ms "
          f"({base['scipy_zoom_blur_s5'] / base['zoom_blur_s5']:.1f}x); reference per-point in-box test: "
          f"{base['loop_in_box_1']:.0f} ms per box ({10 * base['loop_in_box_1'] / 1e3:.1f} s for 10)")
    print(f"load factor {load:.2f} (the reference zoom blur took {base['scipy_zoom_blur_s5']:.0f} ms here, "
          f"{SCIPY_ZOOM_S5_IDLE_MS:.0f} ms on the reference's idle 2-core machine); 'idle ms' = median / load, "
          "with the load re-measured before each entry by one reference zoom layer\n")

    rows = []
    print(f"| {'corruption':24s} | modality    | s | median ms | load | idle ms | target ms | ok | ref s  "
          "| ref / idle |\n"
          f"|{'-' * 26}|-------------|---|-----------|------|---------|-----------|----|--------|------------|")
    for name in args.names or names():
        load = load_now()
        sev = sorted(info(name).severities)
        if args.quick:
            sev = sorted({sev[0], sev[-1]})
        for s in sev:
            row = {"name": name, "modality": info(name).modality, "severity": s, "target_ms": target_ms(name),
                   "reference_s": reference_s(name, s)}
            try:
                ms = median_ms(lambda: apply(frame, name, s, seed=0), repeats)
            except Exception as err:  # report and go on: one broken entry must not hide the others
                row.update(error=f"{type(err).__name__}: {err}", ok=False)
                rows.append(row)
                print(f"| {name:24s} | {row['modality']:11s} | {s} | error: {row['error'][:90]}", flush=True)
                continue
            idle = ms / load
            ref = row["reference_s"]
            row.update(median_ms=round(ms, 2), idle_ms=round(idle, 2), load=round(load, 2), ok=idle <= row["target_ms"],
                       speedup_vs_reference=None if ref is None else round(1e3 * ref / idle, 1))
            rows.append(row)
            print(f"| {name:24s} | {row['modality']:11s} | {s} | {ms:9.1f} | {load:4.1f} | {idle:7.1f} | "
                  f"{row['target_ms']:9.0f} | "
                  f"{'ok' if row['ok'] else 'NO':2s} | {'-' if ref is None else f'{ref:.2f}':>6s} | "
                  f"{'-' if ref is None else str(row['speedup_vs_reference']) + 'x':>10s} |", flush=True)
    missed = [r for r in rows if not r["ok"]]
    print(f"\n{len(rows) - len(missed)} / {len(rows)} (entry, severity) pairs within target (idle ms)"
          + ("" if not missed else "; not: " + ", ".join(f"{r['name']} s{r['severity']}" for r in missed)))
    if args.json:
        Path(args.json).write_text(json.dumps({"baselines_ms": base, "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
