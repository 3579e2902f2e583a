"""The shipped hosts and repairs predict exactly what they predicted when their digests were taken.

Each digest is the SHA-256 of the head outputs (heatmap and regression maps, float32 bytes) on the real
fixture frames the host reads (two KITTI frames, or the nuScenes keyframe for the nuScenes host), clean
and under Fog severity 3 (seed 0), computed once from the code that trained
the checkpoints (the world-v4 ``pointfusion`` and ``pointfusion-lidar`` with the code of their training run,
before the layout of ``bfr.training`` moved; the world-v4 ``bevfusion``, the nuScenes-world ``mome`` and the
repairs with the code that trained them). A change of the library that alters one bit of a shipped model's prediction fails
here; a checkpoint's host fingerprint is pinned as well.
"""
from __future__ import annotations

import hashlib
from pathlib import Path

import pytest
import torch

import bfr
from bfr.corrupt import registry
from bfr.host.freeze import fingerprint
from bfr.models import load_host
from _world import real_frames

ASSETS = Path(bfr.__file__).resolve().parent / "assets"

#: host folder -> (fingerprint prefix, digest of the host's outputs).
HOSTS = {
    "hosts/pointfusion": ("80a97e7f0718cee5",
                          "a2016452ba94cbd72dff5c45da75a3d53504c8fe76b0d6cfaeefa3b6beb1bf2f"),
    "hosts/pointfusion-lidar": ("2730bdc723ccd4fa",
                                "c94d810503e8abe39d195fbfb515719af53f18b1d722d87b29cf3c409039ca15"),
    "hosts/pointfusion-v3": ("6ea5013f87ccbe28",
                             "4ac757c0430e99e24e8c16dcc86b203421de49c4ae310cdfc7a7468e8e5555f4"),
    "hosts/bevfusion": ("6b8d0f400a805c80",
                        "a4b6e8de8ba83604a2758647d3acc153f343613d83928cc8e42544b09120f219"),
    "hosts/bevfusion-v3": ("47a6ea609d7d7d94",
                           "614930776c24552feb6ccb3a356c2e6e23b3062cdf617da96f587ddf2b1360d8"),
    "hosts/mome": ("56ba1b7d1b2b5e1f",
                   "60e80aa5b57e3e5af2e28f1af273f2714e800e7abdcfd98b8a584586cc162ba1"),
}
#: repair folder -> (host folder, digest of the repaired host's outputs).
REPAIRS = {
    "repairs/pointfusion-c":
        ("hosts/pointfusion", "63918d182653123f61f40787083e46791e2bc9c8518a7cdd230821c209e43c24"),
    "repairs/pointfusion-l":
        ("hosts/pointfusion", "e714c0eed05411380ab70a3ec9f0e8f808351a4cd61813a11617ca36fe799da0"),
    "repairs/pointfusion-cl":
        ("hosts/pointfusion", "ef96dc46f141f95e54c87bdca769dfc9b1599e9b22e5e36732d77f3796327e21"),
    "repairs/bevfusion-c":
        ("hosts/bevfusion", "839238e2edc6a1b0f07cf197732d3a08d29ff9544969239cbfc481c673fca25e"),
    "repairs/pointfusion-v3-c":
        ("hosts/pointfusion-v3", "8244ee90cd0f44456d887930b68a5970498edcb2c6cddb4209deb19ab08c356c"),
    "repairs/pointfusion-v3-l":
        ("hosts/pointfusion-v3", "8cd0eab35536067d47bbb0f3d4c744dd2ac777d3691f9412cff890feb42e8252"),
    "repairs/pointfusion-v3-cl":
        ("hosts/pointfusion-v3", "9067f9d767beb56a27613c02ae493833e218b54c2b8711c3738ba753c1c1ef6a"),
    "repairs/bevfusion-v3-c":
        ("hosts/bevfusion-v3", "f86a8033bcce48f6c4c8a597a68a4e1b3fbe20d9f07f0d71f53e9d1f57bae1b8"),
    "repairs/mome-cl":
        ("hosts/mome", "245a5ecc880847f08c6a51cee9791c4f7b1985976d2c888a8152c3ba67d61937"),
}


def pinned_frames(host) -> list:
    """The frames of a host's digest: its real fixture frames, clean and under Fog severity 3 (seed 0)."""
    clean = real_frames(host)
    return clean + [registry.apply(f, "fog", 3, seed=0) for f in clean]


def output_digest(model, frames) -> str:
    """SHA-256 over the sorted head outputs of ``model`` on each frame, one frame per batch."""
    h = hashlib.sha256()
    with torch.no_grad():
        for frame in frames:
            out = model(model.preprocess([frame]))
            for key in sorted(out):
                h.update(key.encode())
                h.update(out[key].contiguous().numpy().tobytes())
    return h.hexdigest()


def test_every_shipped_checkpoint_is_pinned():
    shipped = {f"{p.parent.name}/{p.name}" for p in ASSETS.glob("*/*") if p.is_dir() and any(p.iterdir())}
    assert shipped == set(HOSTS) | set(REPAIRS)


@pytest.mark.parametrize("name", sorted(HOSTS))
def test_shipped_host_fingerprint_and_predictions(name):
    host = load_host(ASSETS / name)
    want_fp, want = HOSTS[name]
    assert fingerprint(host).startswith(want_fp)
    assert output_digest(host, pinned_frames(host)) == want


@pytest.mark.parametrize("name", sorted(REPAIRS))
def test_shipped_repair_predictions(name):
    host_name, want = REPAIRS[name]
    host = load_host(ASSETS / host_name)
    repaired = bfr.load_repair(host, ASSETS / name)
    assert output_digest(repaired.eval(), pinned_frames(host)) == want
