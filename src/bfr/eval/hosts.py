"""A detector scored on frames: its KITTI metrics or its nuScenes mAP / NDS, with the camera or the
LiDAR blacked out (the modality ablations)."""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np
from tqdm import tqdm

from bfr.data.frame import Frame
from bfr.data.kitti import frame_annos


def zero_camera(frame: Frame) -> Frame:
    """The frame with every camera image black (the camera-ablation input)."""
    return frame.replace(images={k: np.zeros_like(v) for k, v in frame.images.items()})


def zero_lidar(frame: Frame) -> Frame:
    """The frame with an empty point cloud, (0, C) (the LiDAR-ablation input, as the ``lidar_drop`` failure)."""
    return frame.replace(points=frame.points[:0])


def predict_frames(host: Any, frames: Sequence[Frame], batch_size: int = 8, progress: bool = True,
                   camera_off: bool = False, lidar_off: bool = False) -> list[Any]:
    """``host.predict`` on ``frames`` in batches (one detection record per frame), with black camera
    images when ``camera_off`` and an empty point cloud when ``lidar_off``."""
    host.eval()
    out: list[Any] = []
    for i in tqdm(range(0, len(frames), batch_size), desc="eval", disable=not progress, leave=False):
        chunk = [frames[j] for j in range(i, min(i + batch_size, len(frames)))]
        if camera_off:
            chunk = [zero_camera(f) for f in chunk]
        if lidar_off:
            chunk = [zero_lidar(f) for f in chunk]
        out += host.predict(host.preprocess(chunk))
    return out


def evaluate_host(host: Any, frames: Sequence[Frame], batch_size: int = 8,
                  classes: tuple[str, ...] = ("Car",), progress: bool = True,
                  camera_off: bool = False, lidar_off: bool = False) -> dict[str, float]:
    """Metrics of a host (``preprocess`` + ``predict``, e.g. a ``bfr.models`` host or a ``RepairedHost``)
    on ``frames`` (see :func:`predict_frames` for the ablations): the KITTI metrics
    (``bfr.eval.kitti.evaluate`` over ``classes``) for a KITTI host; for a nuScenes host (``DETECTIONS ==
    "nuscenes"``) the devkit's ``mean_ap``, ``nd_score`` and per-class ``<class>_AP`` over the detection
    classes with ground truth in ``frames`` (``bfr.eval.nuscenes.evaluate_frames``; ``classes`` unused)."""
    detections = predict_frames(host, frames, batch_size, progress, camera_off, lidar_off)
    if getattr(host, "DETECTIONS", "kitti") == "nuscenes":
        from bfr.eval.nuscenes import evaluate_frames

        metrics = evaluate_frames(frames, detections)
        return {"mean_ap": float(metrics["mean_ap"]), "nd_score": float(metrics["nd_score"]),
                **{f"{name}_AP": float(ap) for name, ap in metrics["mean_dist_aps"].items()}}
    from bfr.eval.kitti import evaluate

    return evaluate([frame_annos(f) for f in frames], detections, classes=classes)
