"""KITTI object benchmark files: labels / results, calib, velodyne, images; the dataset reader
(official layout and KITTI-C layouts) and the writer.

File formats: ``specs/evaluation.md`` §1 (KITTI object devkit readme; OpenPCDet
``kitti_object_eval_python/kitti_common.get_label_anno`` for the in-memory "annos" dict).

Layout read and written (the official one)::

    ROOT/ImageSets/{train,val,test,...}.txt        one frame id per line
    ROOT/training/{velodyne,image_2,calib,label_2}/<id>.{bin,png,txt,txt}
    ROOT/testing/{velodyne,image_2,calib}/<id>.*    (split "test")

KITTI-C (corrupted copies of the val frames) keeps calib and labels in ``ROOT/training`` and puts the
corrupted files of one corruption at one severity in their own folder (``find_kittic_dir``)::

    ROOT/kitti_c/<corruption>/<severity>/{velodyne,image_2[,calib]}/<id>.*   (this project's writer:
                                                                        ``kittic_frame_dir``)
    KITTIC_ROOT/<corruption>/<severity>/[training/]{velodyne,image_2}/<id>.*  (a separately unpacked
                                                                        release, ``kittic_root=``)

A part (velodyne, image_2, calib, label_2) whose folder exists in the corruption folder is read
from there and must hold every frame; a part without a folder there is shared with ``training``.
"""
from __future__ import annotations

import io
import logging
import os
import warnings
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np
from PIL import Image, UnidentifiedImageError

from bfr.data._io import SAFE_NAME, TEXT_ENCODING, atomic_write_bytes, atomic_write_text, check_name
from bfr.data.boxes import Boxes3D
from bfr.data.calib import KITTI_CALIB_KEYS, KittiCalib
from bfr.data.errors import DataFormatError
from bfr.data.frame import Frame, FrameSource

log = logging.getLogger(__name__)

#: Label / result columns after the class name (evaluation.md §1.1), for error messages.
LABEL_FIELDS = (
    "type", "truncated", "occluded", "alpha", "bbox_left", "bbox_top", "bbox_right", "bbox_bottom",
    "height", "width", "length", "x", "y", "z", "rotation_y", "score",
)
#: The object classes of the KITTI object benchmark (devkit readme); other names are warned about.
KITTI_CLASSES = ("Car", "Van", "Truck", "Pedestrian", "Person_sitting", "Cyclist", "Tram", "Misc", "DontCare")
#: Keys of the annos dict, in the order ``read_label`` returns them.
ANNO_KEYS = ("name", "truncated", "occluded", "alpha", "bbox", "dimensions", "location", "rotation_y", "score")
#: Values a DontCare row carries in the fields it does not annotate (KITTI devkit readme).
DONTCARE = {"truncated": -1.0, "occluded": -1, "alpha": -10.0, "dimensions": -1.0, "location": -1000.0,
            "rotation_y": -10.0}
#: Decimals of KITTI ground-truth label files and of OpenPCDet result files.
LABEL_DECIMALS, RESULT_DECIMALS = 2, 4
#: Sub-folder of a KITTI root that holds this project's KITTI-C folders.
KITTIC_DIRNAME = "kitti_c"
#: File name pattern of each frame part.
PARTS = {"velodyne": "{}.bin", "image_2": "{}.png", "calib": "{}.txt", "label_2": "{}.txt"}
#: The benchmark's difficulties and what a ground-truth object of each must meet (devkit readme; OpenPCDet
#: ``kitti_object_eval_python/eval.py``, ``clean_data``): a 2D box taller than ``MIN_HEIGHT`` pixels, at most
#: ``MAX_OCCLUSION`` occluded and ``MAX_TRUNCATION`` truncated.
DIFFICULTIES = ("easy", "moderate", "hard")
MIN_HEIGHT = (40, 25, 25)
MAX_OCCLUSION = (0, 1, 2)
MAX_TRUNCATION = (0.15, 0.3, 0.5)


