"""A test double of the nuScenes host contract (``host.predict(host.preprocess(frames))`` -> per frame
``boxes``, ``scores``, ``names``, ``velocity``) for grids on a tiny generated nuScenes world.

``GroundTruthHost`` returns each frame's detection-class ground truth, moved by a deterministic jitter
(a function of the frame id), keeps only the boxes that still hold a LiDAR point (so LiDAR corruptions
remove detections) and scores them from their point count plus a term of a camera feature (so camera
corruptions move the scores). Its ``img_neck`` (a 1x1 conv on the six views, returning a tuple of one
level) is a BFR-C boundary, so ``bfr.attach`` installs a camera repair on it.
"""
from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import torch
from torch import nn

from bfr.data.boxes import Boxes3D, points_in_boxes
from bfr.data.nuscenes import DETECTION_CLASSES



class Neck(nn.Module):
    """(V, 3, H, W) images -> a tuple of one (V, 4, H, W) level."""

    def __init__(self) -> None:
        super().__init__()
        self.conv = nn.Conv2d(3, 4, 1)
        with torch.no_grad():
            self.conv.weight.copy_(torch.linspace(-1, 1, 12).reshape(4, 3, 1, 1))
            self.conv.bias.zero_()

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor]:
        return (self.conv(images),)


class GroundTruthHost(nn.Module):
    """The frames' ground truth as detections (module docstring)."""

    DETECTIONS = "nuscenes"

    def __init__(self, jitter: float = 0.8) -> None:
        super().__init__()
        self.img_neck = Neck()
        self.jitter = jitter

    def preprocess(self, frames: list) -> dict:
        """``{"frames", "images": (B, 6, 3, H, W) in [0, 1]}``."""
        images = torch.stack([torch.stack([torch.from_numpy(np.ascontiguousarray(f.images[c])).permute(2, 0, 1)
                                           for c in sorted(f.images)]) for f in frames]).float() / 255.0
        return {"frames": frames, "images": images}

    def predict(self, batch: dict) -> list[dict]:
        images = batch["images"]
        b, v = images.shape[:2]
        feature = self.img_neck(images.flatten(0, 1))[0].reshape(b, v, -1).mean(dim=(1, 2))  # (B,)
        out = []
        for frame, feat in zip(batch["frames"], feature.tolist()):
            names = np.asarray(frame.labels["name"])
            keep = np.flatnonzero(np.isin(names, DETECTION_CLASSES))
            box = np.asarray(frame.boxes.tensor, dtype=np.float64).reshape(-1, 7)[keep]
            counts = points_in_boxes(frame.points[:, :3], Boxes3D(box)).sum(0) if len(frame.points) else \
                np.zeros(len(box), np.int64)
            seen = counts > 0
            rng = np.random.default_rng(int(hashlib.sha256(frame.frame_id.encode()).hexdigest()[:8], 16))
            box = box + np.column_stack([rng.uniform(-self.jitter, self.jitter, (len(box), 2)),
                                         np.zeros((len(box), 5))])
            scores = 0.3 + 0.5 * counts / (counts + 5.0) + 0.1 * np.tanh(feat) + rng.uniform(0, 0.05, len(box))
            velocity = np.nan_to_num(np.asarray(frame.labels["velocity"], dtype=np.float64).reshape(-1, 2)[keep])
            out.append({"boxes": Boxes3D(box[seen]), "scores": scores[seen], "names": names[keep][seen],
                        "velocity": velocity[seen]})
        return out


def tiny_world(root: Path, n_val: int = 2, samples_per_scene: int = 2) -> Path:
    """A nuScenes world of ``n_val`` val scenes at 0.05 image scale (80 x 45 views) under ``root``."""
    from bfr.sim.nuscenes import write_nuscenes_dataset

    write_nuscenes_dataset(root, 0, n_val, seed=0, progress=False, samples_per_scene=samples_per_scene,
                           image_scale=0.05)
    return root
