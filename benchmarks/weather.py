"""Median time of each part of the weather corruptions (LiDAR, camera) per severity.

Targets: rain / snow / fog LiDAR part <= 150 ms on a ~120k-point frame, camera parts
<= 100 ms on a 375 x 1242 image, 2 cores. Frame: the 121,600-point scan of
``benchmarks/corruptions.py`` (``scan_frame``) and the real KITTI image 000008. Reference figures
(docs/reference-implementations.md, 'Reference run times'; 2 cores): LISA 14 s, Hahner fog 0.7 s
per frame. Baseline
measured in this run: Hahner's per-point fog loop (the reference's structure) on a 4,000-point
slice, scaled per point to the whole frame, checked equal to ours on that slice.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/weather.py [--repeats 5]

(On a shared machine OpenBLAS threads make every small matmul, e.g. the camera projection of the
sunlight entry, 10-20x slower; one thread is the honest setting.)
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from corruptions import median_ms, scan_frame  # same folder: the shared frame and timer
from bfr.corrupt import weather
from bfr.corrupt.fog_model import R0_STEP, backscatter_ratio, simulate_fog, soft_target_table
from bfr.corrupt.lisa import MARSHALL_GUNN, MARSHALL_PALMER, lisa


def fog_per_point(points: np.ndarray, alpha: float) -> np.ndarray:
    """Hahner's fog as the reference runs it: one Python iteration per point (no range noise)."""
    _, fog_distance, fog_integral = soft_target_table(alpha)
    ratio = backscatter_ratio(alpha)
    out = points.astype(np.float64)
    for i, p in enumerate(points.astype(np.float64)):
        r = float(np.linalg.norm(p[:3]))
        i0 = p[3] * 255.0
        hard = np.round(np.exp(-2 * alpha * r) * i0)
        k = min(int(round(r / R0_STEP)), len(fog_integral) - 1)
        fog = min(fog_integral[k] * i0 * r * r * ratio, 255.0)
        if fog > hard:
            out[i, :3] = p[:3] * fog_distance[k] / r
            out[i, 3] = fog / 255.0
        else:
            out[i, 3] = hard / 255.0
    return out.astype(np.float32)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=5, help="timed calls per cell (median reported)")
    args = parser.parse_args(argv)
    frame = scan_frame()
    points, image = frame.points, frame.images["image_2"]
    rng = np.random.default_rng(0)

    sl = points[:4000]
    ours_slice, _ = simulate_fog(sl, 0.06, rng, noise=0.0)
    if not np.allclose(fog_per_point(sl, 0.06), ours_slice, atol=1e-5):
        raise SystemExit("per-point fog baseline disagrees with simulate_fog")
    t0 = time.perf_counter()
    fog_per_point(sl, 0.06)
    loop_s = (time.perf_counter() - t0) * len(points) / len(sl)
    print(f"frame: {len(points)} points, image {image.shape}; per-point fog loop (this run, scaled): "
          f"{loop_s:.2f} s / frame")

    parts = {
        "rain L": lambda s: lisa(points, weather.RATES[s - 1], MARSHALL_PALMER, rng),
        "snow L": lambda s: lisa(points, weather.RATES[s - 1], MARSHALL_GUNN, rng),
        "fog L": lambda s: simulate_fog(points, weather.FOG_ALPHA[s - 1], rng),
        "snow C": lambda s: weather.kittic_tone(weather.snow_image(image, weather.SNOW_LAYER[s - 1], rng), 0.3, 0.7),
        "rain C": lambda s: weather.kittic_tone(weather.rain_image(image, weather.RAIN_DENSITY[s - 1], rng), 0.3, 0.7),
        "fog C": lambda s: weather.kittic_tone(weather.fog_image(image, weather.FOG_FRACTAL[s - 1], rng),
                                               weather.FOG_GRAY[s - 1], None),
        "sun C": lambda s: weather.sun_flare(image, weather.SUN_SIGMA[s - 1], rng),
    }
    table = {name: [median_ms(lambda: fn(s), args.repeats) for s in range(1, 6)] for name, fn in parts.items()}
    print("\n| part | target ms | s=1 | s=2 | s=3 | s=4 | s=5 | worst vs reference |")
    print("|---|---|---|---|---|---|---|---|")
    for name, row in table.items():
        target = 150 if name.endswith("L") else 100
        ref = {"rain L": 14.0, "snow L": 14.0}.get(name)
        vs = f"{ref * 1e3 / max(row):.0f}x faster than 14 s" if ref else ""
        if name == "fog L":
            vs = f"{700 / max(row):.0f}x vs 0.7 s; {loop_s * 1e3 / max(row):.0f}x vs per-point loop"
        print(f"| {name} | {target} | " + " | ".join(f"{v:.1f}" for v in row) + f" | {vs} |")
    over = [n for n, row in table.items() if max(row) > (150 if n.endswith("L") else 100)]
    print("\nall parts within target" if not over else f"\nover target: {', '.join(over)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
