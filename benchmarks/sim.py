"""Speed of the synthetic world at full resolution (1242 x 375 image, 64 x 2083 LiDAR rays).

    .venv/bin/python benchmarks/sim.py [--frames 8] [--difficulty 200]

Prints, per stage, CPU seconds per frame (``time.process_time``: this process only, so the figure is
per core and does not count other jobs on a shared machine) and wall seconds, the resulting frames/s
per core against the issue's target (>= 2), and a baseline measured in the same run: the same
camera rays cast through trimesh's ``RayMeshIntersector.intersects_first`` (its Embree wrapper)
versus this package's direct ``embreex`` call. ``--difficulty N`` also prints the Car easy /
moderate / hard counts of frames 0..N-1 of seed 0.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

import numpy as np
import trimesh
from trimesh.ray.ray_pyembree import RayMeshIntersector

from bfr.data.kitti import write_frame
from bfr.sim import camera, labels, lidar
from bfr.sim.generate import frame_id, generate_frame
from bfr.sim.scene import build_scene
from bfr.sim.stats import KITTI_LIKE_SHARES, difficulty_counts
from bfr.data.frame import Frame

TARGET_FPS_PER_CORE = 2.0


class Clock:
    """Accumulates CPU and wall seconds per named stage."""

    def __init__(self):
        self.cpu: dict[str, float] = {}
        self.wall: dict[str, float] = {}

    def __call__(self, name, fn, *args):
        c, w = time.process_time(), time.perf_counter()
        out = fn(*args)
        self.cpu[name] = self.cpu.get(name, 0.0) + time.process_time() - c
        self.wall[name] = self.wall.get(name, 0.0) + time.perf_counter() - w
        return out


def speed(n_frames: int) -> None:
    clock = Clock()
    generate_frame(0, 10_000)  # warm caches (camera rays, imports) outside the timing
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(n_frames):
            rngs = np.random.default_rng([0, k]).spawn(3)
            scene = clock("scene", build_scene, rngs[0])
            clock("bvh", lambda: scene.ray_scene)
            points, _ = clock("lidar", lidar.scan, scene, rngs[1])
            image, instance = clock("camera", camera.render, scene, rngs[2])
            calib = camera.kitti_calib()
            views = clock("labels", labels.object_views, scene, instance, points, calib)
            annos, boxes, dontcare = labels.make_annos(scene, views, calib)
            frame = Frame(frame_id(k), points, {"image_2": image}, calib, boxes, annos,
                          {"dontcare_bbox": dontcare})
            clock("write", write_frame, tmp, frame)
    total_cpu, total_wall = sum(clock.cpu.values()), sum(clock.wall.values())
    print(f"bfr sim speed, {n_frames} frames at 1242x375 + 64x{lidar.AZIMUTH_STEPS} rays "
          f"(cpu count {os.cpu_count()}, load avg {os.getloadavg()[0]:.1f})")
    print(f"{'stage':<8} {'cpu s/frame':>12} {'wall s/frame':>13}")
    for name in clock.cpu:
        print(f"{name:<8} {clock.cpu[name] / n_frames:>12.3f} {clock.wall[name] / n_frames:>13.3f}")
    fps = n_frames / total_cpu
    print(f"{'total':<8} {total_cpu / n_frames:>12.3f} {total_wall / n_frames:>13.3f}")
    print(f"frames/s per core (cpu time): {fps:.2f}   target >= {TARGET_FPS_PER_CORE}: "
          f"ratio {fps / TARGET_FPS_PER_CORE:.2f}  wall frames/s: {n_frames / total_wall:.2f}")

    # baseline in the same run: trimesh's Embree wrapper vs the direct embreex call, camera rays
    scene = build_scene(np.random.default_rng([0, 0]))
    origin, dirs = camera.camera_rays()
    origins = np.broadcast_to(origin, dirs.shape)
    mesh = trimesh.Trimesh(scene.vertices, scene.faces, process=False)
    intersector = RayMeshIntersector(mesh, scale_to_box=False)
    c0 = time.process_time()
    tri_trimesh = intersector.intersects_first(origins, dirs)
    c1 = time.process_time()
    tri_direct, _ = scene.cast(origin, dirs)
    c2 = time.process_time()
    agree = np.mean(tri_trimesh == tri_direct)
    print(f"camera rays ({len(dirs)}): trimesh intersects_first {c1 - c0:.3f} s cpu (incl. BVH build), "
          f"direct embreex {c2 - c1:.3f} s cpu (BVH built before), speed-up {(c1 - c0) / max(c2 - c1, 1e-9):.1f}x, "
          f"same triangle for {100 * agree:.2f} % of rays")


def difficulty(n_frames: int) -> None:
    counts = difficulty_counts(generate_frame(0, k).frame.labels for k in range(n_frames))
    print(f"Car difficulty counts over {n_frames} frames (seed 0), cumulative as KITTI's evaluator: {counts}")
    print(f"Cars per frame {counts['labelled'] / n_frames:.2f}; shares of Hard: "
          + ", ".join(f"{d} {counts[d] / max(counts['hard'], 1):.2f} (KITTI-like range {lo}-{hi})"
                      for d, (lo, hi) in KITTI_LIKE_SHARES.items()))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=8, help="frames to time (default: 8)")
    parser.add_argument("--difficulty", type=int, default=0, help="also count Car difficulties over N frames")
    args = parser.parse_args(argv)
    speed(args.frames)
    if args.difficulty:
        difficulty(args.difficulty)
    return 0


if __name__ == "__main__":
    sys.exit(main())
