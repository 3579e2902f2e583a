"""Which reader a dataset root needs: the KITTI layout (``training/``, ``ImageSets/``) or the nuScenes
table layout (``<version>/*.json``, ``samples/``)."""
from __future__ import annotations

import os
from pathlib import Path

from bfr.data.frame import FrameSource


def nuscenes_version(root: str | os.PathLike) -> str | None:
    """The nuScenes release folder under ``root`` (a ``v1.0-*`` folder holding ``sample.json``), or
    None for a root without one; a root with several is an error naming them."""
    root = Path(root)
    versions = sorted(p.name for p in root.glob("v1.0-*") if (p / "sample.json").is_file()) if root.is_dir() else []
    if len(versions) > 1:
        raise ValueError(f"{root}: several nuScenes releases {versions}; point at a root with one")
    return versions[0] if versions else None


def open_split(root: str | os.PathLike, split: str) -> FrameSource:
    """The frames of ``split`` under ``root``: ``NuScenesDataset`` (the split's scenes) when the root
    holds a nuScenes release, else ``KittiDataset`` (``ImageSets/<split>.txt``)."""
    version = nuscenes_version(root)
    if version is not None:
        from bfr.data.nuscenes import NuScenesDataset

        return NuScenesDataset(root, version, split=split)
    from bfr.data.kitti import KittiDataset

    return KittiDataset(root, split=split)
