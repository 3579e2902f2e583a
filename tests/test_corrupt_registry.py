"""Registry-wide contracts: suite membership, and for every entry at every severity: pure, deterministic,
modality respected, really changes what its modality says, copes with empty clouds and no boxes."""
from __future__ import annotations

import dataclasses
import hashlib

import numpy as np
import pytest

from bfr.corrupt import apply, info, names
from bfr.corrupt.registry import MODALITIES
from bfr.data import Frame
from bfr.data.boxes import Boxes3D
from bfr.data.kitti import KittiDataset, read_calib

KITTI_C = {
    "snow", "rain", "fog", "strong_sunlight", "density", "cutout", "crosstalk", "gaussian_l", "uniform_l",
    "impulse_l", "gaussian_c", "uniform_c", "impulse_c", "moving_object", "motion_blur", "local_density",
    "local_cutout", "local_gaussian", "local_uniform", "local_impulse",
}
ALL = names()


def _digest(obj) -> str:
    """sha256 over every array reachable from ``obj`` (frames, calibs, boxes, dicts)."""
    h = hashlib.sha256()

    def walk(o):
        if isinstance(o, np.ndarray):
            h.update(str((o.dtype, o.shape)).encode())
            h.update(np.ascontiguousarray(o).tobytes())
        elif isinstance(o, Boxes3D):
            walk(o.tensor)
        elif isinstance(o, dict):
            for k in sorted(o, key=str):
                h.update(str(k).encode())
                walk(o[k])
        elif isinstance(o, (list, tuple)):
            for v in o:
                walk(v)
        elif dataclasses.is_dataclass(o):
            for f in dataclasses.fields(o):
                h.update(f.name.encode())
                walk(getattr(o, f.name))
        else:
            h.update(repr(o).encode())

    walk(obj)
    return h.hexdigest()


@pytest.fixture(scope="module")
def synthetic(kitti_fixture_root) -> Frame:
    """A KITTI-like frame: the 000008 calibration with P2 scaled to a 125 x 414 image, a random
    cloud in front of the car, three boxes holding 300 points each, and a previous sample."""
    calib = read_calib(kitti_fixture_root / "training" / "calib" / "000008.txt")
    p2 = calib.P2.copy()
    p2[:2] /= 3.0
    calib = calib.replace(P2=p2)
    g = np.random.default_rng(0)
    boxes = np.array([[10.0, 0.0, -0.8, 4.0, 1.8, 1.6, 0.1], [20.0, -4.0, -0.7, 4.2, 1.7, 1.5, -0.3],
                      [15.0, 5.0, -0.9, 0.8, 0.6, 1.7, 1.2]], np.float32)
    parts = [np.column_stack([g.uniform(2, 60, 6000), g.uniform(-25, 25, 6000), g.uniform(-2, 1.5, 6000)])]
    for b in boxes:
        local = g.uniform(-0.45, 0.45, (300, 3)) * b[3:6]
        c, s = np.cos(b[6]), np.sin(b[6])
        parts.append(local @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]]) + b[:3])
    xyz = np.concatenate(parts)
    pts = np.column_stack([xyz, g.uniform(0, 1, len(xyz))]).astype(np.float32)
    image = g.integers(0, 256, (125, 414, 3), dtype=np.uint8)
    meta = {"dataset": "kitti", "forward_axis": "x", "image_shape": (125, 414)}
    # the previous sample of the sequence (MultiCorrupt temporal misalignment reads it)
    prev = Frame("000041", pts[::-1] + np.float32(0.5), {"image_2": image[::-1].copy()}, calib=calib,
                 boxes=Boxes3D(boxes), meta=dict(meta, prev_frame=None))
    return Frame("000042", pts, {"image_2": image}, calib=calib, boxes=Boxes3D(boxes),
                 meta=dict(meta, prev_frame=prev))


@pytest.fixture(scope="module")
def real(kitti_fixture_root) -> Frame:
    return KittiDataset(kitti_fixture_root, split="val")["000008"]


# ----- suites and declarations ----------------------------------------------------------------------


def test_kittic_is_exactly_the_papers_twenty_rows():
    assert len(names("kitti-c")) == 20 and set(names("kitti-c")) == KITTI_C


def test_other_suites():
    assert set(names("kitti-c-extra")) == {"shear", "scale", "rotation", "spatial_misalignment"}
    assert {"fov_lost", "motion_compensation"} <= set(names("nuscenes-c"))
    assert {"beam_reduction", "lidar_drop", "limited_fov", "object_failure", "camera_view_drop",
            "occlusion"} <= set(names("nuscenes-r"))
    mc = names("multicorrupt")
    assert len(mc) == 10 and all(sorted(info(n).severities) == [1, 2, 3] for n in mc)
    with pytest.raises(KeyError, match="unknown suite"):
        names("no-such-suite")


@pytest.mark.parametrize("name", ALL)
def test_entry_declares_itself(name):
    entry = info(name)
    assert entry.modality in MODALITIES and entry.reference.strip() and entry.doc.strip()
    assert sorted(entry.severities) == list(range(1, len(entry.severities) + 1))
    with pytest.raises(ValueError, match="severities"):
        apply(Frame("x", np.zeros((0, 4), np.float32)), name, 99)


# ----- every entry, every severity ------------------------------------------------------------------


