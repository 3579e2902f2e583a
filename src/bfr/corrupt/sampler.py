"""Training-time corruption sampler (paper §4.1).

Per frame and epoch, independently per modality:

* camera: with probability ``camera_p`` (0.8) one family of the 12-family image mix
  (:data:`TRAINING_IMAGE_MIX`) at a severity drawn from ``severities`` (1-3); with probability
  ``compose_p`` (0.3) a second, different family is composed after it;
* LiDAR: with probability ``lidar_p`` (0.5) one LiDAR corruption of the registry (by default every
  ``kitti-c`` entry whose modality is ``"lidar"``) at a severity drawn from ``severities``.

The draw is a pure function of (seed, frame id, epoch): the same triple gives the same choices
and byte-identical corrupted frames in any process and any order. The returned
:class:`CorruptionRecord` says what was applied; it is meant for logging and for the clean masks
m_C / m_L of the losses (``camera_clean``, ``lidar_clean``), never as a model input.

The 12 families (the paper does not list them; this is the project's choice): the KITTI-C camera
noises gaussian_c, uniform_c, impulse_c and the imagecorruptions families shot_noise,
defocus_blur, glass_blur, linear_motion_blur, zoom_blur, brightness, contrast, pixelate and
jpeg_compression. Left out: frost (needs the package's frost photographs), elastic_transform (it
moves pixels off the projected LiDAR geometry and the boxes) and the weather families, whose
KITTI-C entries corrupt both modalities (pass ``camera_names`` to change the mix).
"""
from __future__ import annotations

import dataclasses
import logging
from typing import Any, Sequence

import numpy as np

from bfr.corrupt.registry import apply, info, names, rng_for
from bfr.data import Frame

log = logging.getLogger(__name__)

#: Registry names of the 12-family training image mix (suite ``image-mix``), see the module doc.
TRAINING_IMAGE_MIX = (
    "gaussian_c", "uniform_c", "impulse_c", "shot_noise", "defocus_blur", "glass_blur",
    "linear_motion_blur", "zoom_blur", "brightness", "contrast", "pixelate", "jpeg_compression",
)


@dataclasses.dataclass(frozen=True)
class Applied:
    """One corruption the sampler applied: registry name, severity and the seed given to ``apply``."""

    name: str
    severity: int
    seed: int