# ----- labels and results -----------------------------------------------------------------------
def empty_annos() -> dict[str, np.ndarray]:
    """An annos dict with no objects (the shapes ``read_label`` gives an empty file)."""
    return {
        "name": np.zeros(0, dtype="<U16"), "truncated": np.zeros(0), "occluded": np.zeros(0, dtype=np.int64),
        "alpha": np.zeros(0), "bbox": np.zeros((0, 4)), "dimensions": np.zeros((0, 3)),
        "location": np.zeros((0, 3)), "rotation_y": np.zeros(0), "score": np.zeros(0),
    }


def _parse_number(token: str, path: Path, line: int, column: int) -> float:
    try:
        value = float(token)
    except ValueError:
        raise DataFormatError(
            path, f"column {column + 1} ({LABEL_FIELDS[column]}) is not a number: {token!r}", line
        ) from None
    if not np.isfinite(value):
        raise DataFormatError(path, f"column {column + 1} ({LABEL_FIELDS[column]}): non-finite value {token!r}", line)
    return value


def _check_object(tokens: list[str], values: list[float], path: Path, line: int) -> None:
    """An object row (not DontCare) needs non-negative dimensions; an unknown class is warned about."""
    name = tokens[0]
    if name == "DontCare":
        return
    for column in (8, 9, 10):  # height, width, length
        if values[column - 1] < 0:
            raise DataFormatError(path, f"column {column + 1} ({LABEL_FIELDS[column]}): negative dimensions "
                                  f"({tokens[column]!r}); only DontCare rows carry -1", line)
    if name not in KITTI_CLASSES:
        close = [c for c in KITTI_CLASSES if c.lower() == name.lower()]
        hint = f"did you mean {close[0]!r}?" if close else f"known: {', '.join(KITTI_CLASSES)}"
        message = f"{path}:{line}: class {name!r} is not a KITTI class ({hint}); it is kept as its own class"
        warnings.warn(message, stacklevel=3)


