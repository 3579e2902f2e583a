"""A detector scored on frames: its KITTI metrics, with the camera on or blacked out."""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np
from tqdm import tqdm

from bfr.data.frame import Frame
from bfr.data.kitti import frame_annos


def zero_camera(frame: Frame) -> Frame:
    """The frame with every camera image black (the camera-ablation input)."""
    return frame.replace(images={k: np.zeros_like(v) for k, v in frame.images.items()})


def evaluate_host(host: Any, frames: Sequence[Frame], batch_size: int = 8,
                  classes: tuple[str, ...] = ("Car",), progress: bool = True,
                  camera_off: bool = False) -> dict[str, float]:
    """KITTI metrics (``bfr.eval.kitti.evaluate``) of a host (``preprocess`` + ``predict``, e.g. a
    ``bfr.models`` host or a ``RepairedHost``) on ``frames``, with black camera images when ``camera_off``."""
    from bfr.eval.kitti import evaluate

    if getattr(host, "DETECTIONS", "kitti") != "kitti":
        raise ValueError(f"evaluate_host scores KITTI detections; this host predicts {host.DETECTIONS} ones")
    host.eval()
    dts, gts = [], []
    for i in tqdm(range(0, len(frames), batch_size), desc="eval", disable=not progress, leave=False):
        chunk = [frames[j] for j in range(i, min(i + batch_size, len(frames)))]
        inputs = [zero_camera(f) for f in chunk] if camera_off else chunk
        dts += host.predict(host.preprocess(inputs))
        gts += [frame_annos(f) for f in chunk]
    return evaluate(gts, dts, classes=classes)
