"""The world's LiDAR reflectance against real KITTI frame 000008, and what LISA rain / snow do to cars.

    .venv/bin/python benchmarks/sim_realism.py [--frames 20] [--lisa-frames 5] [--seed 0]

Prints ``bfr.sim.stats.reflectance_profile`` of the real frame and of the first ``--frames``
val-stream frames of world ``--seed`` (both cropped to the camera's view), then the share of Car-box
returns that LISA rain and snow (severity 2, the official algorithm) leave, on the real frame and on
``--lisa-frames`` world frames.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from bfr.data.kitti import KittiDataset
from bfr.sim.generate import generate_frame, stream_frames
from bfr.sim.stats import car_returns_kept, in_view, reflectance_profile

KITTI = Path(__file__).resolve().parents[1] / "tests" / "data" / "fixtures" / "kitti"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=20, help="world frames for the profile (default 20)")
    ap.add_argument("--lisa-frames", type=int, default=5, help="world frames for LISA (default 5)")
    ap.add_argument("--seed", type=int, default=0, help="world seed (default 0)")
    args = ap.parse_args()
    real = [KittiDataset(KITTI, "val")["000008"]]
    sim = []
    for k in stream_frames("val", args.frames):
        sim.append(in_view(generate_frame(args.seed, k).frame))
    r, s = reflectance_profile(real), reflectance_profile(sim)
    rows = [("returns in view", "n", "{:,}"), ("zero share", "zero", "{:.1%}"), ("q10 / q50 / q90", None, None),
            ("zero share in Car boxes", "zero_in_car", "{:.1%}"),
            ("zero share outside boxes", "zero_off_box", "{:.1%}"),
            ("median in Car boxes", "median_in_car", "{:.2f}")]
    print(f"| statistic | KITTI 000008 | bfr sim ({args.frames} val frames, seed {args.seed}) |\n|---|---|---|")
    for label, key, fmt in rows:
        if key is None:
            cells = [f"{p['q10']:.2f} / {p['q50']:.2f} / {p['q90']:.2f}" for p in (r, s)]
        else:
            cells = [fmt.format(p[key]) for p in (r, s)]
        print(f"| {label} | {cells[0]} | {cells[1]} |")
    for key in r["zero_by_range"]:
        print(f"| zero share at {key} m | {r['zero_by_range'][key]:.1%} | {s['zero_by_range'][key]:.1%} |")
    print(f"| zero share per car (min .. max) | {min(r['zero_per_car']):.2f} .. {max(r['zero_per_car']):.2f} "
          f"| {min(s['zero_per_car']):.2f} .. {max(s['zero_per_car']):.2f} ({len(s['zero_per_car'])} cars) |")
    for name in ("rain", "snow"):
        print(f"| Car returns kept by LISA {name}, s2 | {car_returns_kept(real, name):.1%} "
              f"| {car_returns_kept(sim[:args.lisa_frames], name):.1%} ({args.lisa_frames} frames) |")


if __name__ == "__main__":
    main()