def read_label(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read a KITTI label (15 columns) or result (16 columns, with score) file.

    Returns the annos dict of ``kitti_common.get_label_anno``: ``name`` (N,) str, ``truncated`` (N,),
    ``occluded`` (N,) int, ``alpha`` (N,), ``bbox`` (N, 4) x1 y1 x2 y2, ``dimensions`` (N, 3) reordered to
    **l, h, w**, ``location`` (N, 3) bottom centre (rect), ``rotation_y`` (N,), ``score`` (N,) (zeros
    for 15-column files), all float64. Every line must have the first line's column count, every
    number must be finite and an object's dimensions non-negative; a class outside ``KITTI_CLASSES``
    is warned about (``car`` is not ``Car``).
    """
    path = Path(path)
    rows: list[list[str]] = []
    numbers: list[list[float]] = []
    width = None
    with open(path, encoding=TEXT_ENCODING) as fh:
        for lineno, text in enumerate(fh, start=1):
            tokens = text.split()
            if not tokens:
                continue
            if width is None:
                width = len(tokens)
                if width not in (15, 16):
                    raise DataFormatError(
                        path, f"expected 15 (label) or 16 (result) columns, got {width}", lineno
                    )
            elif len(tokens) != width:
                raise DataFormatError(
                    path, f"expected {width} columns like the first line, got {len(tokens)}", lineno
                )
            values = [_parse_number(tok, path, lineno, col) for col, tok in enumerate(tokens[1:], start=1)]
            if not float(values[1]).is_integer():
                raise DataFormatError(path, f"column 3 (occluded) is not an integer: {tokens[2]!r}", lineno)
            _check_object(tokens, values, path, lineno)
            rows.append(tokens)
            numbers.append(values)
    if not rows:
        return empty_annos()
    table = np.array(numbers, dtype=np.float64)  # (N, 14 or 15), column j = file column j + 1
    return {
        "name": np.array([r[0] for r in rows]),
        "truncated": table[:, 0],
        "occluded": table[:, 1].astype(np.int64),
        "alpha": table[:, 2],
        "bbox": table[:, 3:7],
        "dimensions": table[:, [9, 7, 8]],  # file h, w, l -> l, h, w
        "location": table[:, 10:13],
        "rotation_y": table[:, 13],
        "score": table[:, 14] if width == 16 else np.zeros(len(rows)),
    }


def _fmt(value: float, decimals: int, sentinel: bool) -> str:
    """A label number: ``decimals`` fixed decimals, or an integer for DontCare sentinel values."""
    if sentinel and float(value).is_integer():
        return str(int(value))
    return f"{value:.{decimals}f}"


def format_label(annos: Mapping[str, np.ndarray], *, result: bool = False, decimals: int | None = None) -> str:
    """The text of a label file (15 columns) or, with ``result=True``, of a result file (16 columns,
    the score last with 4 decimals). Numbers get ``decimals`` decimals: default 2 for labels (KITTI's
    ground truth) and 4 for results (OpenPCDet's result files). ``occluded`` is an integer and
    DontCare rows keep KITTI's integer sentinels (-1, -10, -1000). ``truncated`` / ``occluded``
    missing from ``annos`` are written as -1 (as detections carry them)."""
    if decimals is None:
        decimals = RESULT_DECIMALS if result else LABEL_DECIMALS
    names = np.asarray(annos["name"])
    n = len(names)
    truncated = [_fmt(v, decimals, name == "DontCare") for v, name in zip(annos["truncated"], names)] \
        if "truncated" in annos else ["-1"] * n
    occluded = np.asarray(annos.get("occluded", np.full(n, -1)))
    dims_hwl = np.asarray(annos["dimensions"], dtype=np.float64).reshape(-1, 3)[:, [1, 2, 0]]
    lines = []
    for i, name in enumerate(names):
        dc = name == "DontCare"
        fields = [str(name), truncated[i], str(int(occluded[i])),
                  _fmt(annos["alpha"][i], decimals, dc)]
        fields += [f"{v:.{decimals}f}" for v in np.asarray(annos["bbox"][i], dtype=np.float64)]
        fields += [_fmt(v, decimals, dc) for v in dims_hwl[i]]
        fields += [_fmt(v, decimals, dc) for v in np.asarray(annos["location"][i], dtype=np.float64)]
        fields.append(_fmt(annos["rotation_y"][i], decimals, dc))
        if result:
            fields.append(f"{float(annos['score'][i]):.{RESULT_DECIMALS}f}")
        lines.append(" ".join(fields) + "\n")
    return "".join(lines)


def write_label(
    path: str | os.PathLike, annos: Mapping[str, np.ndarray], *, result: bool = False, decimals: int | None = None
) -> Path:
    """Write ``annos`` as a KITTI label file (or a result file with ``result=True``; see
    ``format_label``), atomically. Reading a label file and writing it back reproduces it byte for byte."""
    return atomic_write_text(path, format_label(annos, result=result, decimals=decimals))


def write_result(path: str | os.PathLike, annos: Mapping[str, np.ndarray], decimals: int | None = None) -> Path:
    """Write detections as a 16-column KITTI result file (``write_label(..., result=True)``)."""
    return write_label(path, annos, result=True, decimals=decimals)


def select_annos(annos: Mapping[str, np.ndarray], rows: Any) -> dict[str, np.ndarray]:
    """The annos of the selected ``rows`` (bool mask or index array)."""
    return {key: np.asarray(value)[rows] for key, value in annos.items()}


def concat_annos(*parts: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Annos dicts stacked row-wise (keys of ``ANNO_KEYS``)."""
    return {key: np.concatenate([np.asarray(p[key]) for p in parts]) for key in ANNO_KEYS}


def dontcare_annos(bbox: np.ndarray) -> dict[str, np.ndarray]:
    """Annos rows for DontCare regions ``bbox`` (K, 4), with KITTI's sentinel values."""
    bbox = np.asarray(bbox, dtype=np.float64).reshape(-1, 4)
    k = len(bbox)
    return {
        "name": np.full(k, "DontCare"), "truncated": np.full(k, DONTCARE["truncated"]),
        "occluded": np.full(k, DONTCARE["occluded"], dtype=np.int64), "alpha": np.full(k, DONTCARE["alpha"]),
        "bbox": bbox, "dimensions": np.full((k, 3), DONTCARE["dimensions"]),
        "location": np.full((k, 3), DONTCARE["location"]), "rotation_y": np.full(k, DONTCARE["rotation_y"]),
        "score": np.zeros(k),
    }


def frame_annos(frame: Frame) -> dict[str, np.ndarray]:
    """A KITTI frame's full annos: its objects (``frame.labels``) followed by its DontCare regions
    (``meta["dontcare_bbox"]``), the rows of its ``label_2`` file and what the KITTI protocol scores against."""
    return concat_annos(frame.labels, dontcare_annos(frame.meta.get("dontcare_bbox", np.zeros((0, 4)))))


def boxes_to_annos(
    boxes: Boxes3D,
    names: Iterable[str],
    calib: KittiCalib,
    *,
    image_shape: tuple[int, ...] | None = None,
    scores: np.ndarray | None = None,
    **given: np.ndarray,
) -> dict[str, np.ndarray]:
    """KITTI annos for LiDAR-frame ``boxes``: camera-frame dimensions / location / rotation_y from
    ``Boxes3D.to_kitti_camera``; ``bbox`` from ``project_to_image`` (clipped to ``image_shape``) and
    ``alpha`` from ``Boxes3D.alpha`` unless passed in ``given`` (as are ``truncated`` / ``occluded``,
    default 0)."""
    unknown = set(given) - {"truncated", "occluded", "alpha", "bbox"}
    if unknown:
        raise TypeError(f"boxes_to_annos: unexpected fields {sorted(unknown)}")
    dims_lhw, loc, rot_y = boxes.to_kitti_camera(calib)
    m = len(boxes)
    annos = {
        "name": np.array(list(names), dtype=str).reshape(m),
        "truncated": np.asarray(given.get("truncated", np.zeros(m)), dtype=np.float64),
        "occluded": np.asarray(given.get("occluded", np.zeros(m)), dtype=np.int64),
        "alpha": np.asarray(given["alpha"], dtype=np.float64) if "alpha" in given else boxes.alpha(calib),
        "bbox": (np.asarray(given["bbox"], dtype=np.float64) if "bbox" in given
                 else boxes.project_to_image(calib, image_shape)),
        "dimensions": dims_lhw, "location": loc, "rotation_y": rot_y,
        "score": np.zeros(m) if scores is None else np.asarray(scores, dtype=np.float64),
    }
    return annos


# ----- calib ------------------------------------------------------------------------------------
def read_calib(path: str | os.PathLike) -> KittiCalib:
    """Read a KITTI calib file (``key: v1 v2 ...`` lines; all seven keys of ``KITTI_CALIB_KEYS``
    required with finite values, unknown keys are ignored with a log message)."""
    path = Path(path)
    values: dict[str, np.ndarray] = {}
    with open(path, encoding=TEXT_ENCODING) as fh:
        for lineno, text in enumerate(fh, start=1):
            if not text.strip():
                continue
            key, sep, rest = text.partition(":")
            key = key.strip()
            if not sep:
                raise DataFormatError(path, f"expected 'key: values', got {text.strip()[:40]!r}", lineno)
            if key not in KITTI_CALIB_KEYS:
                log.debug("%s:%d: ignoring unknown calib key %r", path, lineno, key)
                continue
            if key in values:
                raise DataFormatError(path, f"duplicate key {key!r}", lineno)
            shape = KITTI_CALIB_KEYS[key]
            tokens = rest.split()
            if len(tokens) != shape[0] * shape[1]:
                raise DataFormatError(
                    path, f"{key} needs {shape[0] * shape[1]} numbers ({shape[0]}x{shape[1]}), got {len(tokens)}",
                    lineno,
                )
            try:
                values[key] = np.array([float(t) for t in tokens]).reshape(shape)
            except ValueError:
                raise DataFormatError(path, f"{key} has a non-numeric value", lineno) from None
            if not np.isfinite(values[key]).all():
                raise DataFormatError(path, f"{key} has a NaN or inf value", lineno)
    missing = [key for key in KITTI_CALIB_KEYS if key not in values]
    if missing:
        raise DataFormatError(path, f"missing calib key(s): {', '.join(missing)}")
    return KittiCalib(**values)


def format_calib(calib: KittiCalib) -> str:
    """The text of a KITTI calib file (7 lines, ``%.12e`` as the official files)."""
    return "".join(
        f"{key}: " + " ".join(f"{v:.12e}" for v in getattr(calib, key).reshape(-1)) + "\n"
        for key in KITTI_CALIB_KEYS
    )


def write_calib(path: str | os.PathLike, calib: KittiCalib) -> Path:
    """Write a KITTI calib file atomically; read / write round-trips byte for byte."""
    return atomic_write_text(path, format_calib(calib))


# ----- points and images ------------------------------------------------------------------------
#: The most points a frame may hold: far beyond any sensor's sweep (KITTI's HDL-64E gives about 120 k,
#: ten nuScenes sweeps about 350 k), so a larger file (an accumulated map, a wrong file) is refused
#: before it is read, instead of costing gigabytes in every stage.
MAX_POINTS = 2_000_000


def read_points(path: str | os.PathLike, num_features: int = 4, *, nonfinite: str = "raise") -> np.ndarray:
    """Read a float32 ``.bin`` point file as (N, ``num_features``) float32.

    ``nonfinite``: ``"raise"`` (default) raises on NaN / inf values; ``"drop"`` removes those points
    and issues a warning with their count. A file of more than :data:`MAX_POINTS` points is refused.
    """
    path = Path(path)
    if nonfinite not in ("raise", "drop"):
        raise ValueError(f"nonfinite must be 'raise' or 'drop', got {nonfinite!r}")
    size = path.stat().st_size
    row_bytes = 4 * num_features
    if size % row_bytes:
        raise DataFormatError(
            path, f"size {size} bytes is not a multiple of {row_bytes} (float32 x {num_features} features)"
        )
    if size // row_bytes > MAX_POINTS:
        raise DataFormatError(path, f"{size // row_bytes:,} points, more than the {MAX_POINTS:,} of any sensor's "
                              "frame (an accumulated map or another file?); refused before reading it")
    points = np.fromfile(path, dtype="<f4").reshape(-1, num_features)
    bad = ~np.isfinite(points).all(axis=1)
    if bad.any():
        count = int(bad.sum())
        if nonfinite == "raise":
            raise DataFormatError(
                path, f"{count} of {len(points)} points have NaN/inf values (first at row "
                f"{int(np.flatnonzero(bad)[0])}); pass nonfinite='drop' to remove them"
            )
        warnings.warn(f"{path}: dropped {count} of {len(points)} points with NaN/inf values", stacklevel=2)
        log.warning("%s: dropped %d of %d points with NaN/inf values", path, count, len(points))
        points = points[~bad]
    return points


def write_points(path: str | os.PathLike, points: np.ndarray) -> Path:
    """Write (N, C) points as a little-endian float32 ``.bin`` file, atomically."""
    points = np.asarray(points)
    if points.ndim != 2:
        raise ValueError(f"points must be (N, C), got shape {points.shape}")
    return atomic_write_bytes(path, np.ascontiguousarray(points, dtype="<f4").tobytes())


def read_image(path: str | os.PathLike) -> np.ndarray:
    """Read an image file as (H, W, 3) uint8 RGB."""
    path = Path(path)
    try:
        with Image.open(path) as image:
            return np.asarray(image.convert("RGB"), dtype=np.uint8).copy()
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
        if isinstance(exc, FileNotFoundError):
            raise
        raise DataFormatError(path, f"cannot decode image: {exc}") from exc


def read_image_shape(path: str | os.PathLike) -> tuple[int, int]:
    """(H, W) of an image from its header, without decoding the pixels."""
    path = Path(path)
    try:
        with Image.open(path) as image:
            return image.height, image.width
    except (UnidentifiedImageError, OSError) as exc:
        if isinstance(exc, FileNotFoundError):
            raise
        raise DataFormatError(path, f"cannot decode image: {exc}") from exc


#: zlib level of written PNGs: 3 encodes a KITTI image ~3.4x faster than Pillow's default 6 for
#: ~11 % more bytes (1242x375 frame 000008: 70 ms / 902 kB against 237 ms / 813 kB).
PNG_COMPRESS_LEVEL = 3


def write_image(path: str | os.PathLike, image: np.ndarray, compress_level: int = PNG_COMPRESS_LEVEL) -> Path:
    """Write an (H, W, 3) uint8 RGB image as PNG (lossless, deterministic bytes), atomically."""
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"image must be (H, W, 3) uint8, got {image.shape} {image.dtype}")
    buffer = io.BytesIO()
    Image.fromarray(image, mode="RGB").save(buffer, format="PNG", compress_level=compress_level)
    return atomic_write_bytes(path, buffer.getvalue())


# ----- KITTI-C folders --------------------------------------------------------------------------
def kittic_frame_dir(root: str | os.PathLike, corruption: str, severity: int) -> Path:
    """The folder this project writes (and reads first) the corrupted frame files of
    ``corruption`` at ``severity`` into: ``ROOT/kitti_c/<corruption>/<severity>/``; it holds
    ``velodyne/``, ``image_2/`` (and ``calib/`` for calibration corruptions)."""
    return Path(root) / KITTIC_DIRNAME / str(corruption) / str(int(severity))


def find_kittic_dir(
    root: str | os.PathLike, corruption: str, severity: int, kittic_root: str | os.PathLike | None = None
) -> Path:
    """Locate the corrupted-frame folder of ``corruption`` / ``severity``: ``kittic_frame_dir(root, ...)``
    first, then ``<kittic_root>/<corruption>/<severity>[/training]`` (a separately unpacked release;
    ``kittic_root`` defaults to ``ROOT/KITTI-C``). The folder must hold ``velodyne/`` or ``image_2/``."""
    bases = [Path(kittic_root)] if kittic_root is not None else [Path(root) / "KITTI-C"]
    candidates = [kittic_frame_dir(root, corruption, severity)]
    for base in bases:
        candidates += [base / corruption / str(int(severity)), base / corruption / str(int(severity)) / "training"]
    for folder in candidates:
        if (folder / "velodyne").is_dir() or (folder / "image_2").is_dir():
            return folder
    raise FileNotFoundError(
        f"no KITTI-C folder for corruption {corruption!r} severity {severity}; looked for velodyne/ or "
        f"image_2/ in: {', '.join(str(c) for c in candidates)}"
    )


# ----- dataset ----------------------------------------------------------------------------------
def imageset_entries(path: str | os.PathLike) -> list[tuple[int, str]]:
    """(line number, frame id) of each entry of an ``ImageSets/<split>.txt`` file (one id per line,
    blank lines skipped; a repeated id, or one that is no plain file name, is an error)."""
    path = Path(path)
    entries: list[tuple[int, str]] = []
    seen: dict[str, int] = {}
    with open(path, encoding=TEXT_ENCODING) as fh:
        for lineno, text in enumerate(fh, start=1):
            tokens = text.split()
            if len(tokens) > 1:
                raise DataFormatError(path, f"expected one frame id per line, got {text.strip()!r}", lineno)
            if tokens:
                if not SAFE_NAME.fullmatch(tokens[0]):  # an id names files that are read and written
                    raise DataFormatError(path, f"frame id {tokens[0]!r} cannot be a file name "
                                          "(letters, digits and ._+- only)", lineno)
                if tokens[0] in seen:
                    raise DataFormatError(path, f"frame id {tokens[0]!r} repeats line {seen[tokens[0]]}", lineno)
                seen[tokens[0]] = lineno
                entries.append((lineno, tokens[0]))
    return entries


def read_imageset(path: str | os.PathLike) -> list[str]:
    """Frame ids of an ``ImageSets/<split>.txt`` file, in file order."""
    return [fid for _, fid in imageset_entries(path)]


class KittiDataset(FrameSource):
    """KITTI (or KITTI-C) frames of one split as ``Frame`` objects.

    ``ds[i]`` or ``ds["000008"]`` -> ``Frame`` with ``points`` (N, 4) float32, ``images={"image_2": ...}``,
    ``calib`` (``KittiCalib``), ``boxes`` (``Boxes3D`` of the non-DontCare objects), ``labels`` (annos
    of the same rows) and ``meta``: ``dataset``, ``split``, ``forward_axis="x"``, ``image_shape``
    (H, W), ``dontcare_bbox`` (K, 4), ``corruption``, ``severity``, ``paths`` (part -> file).

    Args:
        root: the KITTI root (holding ``ImageSets/`` and ``training/``).
        split: ImageSets name; ``"test"`` reads ``testing/`` (no labels).
        corruption, severity: read the corrupted parts from ``find_kittic_dir`` (KITTI-C).
        kittic_root: where a separately unpacked KITTI-C release lives.
        load_images: read ``image_2`` (``False`` skips decoding; ``image_shape`` is still set).
        nonfinite: ``read_points`` policy for NaN / inf points (``"raise"`` or ``"drop"``).
    """

    def __init__(
        self,
        root: str | os.PathLike,
        split: str = "val",
        corruption: str | None = None,
        severity: int | None = None,
        *,
        kittic_root: str | os.PathLike | None = None,
        load_images: bool = True,
        nonfinite: str = "raise",
    ):
        self.root = Path(root)
        self.split = split
        self.corruption, self.severity = corruption, severity
        self.load_images, self.nonfinite = load_images, nonfinite
        if (corruption is None) != (severity is None):
            raise ValueError("give both corruption and severity, or neither")
        self.data_dir = self.root / ("testing" if split == "test" else "training")
        self.imageset = self.root / "ImageSets" / f"{split}.txt"
        if not self.imageset.is_file():
            raise FileNotFoundError(f"{self.imageset}: no ImageSets file for split {split!r}")
        parts = ["velodyne", "image_2", "calib"] + ([] if split == "test" else ["label_2"])
        self.part_dirs = {part: self.data_dir / part for part in parts}
        self.corrupted_dir = None
        if corruption is not None:
            self.corrupted_dir = find_kittic_dir(self.root, corruption, severity, kittic_root)
            for part in self.part_dirs:
                if (self.corrupted_dir / part).is_dir():
                    self.part_dirs[part] = self.corrupted_dir / part
        entries = imageset_entries(self.imageset)
        super().__init__([fid for _, fid in entries], str(self.imageset))
        self._check_files(entries)
        log.info("KITTI %s split %r: %d frames%s", self.root, split, len(self.frame_ids),
                 f" ({corruption} severity {severity} from {self.corrupted_dir})" if corruption else "")

    def _check_files(self, entries: list[tuple[int, str]]) -> None:
        """Every listed id has all its files; the error names the ImageSets line."""
        for lineno, fid in entries:
            for part, folder in self.part_dirs.items():
                path = folder / PARTS[part].format(fid)
                if not path.is_file():
                    raise DataFormatError(
                        self.imageset, f"frame id {fid!r} is listed but {path} does not exist", lineno
                    )

    def paths(self, key: int | str) -> dict[str, Path]:
        """Part name -> file of one frame (corrupted parts from the KITTI-C folder)."""
        fid = self.resolve(key)
        return {part: folder / PARTS[part].format(fid) for part, folder in self.part_dirs.items()}

    def gt_annos(self, key: int | str) -> dict[str, np.ndarray]:
        """The frame's full label annos, DontCare rows included (what the KITTI evaluator takes)."""
        return read_label(self.paths(key)["label_2"])

    def load(self, fid: str) -> Frame:
        """The frame ``fid`` (``ds[i]`` / ``ds[fid]``)."""
        paths = self.paths(fid)
        points = read_points(paths["velodyne"], 4, nonfinite=self.nonfinite)
        calib = read_calib(paths["calib"])
        images = {"image_2": read_image(paths["image_2"])} if self.load_images else {}
        image_shape = images["image_2"].shape[:2] if images else read_image_shape(paths["image_2"])
        check_image_calib(calib, image_shape, paths["calib"], paths["image_2"])
        boxes = labels = None
        dontcare = np.zeros((0, 4))
        if "label_2" in paths:
            annos = read_label(paths["label_2"])
            keep = annos["name"] != "DontCare"
            labels = select_annos(annos, keep)
            dontcare = annos["bbox"][~keep]
            boxes = Boxes3D.from_kitti_camera(labels["dimensions"], labels["location"], labels["rotation_y"], calib)
        meta = {
            "dataset": "kitti", "split": self.split, "forward_axis": "x", "image_shape": image_shape,
            "dontcare_bbox": dontcare, "corruption": self.corruption, "severity": self.severity,
            "paths": paths,
        }
        return Frame(frame_id=fid, points=points, images=images, calib=calib, boxes=boxes,
                     labels=labels, meta=meta)


#: How far (as a share of the image size) P2's principal point may lie from the image centre before
#: the image is taken for another size than its calibration's (KITTI: under 5 %).
PRINCIPAL_POINT_TOLERANCE = 0.25


def check_image_calib(calib: KittiCalib, image_shape: tuple[int, ...], calib_path: Path, image_path: Path) -> None:
    """Refuse an image that P2's principal point (c_u, c_v) lies outside of, and warn when it lies
    more than ``PRINCIPAL_POINT_TOLERANCE`` of the size from the centre: either way the image does
    not have the size its calibration was made for, and points would project to the wrong pixels."""
    h, w = image_shape[:2]
    cu, cv = float(calib.P2[0, 2]), float(calib.P2[1, 2])
    where = f"P2 principal point ({cu:.1f}, {cv:.1f}) of {calib_path}"
    if not (0 <= cu <= w and 0 <= cv <= h):
        raise DataFormatError(image_path, f"image is {h}x{w}, but the {where} lies outside it: "
                              "the image does not match its calibration")
    off = max(abs(cu - w / 2) / w, abs(cv - h / 2) / h)
    if off > PRINCIPAL_POINT_TOLERANCE:
        message = (f"{image_path}: image is {h}x{w}, but the {where} is {100 * off:.0f}% of the size off its "
                   "centre: is the image resized or cropped without its calibration?")
        warnings.warn(message, stacklevel=3)


# ----- writer -----------------------------------------------------------------------------------
def write_frame(
    root: str | os.PathLike,
    frame: Frame,
    split: str | None = "training",
    parts: Iterable[str] = ("velodyne", "image_2", "calib", "label_2"),
) -> dict[str, Path]:
    """Write ``frame`` in the KITTI layout under ``root/<split>/`` (or ``root/`` itself when ``split``
    is None, e.g. a ``kittic_frame_dir``): ``velodyne`` (points), every image under its camera name
    (``image_2``), ``calib`` (a ``KittiCalib``) and ``label_2`` (``frame.labels`` followed by
    DontCare rows from ``meta["dontcare_bbox"]``). Parts the frame lacks are skipped. Each file is
    written atomically. Returns part -> path."""
    base = Path(root) if split is None else Path(root) / split
    fid = frame.frame_id
    written: dict[str, Path] = {}
    for part in parts:
        if part == "velodyne":
            written[part] = write_points(base / part / PARTS[part].format(fid), frame.points)
        elif part == "calib" and isinstance(frame.calib, KittiCalib):
            written[part] = write_calib(base / part / PARTS[part].format(fid), frame.calib)
        elif part == "label_2" and frame.labels is not None:
            written[part] = write_label(base / part / PARTS[part].format(fid), frame_annos(frame))
        elif part in frame.images:
            written[part] = write_image(base / part / f"{fid}.png", frame.images[part])
        elif part not in PARTS and part not in frame.images:
            raise ValueError(f"unknown part {part!r} (known: {', '.join(PARTS)} or an image name)")
    return written


def write_kittic_frame(root: str | os.PathLike, corruption: str, severity: int, frame: Frame,
                       parts: Iterable[str] = ("velodyne", "image_2")) -> dict[str, Path]:
    """Write a corrupted frame's ``parts`` into ``kittic_frame_dir(root, corruption, severity)``;
    add ``"calib"`` to ``parts`` for calibration corruptions. Calib and labels otherwise stay shared
    with ``root/training``."""
    return write_frame(kittic_frame_dir(root, corruption, severity), frame, split=None, parts=parts)


def write_imagesets(root: str | os.PathLike, splits: Mapping[str, Iterable[str]]) -> dict[str, Path]:
    """Write ``ROOT/ImageSets/<name>.txt`` (one id per line) for each split name -> ids."""
    for name in splits:
        check_name(name, "split name")
    return {
        name: atomic_write_text(Path(root) / "ImageSets" / f"{name}.txt", "".join(f"{fid}\n" for fid in ids))
        for name, ids in splits.items()
    }
