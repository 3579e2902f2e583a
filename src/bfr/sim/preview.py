"""Pictures of the synthetic world: one frame's camera image with its 2D labels and its LiDAR
bird's-eye view with the 3D labels and the (unlabelled) clutter outlined, and the world's LiDAR
reflectance statistics against the real KITTI frame 000008.

``python -m bfr.sim.preview --out docs --seed 0 --index 7`` (the defaults: a street with a decoy
parked next to the ego car) writes ``sim_frame.png`` and ``sim_bev.png``; ``--reflectance 20 --kitti
tests/data/fixtures/kitti`` also writes ``sim_reflectance.png`` from 20 val-stream frames.
"""
from __future__ import annotations

import argparse
import logging
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

import numpy as np  # noqa: E402

from bfr.data.boxes import box_corners  # noqa: E402
from bfr.sim.generate import SimFrame, generate_frame, stream_frames  # noqa: E402
from bfr.sim.stats import RANGE_BINS, in_view, reflectance_profile  # noqa: E402

log = logging.getLogger(__name__)
_COLORS = {"Car": "lime", "Van": "cyan", "Truck": "magenta", "Pedestrian": "yellow", "Cyclist": "orange",
           "DontCare": "white"}


def save_frame_png(sim: SimFrame, path: Path) -> None:
    """The rendered image with each label's 2D box (class colours; DontCare white, dashed)."""
    image = sim.frame.images["image_2"]
    h, w = image.shape[:2]
    fig = plt.figure(figsize=(w / 100, h / 100), dpi=100)
    ax = fig.add_axes([0, 0, 1, 1])
    ax.imshow(image)
    annos = sim.frame.labels
    rows = [(n, b) for n, b in zip(annos["name"], annos["bbox"])]
    rows += [("DontCare", b) for b in sim.frame.meta["dontcare_bbox"]]
    for name, (x1, y1, x2, y2) in rows:
        ax.add_patch(plt.Rectangle((x1, y1), x2 - x1, y2 - y1, fill=False, lw=1.0, color=_COLORS[name],
                                   ls="--" if name == "DontCare" else "-"))
    ax.set_axis_off()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def save_bev_png(sim: SimFrame, path: Path, x_range=(-10.0, 80.0), y_range=(-35.0, 35.0)) -> None:
    """LiDAR points from above (colour = height), labelled boxes in class colours, clutter in red,
    decoys in magenta."""
    pts = sim.frame.points
    keep = ((pts[:, 0] > x_range[0]) & (pts[:, 0] < x_range[1]) & (pts[:, 1] > y_range[0])
            & (pts[:, 1] < y_range[1]))
    fig, ax = plt.subplots(figsize=(9, 9 * (x_range[1] - x_range[0]) / (y_range[1] - y_range[0])), dpi=110)
    ax.set_facecolor("black")
    ax.scatter(-pts[keep, 1], pts[keep, 0], s=0.4, c=pts[keep, 2], cmap="turbo", vmin=-2.0, vmax=1.0,
               linewidths=0)
    labelled = {sim.scene.objects[v.index].kind for v in sim.views if v.kind not in (None, "DontCare")}
    shown = {v.index: v.kind for v in sim.views}
    for i, obj in enumerate(sim.scene.objects):
        corners = box_corners(obj.box[None])[0, [0, 1, 2, 3, 0]]
        if obj.labelled:
            kind = shown.get(i)
            color = _COLORS.get(kind, "grey") if kind else "grey"
        else:
            color = "magenta" if obj.kind == "decoy" else "red"
        ax.plot(-corners[:, 1], corners[:, 0], color=color, lw=0.8)
    ax.set_xlim(-y_range[1], -y_range[0])
    ax.set_ylim(*x_range)
    ax.set_aspect("equal")
    ax.set_xlabel("-y (m, left of the car is left)")
    ax.set_ylabel("x forward (m)")
    ax.set_title(f"frame {sim.frame.frame_id}: labelled {', '.join(sorted(labelled))} in class colours, "
                 "car-sized clutter red, decoys magenta, out of view grey", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def save_reflectance_png(real: list, sim: list, path: Path) -> None:
    """Reflectance of the points in the camera's view, real KITTI frames ``real`` against world
    frames ``sim`` (``Frame`` lists): histograms on the 0.01 grid, and the share of returns that read
    exactly 0 overall, inside Car boxes, outside every box and per range bin."""
    profiles = {"KITTI (real)": reflectance_profile(real), "bfr sim": reflectance_profile(sim)}
    values = {name: np.concatenate([in_view(f).points[:, 3] for f in frames])
              for name, frames in (("KITTI (real)", real), ("bfr sim", sim))}
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(7.0, 2.8), dpi=300)
    bins = np.arange(-0.005, 1.0, 0.01)
    for (name, v), color in zip(values.items(), ("black", "tab:orange")):
        ax0.hist(v, bins=bins, density=True, histtype="step", color=color, label=f"{name} (n={len(v):,})")
    ax0.set_yscale("log")
    ax0.set_xlabel("reflectance")
    ax0.set_ylabel("density (log)")
    ax0.set_title("(a) reflectance of in-view returns", fontsize=9)
    ax0.legend(fontsize=6, loc="upper right")
    keys = ["all", "in Car", "off box"] + [f"{lo:.0f}-{hi:.0f} m" for lo, hi in RANGE_BINS]
    width = 0.38
    for j, ((name, p), color) in enumerate(zip(profiles.items(), ("black", "tab:orange"))):
        shares = [p["zero"], p["zero_in_car"], p["zero_off_box"], *p["zero_by_range"].values()]
        ax1.bar(np.arange(len(keys)) + (j - 0.5) * width, np.array(shares) * 100, width, color=color, label=name)
    ax1.set_xticks(np.arange(len(keys)), keys, rotation=35, ha="right", fontsize=7)
    ax1.set_ylabel("returns at exactly 0 (%)")
    ax1.set_title("(b) zero-reflectance share", fontsize=9)
    ax1.legend(fontsize=6, loc="upper left")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Save the image and BEV pictures of one synthetic frame.")
    parser.add_argument("--out", default="docs", help="folder for sim_frame.png and sim_bev.png (default: docs)")
    parser.add_argument("--seed", type=int, default=0, help="world seed (default: 0)")
    parser.add_argument("--index", type=int, default=7, help="frame index k (default: 7)")
    parser.add_argument("--reflectance", type=int, default=0,
                        help="also write sim_reflectance.png from this many val-stream frames (default: 0, no)")
    parser.add_argument("--kitti", default="tests/data/fixtures/kitti",
                        help="KITTI root whose val frames are the real side of sim_reflectance.png "
                        "(default: tests/data/fixtures/kitti, the real frames kept in the repository)")
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    sim = generate_frame(args.seed, args.index)
    save_frame_png(sim, out / "sim_frame.png")
    save_bev_png(sim, out / "sim_bev.png")
    log.info("wrote %s and %s", out / "sim_frame.png", out / "sim_bev.png")
    if args.reflectance:
        from bfr.data.kitti import KittiDataset

        real = list(KittiDataset(args.kitti, "val", load_images=False))
        sim_frames = [generate_frame(args.seed, k).frame for k in stream_frames("val", args.reflectance)]
        save_reflectance_png(real, sim_frames, out / "sim_reflectance.png")
        log.info("wrote %s", out / "sim_reflectance.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