@dataclasses.dataclass(frozen=True)
class CorruptionRecord:
    """What the sampler did to one frame (for logging and the clean masks, not for the model)."""

    frame_id: str
    epoch: int
    camera: tuple[Applied, ...]
    lidar: tuple[Applied, ...]

    @property
    def camera_clean(self) -> bool:
        """True when the camera images were left clean (m_C = 1)."""
        return not self.camera

    @property
    def lidar_clean(self) -> bool:
        """True when the point cloud was left clean (m_L = 1)."""
        return not self.lidar

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary."""
        return {
            "frame_id": self.frame_id, "epoch": self.epoch,
            "camera": [dataclasses.asdict(a) for a in self.camera],
            "lidar": [dataclasses.asdict(a) for a in self.lidar],
            "camera_clean": self.camera_clean, "lidar_clean": self.lidar_clean,
        }


def _check_names(kind: str, entries: Sequence[str], modality: str, severities: Sequence[int]) -> tuple[str, ...]:
    for name in entries:
        entry = info(name)
        if entry.modality != modality:
            raise ValueError(f"{kind} corruption {name!r} has modality {entry.modality!r}, not "
                             f"{modality!r}: the sampler draws each modality independently")
        missing = sorted(set(severities) - set(entry.severities))
        if missing:
            raise ValueError(f"{kind} corruption {name!r} has no severity {missing}")
    return tuple(entries)


def suite_lidar_names(suite: str) -> list[str]:
    """The LiDAR-modality entries of a benchmark suite (``kitti-c``, ``nuscenes-c``), in registry order."""
    return [n for n in names(suite) if info(n).modality == "lidar"]


class CorruptionSampler:
    """Draw and apply training corruptions, deterministically from (seed, frame id, epoch).

    Args:
        seed: the run's corruption seed.
        camera_p: probability of corrupting the camera (paper: 0.8 on KITTI, 0.3 on nuScenes).
        compose_p: probability that a corrupted camera gets a second family composed (0.3).
        lidar_p: probability of corrupting the LiDAR (paper: 0.5 on KITTI, 0.3 on nuScenes).
        severities: severities drawn uniformly, for both modalities (1-3).
        camera_names: camera-modality registry names (default :data:`TRAINING_IMAGE_MIX`).
        lidar_names: LiDAR-modality registry names (default: the ``kitti-c`` LiDAR entries).
    """

    def __init__(self, seed: int = 0, *, camera_p: float = 0.8, compose_p: float = 0.3,
                 lidar_p: float = 0.5, severities: Sequence[int] = (1, 2, 3),
                 camera_names: Sequence[str] | None = None, lidar_names: Sequence[str] | None = None):
        for label, p in (("camera_p", camera_p), ("compose_p", compose_p), ("lidar_p", lidar_p)):
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"{label} must be a probability in [0, 1], got {p}")
        if not severities:
            raise ValueError("severities must not be empty")
        self.seed = int(seed)
        self.camera_p, self.compose_p, self.lidar_p = float(camera_p), float(compose_p), float(lidar_p)
        self.severities = tuple(int(s) for s in severities)
        if lidar_names is None:
            lidar_names = suite_lidar_names("kitti-c")
        self.camera_names = _check_names("camera", TRAINING_IMAGE_MIX if camera_names is None else camera_names,
                                         "camera", self.severities)
        self.lidar_names = _check_names("lidar", lidar_names, "lidar", self.severities)
        if self.camera_p > 0 and not self.camera_names:
            raise ValueError("camera_p > 0 but no camera corruption to draw from")
        if self.lidar_p > 0 and not self.lidar_names:
            raise ValueError("lidar_p > 0 but no LiDAR corruption to draw from")
        if self.compose_p > 0 and len(self.camera_names) < 2:
            raise ValueError("compose_p > 0 needs at least two camera corruptions")

    @classmethod
    def paper(cls, dataset: str, seed: int = 0) -> "CorruptionSampler":
        """The paper's recipe (§4.1): ``"kitti"`` camera 0.8 (two composed with 0.3), LiDAR 0.5 over the
        ``kitti-c`` LiDAR entries; ``"nuscenes"`` camera and LiDAR 0.3 each (the inherited recipe
        otherwise) over the ``nuscenes-c`` LiDAR entries; severities 1-3 for both."""
        suites = {"kitti": ("kitti-c", 0.8, 0.5), "nuscenes": ("nuscenes-c", 0.3, 0.3)}
        if dataset not in suites:
            raise ValueError(f"no paper recipe for dataset {dataset!r}; known: {', '.join(suites)}")
        suite, camera_p, lidar_p = suites[dataset]
        return cls(seed, camera_p=camera_p, compose_p=0.3, lidar_p=lidar_p, lidar_names=suite_lidar_names(suite))

    def _pick(self, rng: np.random.Generator, pool: tuple[str, ...], k: int) -> tuple[Applied, ...]:
        chosen = rng.choice(len(pool), size=k, replace=False)
        return tuple(
            Applied(pool[i], int(rng.choice(self.severities)), int(rng.integers(2 ** 62))) for i in chosen
        )

    def draw(self, frame_id: str, epoch: int) -> CorruptionRecord:
        """The corruptions for (frame id, epoch), without applying them."""
        cam_rng = rng_for(self.seed, str(frame_id), "training-sampler", int(epoch), "camera")
        lidar_rng = rng_for(self.seed, str(frame_id), "training-sampler", int(epoch), "lidar")
        camera: tuple[Applied, ...] = ()
        if cam_rng.random() < self.camera_p:
            k = 2 if cam_rng.random() < self.compose_p else 1
            camera = self._pick(cam_rng, self.camera_names, k)
        lidar: tuple[Applied, ...] = ()
        if lidar_rng.random() < self.lidar_p:
            lidar = self._pick(lidar_rng, self.lidar_names, 1)
        return CorruptionRecord(str(frame_id), int(epoch), camera, lidar)

    def __call__(self, frame: Frame, epoch: int) -> tuple[Frame, CorruptionRecord]:
        """Corrupt ``frame`` for ``epoch``; returns the new frame and what was applied."""
        record = self.draw(frame.frame_id, epoch)
        out = frame
        for a in record.camera + record.lidar:
            out = apply(out, a.name, a.severity, seed=a.seed)
        log.debug("frame %s epoch %d: camera %s, lidar %s", frame.frame_id, epoch,
                  [(a.name, a.severity) for a in record.camera] or "clean",
                  [(a.name, a.severity) for a in record.lidar] or "clean")
        return out, record


class EpochCorruption:
    """The sampler as a per-sample transform of :class:`bfr.data.dataset.FrameDataset`:
    ``(frame, rng) -> (frame, CorruptionRecord)`` for the epoch last given to :meth:`set_epoch`
    (the dataset forwards its own). The draw stays keyed by (seed, frame id, epoch); ``rng`` is unused.
    """

    def __init__(self, sampler: CorruptionSampler) -> None:
        self.sampler, self.epoch = sampler, 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __call__(self, frame: Frame, rng: np.random.Generator) -> tuple[Frame, CorruptionRecord]:
        return self.sampler(frame, self.epoch)