def _check_modality(name: str, frame: Frame, out: Frame) -> None:
    modality = info(name).modality
    same_points = np.array_equal(out.points, frame.points) and out.points.dtype == frame.points.dtype
    same_images = set(out.images) == set(frame.images) and all(
        np.array_equal(out.images[c], frame.images[c]) for c in frame.images)
    if modality == "camera":
        assert same_points, f"{name}: a camera corruption changed the points"
        assert _digest(out.calib) == _digest(frame.calib) and _digest(out.boxes) == _digest(frame.boxes)
    if modality in ("lidar", "calibration"):
        assert same_images, f"{name}: a {modality} corruption changed the images"
    if modality == "calibration":
        assert same_points, f"{name}: a calibration corruption changed the points"
    for img in out.images.values():
        assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3
    assert out.points.dtype == np.float32 and out.points.shape[1] == frame.points.shape[1]


def _changed(name: str, frame: Frame, out: Frame) -> bool:
    """Does ``out`` differ from ``frame`` in what the entry's modality corrupts?"""
    modality = info(name).modality
    points = out.points.shape != frame.points.shape or not np.array_equal(out.points, frame.points)
    images = any(not np.array_equal(out.images[c], frame.images[c]) for c in frame.images)
    if modality == "camera":
        return images
    if modality == "lidar":
        return points
    if modality == "calibration":
        return _digest(out.calib) != _digest(frame.calib)
    return points and images


@pytest.mark.parametrize("name", ALL)
def test_every_severity_pure_deterministic_modal(name, synthetic):
    before = _digest(synthetic)
    for s in sorted(info(name).severities):
        a = apply(synthetic, name, s, seed=3)
        b = apply(synthetic, name, s, seed=3)
        assert _digest(a) == _digest(b), f"{name} s{s}: same seed, different output"
        assert _digest(synthetic) == before, f"{name} s{s}: the input frame was modified"
        _check_modality(name, synthetic, a)
    top = max(info(name).severities)
    # some entries act on a random subset of frames (object failure: half of them): try a few seeds
    assert any(_changed(name, synthetic, apply(synthetic, name, top, seed=k)) for k in range(6)), \
        f"{name}: severity {top} leaves the {info(name).modality} data unchanged"


@pytest.mark.parametrize("name", ALL)
def test_empty_cloud_and_no_boxes(name, synthetic):
    empty = synthetic.replace(points=np.zeros((0, 4), np.float32), boxes=Boxes3D(np.zeros((0, 7))))
    no_boxes = synthetic.replace(boxes=None)
    top = max(info(name).severities)
    for frame in (empty, no_boxes):
        out = apply(frame, name, top, seed=1)
        assert isinstance(out, Frame) and out.points.ndim == 2 and out.points.shape[1] == 4
        _check_modality(name, frame, out)


def test_seed_and_frame_order(synthetic):
    other = synthetic.replace(frame_id="000043")
    name = "gaussian_c"
    first = [_digest(apply(f, name, 2, seed=9)) for f in (synthetic, other)]
    second = [_digest(apply(f, name, 2, seed=9)) for f in (other, synthetic)][::-1]
    assert first == second and first[0] != first[1]
    assert _digest(apply(synthetic, name, 2, seed=10)) != first[0]


@pytest.mark.parametrize("name", sorted(KITTI_C))
def test_kittic_on_the_real_frame(name, real):
    before = _digest(real)
    out = apply(real, name, 3, seed=0)
    assert _digest(real) == before
    _check_modality(name, real, out)
    assert _changed(name, real, out), f"{name}: no change on the real frame 000008"


def _corrupt_import_graph() -> dict[str, set[str]]:
    """``bfr.corrupt`` module -> the ``bfr.corrupt`` modules it imports (``from`` imports, any depth), read
    from the sources of the package and of ``bfr.corrupt.entries``."""
    import ast
    from pathlib import Path

    import bfr.corrupt as package

    folder = Path(package.__file__).parent
    graph = {}
    for path in [*folder.glob("*.py"), *folder.glob("entries/*.py")]:
        name = ".".join(["bfr", *path.relative_to(folder.parent).with_suffix("").parts]).removesuffix(".__init__")
        deps = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("bfr.corrupt"):
                deps |= {node.module} if node.module not in ("bfr.corrupt", "bfr.corrupt.entries") else \
                    {f"{node.module}.{a.name}" for a in node.names}
        graph[name] = deps
    return graph


def test_corrupt_modules_import_without_a_circle():
    """The registry imports no corruption module, and the modules' imports form no cycle."""
    graph = _corrupt_import_graph()
    assert "bfr.corrupt.entries.lidar" in graph and "bfr.corrupt.lidar" in graph
    assert not {d for d in graph["bfr.corrupt.registry"] if d in graph}
    done, active = set(), []

    def visit(m):
        assert m not in active, f"import cycle: {' -> '.join(active + [m])}"
        if m in done or m == "bfr.corrupt":
            return
        active.append(m)
        for d in graph.get(m, ()):
            visit(d)
        active.pop()
        done.add(m)

    for module in graph:
        visit(module)


def test_primitives_register_nothing():
    """Registration lives in ``bfr.corrupt.entries`` only: no primitive module imports the registry or an
    entry module, and every registered function is defined in an entry module."""
    graph = _corrupt_import_graph()
    primitives = [m for m in graph if not m.startswith("bfr.corrupt.entries") and m.rsplit(".", 1)[-1]
                  not in ("__init__", "corrupt", "registry", "sampler", "cli")]
    assert {"bfr.corrupt.camera", "bfr.corrupt.weather", "bfr.corrupt.multicorrupt"} <= set(primitives)
    offending = {m: sorted(d for d in graph[m] if d == "bfr.corrupt.registry" or d.startswith("bfr.corrupt.entries"))
                 for m in primitives}
    assert not any(offending.values()), offending
    assert {info(n).fn.__module__.rsplit(".", 1)[0] for n in names()} == {"bfr.corrupt.entries"}
