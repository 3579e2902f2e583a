"""A detector scored on frames: its KITTI metrics or its nuScenes mAP / NDS, clean or with one input
ablation (``ABLATIONS``): the camera or the LiDAR blacked out, and two probes of what a host reads, one
constant intensity for every return and every image replaced by its mean colour."""
from __future__ import annotations

from typing import Any, Callable, Sequence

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


def constant_intensity(frame: Frame) -> Frame:
    """Every return's intensity (column 3) set to the frame's mean intensity: what a host can still detect
    from geometry alone, at the intensity level it was trained on."""
    points = frame.points.copy()
    if len(points):
        points[:, 3] = points[:, 3].mean(dtype=np.float64)
    return frame.replace(points=points)


def mean_colour(frame: Frame) -> Frame:
    """Every camera image replaced by its own mean colour (one value per channel): the camera keeps its
    brightness and tint but no content."""
    def flat(image: np.ndarray) -> np.ndarray:
        mean = image.reshape(-1, image.shape[-1]).mean(axis=0, dtype=np.float64)
        return np.broadcast_to(np.rint(mean).astype(image.dtype), image.shape).copy()

    return frame.replace(images={k: flat(v) for k, v in frame.images.items()})


#: Input ablations of a host evaluation, by the name its result is recorded under.
ABLATIONS: dict[str, Callable[[Frame], Frame]] = {
    "camera_zeroed": zero_camera, "lidar_zeroed": zero_lidar,
    "intensity_constant": constant_intensity, "camera_mean_colour": mean_colour,
}


def host_ablations(host: Any, probes: bool = False) -> list[str]:
    """The ablations a host is evaluated under: the camera zeroed for a host with a camera, the LiDAR
    zeroed for a nuScenes host, and with ``probes`` the constant intensity and (with a camera) mean colour."""
    camera = bool(getattr(getattr(host, "config", None), "use_camera", True))
    out = ["camera_zeroed"] if camera else []
    if getattr(host, "DETECTIONS", "kitti") == "nuscenes":
        out.append("lidar_zeroed")
    if probes:
        out += ["intensity_constant"] + (["camera_mean_colour"] if camera else [])
    return out


def predict_frames(host: Any, frames: Sequence[Frame], batch_size: int = 8, progress: bool = True,
                   ablation: str | None = None) -> list[Any]:
    """``host.predict`` on ``frames`` in batches (one detection record per frame), each frame first passed
    through ``ABLATIONS[ablation]`` when one is named."""
    if ablation is not None and ablation not in ABLATIONS:
        raise ValueError(f"unknown ablation {ablation!r}; known: {', '.join(ABLATIONS)}")
    transform = ABLATIONS.get(ablation or "", lambda f: f)
    host.eval()
    out: list[Any] = []
    for i in tqdm(range(0, len(frames), batch_size), desc="eval", disable=not progress, leave=False):
        chunk = [transform(frames[j]) for j in range(i, min(i + batch_size, len(frames)))]
        out += host.predict(host.preprocess(chunk))
    return out


def evaluate_host(host: Any, frames: Sequence[Frame], batch_size: int = 8,
                  classes: tuple[str, ...] = ("Car",), progress: bool = True,
                  ablation: str | None = None) -> dict[str, float]:
    """Metrics of a host (``preprocess`` + ``predict``, e.g. a ``bfr.models`` host or a ``RepairedHost``)
    on ``frames``, clean or under one of ``ABLATIONS`` (see :func:`predict_frames`): the KITTI metrics
    (``bfr.eval.kitti.evaluate`` over ``classes``) for a KITTI host; for a nuScenes host (``DETECTIONS ==
    "nuscenes"``) the devkit's ``mean_ap``, ``nd_score`` and per-class ``<class>_AP`` over the detection
    classes with ground truth in ``frames`` (``bfr.eval.nuscenes.evaluate_frames``; ``classes`` unused)."""
    detections = predict_frames(host, frames, batch_size, progress, ablation)
    if getattr(host, "DETECTIONS", "kitti") == "nuscenes":
        from bfr.eval.nuscenes import evaluate_frames

        metrics = evaluate_frames(frames, detections)
        return {"mean_ap": float(metrics["mean_ap"]), "nd_score": float(metrics["nd_score"]),
                **{f"{name}_AP": float(ap) for name, ap in metrics["mean_dist_aps"].items()}}
    from bfr.eval.kitti import evaluate

    return evaluate([frame_annos(f) for f in frames], detections, classes=classes)
