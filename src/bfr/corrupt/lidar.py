"""LiDAR corruptions: KITTI-C sensor noise, nuScenes-C FOV lost / motion compensation, nuScenes-R failures.

Every entry re-implements its reference (named per entry in :mod:`bfr.corrupt.entries.lidar`) as
vectorized numpy. Shared conventions:

* Points are (N, C) float32; channels 0-2 are x, y, z, channel 3 the intensity (KITTI [0, 1],
  nuScenes 0-255), channel 4 on nuScenes the ring index (0 = lowest beam, 31 = highest).
* Noise that the reference adds "to every channel" touches x, y, z and intensity
  (``NOISE_CHANNELS``). **Deviation** (docs/reference-implementations.md, 'LiDAR noise: extra channels
  are not jittered'): extra channels (nuScenes ring index, sweep time) are left untouched:
  jittering an integer ring id or a timestamp has no physical meaning and would break ring-based
  beam selection downstream. For KITTI (C = 4) this is exactly the reference.
* Removals keep the order of the surviving points (the reference does too for global ops).
* The forward axis comes from ``frame.meta["forward_axis"]`` (``"x"`` KITTI, ``"y"`` nuScenes);
  azimuths are measured from it (``azimuth_deg``).
* Every function returns a new frame; the input arrays are never written to.

The registered entries built from these primitives are in :mod:`bfr.corrupt.entries.lidar`.
"""
from __future__ import annotations

import numpy as np

from bfr.data.boxes import points_in_boxes
from bfr.data.frame import Frame


#: Channels the reference's "all channels" noise touches here: x, y, z, intensity.
NOISE_CHANNELS = 4

#: Nominal elevations (deg) of the Velodyne HDL-32E beams, ring 0 (lowest) .. 31 (highest):
#: -30.67 deg to +10.67 deg in 4/3 deg steps (HDL-32E datasheet; the same grid as BEVFusion's
#: ``reduce_LiDAR_beams`` edges b[0] = 0.1862 rad, step 0.023275 rad, and as the measured
#: per-ring median elevations of the nuScenes fixture).
HDL32E_ELEVATION_DEG = -30.67 + (4.0 / 3.0) * np.arange(32)

#: Nominal beam elevations (deg, ascending) by beam count, for clouds without a ring channel:
#: 64 = Velodyne HDL-64E S2 (KITTI), approximately: the manual gives a +2 to -24.9 deg field of view
#: in two blocks of 32 lasers, about 1/3 deg apart in the upper and 1/2 deg in the lower block; here
#: -24.33 ... -8.83 deg by 1/2 deg and -8.33 ... +2.0 deg by 1/3 deg. Each unit's calibration differs
#: by tenths of a degree, which the refinement of ``estimate_beams`` absorbs. 32 = HDL-32E.
NOMINAL_ELEVATION_DEG = {
    64: np.concatenate([-24.33 + 0.5 * np.arange(32), -8.33 + np.arange(32) / 3.0]),
    32: HDL32E_ELEVATION_DEG,
}

#: Points nearer than this (m) do not steer the beam estimate: the lasers' offsets from the sensor
#: origin distort their elevation (on the nuScenes fixture the ring / elevation agreement is 100 %
#: beyond 10 m, 93 % beyond 5 m).
BEAM_FIT_MIN_RANGE = 10.0


# ----- shared primitives (also used by objects.py, geometric.py, multicorrupt.py) ---------------


def forward_axis(frame: Frame) -> str:
    """The frame's forward axis, ``"x"`` (KITTI, default) or ``"y"`` (nuScenes)."""
    axis = frame.meta.get("forward_axis", "x")
    if axis not in ("x", "y"):
        raise ValueError(f"frame {frame.frame_id}: meta['forward_axis'] must be 'x' or 'y', got {axis!r}")
    return axis


def azimuth_deg(points: np.ndarray, axis: str) -> np.ndarray:
    """(N,) azimuth in (-180, 180] degrees measured from the forward ``axis`` in the ground plane.

    x forward (KITTI): ``atan2(y, x)``; y forward (nuScenes): ``atan2(x, y)``, which equals the
    reference ``fov_filter`` angle ``(arctan(x / y) + pi [y < 0] + 2 pi) mod 2 pi`` wrapped
    (3D_Corruptions_AD ``LiDAR_corruptions.py``).
    """
    x, y = points[:, 0].astype(np.float64), points[:, 1].astype(np.float64)
    return np.degrees(np.arctan2(y, x) if axis == "x" else np.arctan2(x, y))


def elevation_deg(points: np.ndarray) -> np.ndarray:
    """(N,) elevation ``asin(z / |xyz|)`` in degrees (0 for points at the origin)."""
    xyz = points[:, :3].astype(np.float64)
    r = np.linalg.norm(xyz, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.degrees(np.arcsin(np.where(r > 0, xyz[:, 2] / np.where(r > 0, r, 1.0), 0.0)))


def with_points(frame: Frame, points: np.ndarray) -> Frame:
    """``frame`` with its points replaced by ``points`` as contiguous (N, C) float32."""
    return frame.replace(points=np.ascontiguousarray(points, dtype=np.float32).reshape(-1, frame.points.shape[1]))


def noise_width(points: np.ndarray) -> int:
    """How many leading channels the point noise touches (``NOISE_CHANNELS`` or fewer)."""
    return min(points.shape[1], NOISE_CHANNELS)


def add_noise(points: np.ndarray, rows: np.ndarray | slice, noise: np.ndarray) -> np.ndarray:
    """A copy of ``points`` (N, C) with ``noise`` (len(rows), k) added to the first k channels of ``rows``."""
    out = points.astype(np.float32, copy=True)
    out[rows, : noise.shape[1]] += noise.astype(np.float32)
    return out


def jitter(frame: Frame, rows: np.ndarray | slice, noise_fn, scale: float, rng: np.random.Generator) -> Frame:
    """``frame`` whose points ``rows`` get ``noise_fn(rng, n_rows, k, scale)`` added to their first k
    (``noise_width``) channels; ``noise_fn`` is one of the three noise laws below."""
    points = frame.points
    n_rows = len(points) if isinstance(rows, slice) else len(rows)
    return with_points(frame, add_noise(points, rows, noise_fn(rng, n_rows, noise_width(points), scale)))


def gaussian_offsets(rng: np.random.Generator, n: int, k: int, sigma: float) -> np.ndarray:
    """(n, k) N(0, sigma^2) (KITTI-C ``gaussian_noise``)."""
    return rng.normal(0.0, sigma, size=(n, k))


def uniform_offsets(rng: np.random.Generator, n: int, k: int, half_width: float) -> np.ndarray:
    """(n, k) U(-c, c) (KITTI-C ``uniform_noise``)."""
    return rng.uniform(-half_width, half_width, size=(n, k))


def impulse_offsets(rng: np.random.Generator, n: int, k: int, magnitude: float = 0.1) -> np.ndarray:
    """(n, k) ``magnitude * (+-1)``, an independent sign per entry (KITTI-C ``impulse_noise``)."""
    return magnitude * rng.choice(np.array([-1.0, 1.0]), size=(n, k))


def random_rows(rng: np.random.Generator, n: int, k: int) -> np.ndarray:
    """``k`` distinct random row indices out of ``n``, sorted (the reference's ``choice(replace=False)``)."""
    return np.sort(rng.choice(n, size=min(k, n), replace=False))


def drop_random(points: np.ndarray, n_drop: int, rng: np.random.Generator) -> np.ndarray:
    """``points`` without ``n_drop`` uniformly random rows, survivors in their original order."""
    keep = np.ones(len(points), dtype=bool)
    keep[random_rows(rng, len(points), n_drop)] = False
    return points[keep]


def in_box_index(points: np.ndarray, boxes) -> np.ndarray:
    """(N,) int: the index of the first box containing each point, -1 outside every box.

    One vectorized ``points_in_boxes`` call over all boxes; a point in several overlapping boxes
    is assigned to the first (the reference processes boxes one after the other and would
    corrupt such a point twice).
    """
    out = np.full(len(points), -1, dtype=np.int64)
    if boxes is None or len(boxes) == 0 or len(points) == 0:
        return out
    rows = np.flatnonzero(_near_boxes(points, np.asarray(boxes, dtype=np.float64)))
    mask = points_in_boxes(points[rows, :3], boxes)
    out[rows] = np.where(mask.any(axis=1), mask.argmax(axis=1), -1)
    return out


#: Cell size (m) of the ground-plane occupancy grid that pre-selects points near boxes, and the
#: largest grid (cells) worth building.
_GRID_CELL = 0.5
_GRID_MAX_CELLS = 4_000_000


def _near_boxes(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(N,) bool superset of the points inside any box, in O(N) instead of O(N M): a ground-plane
    grid marks the cells whose centre lies in some box footprint grown by half a cell diagonal
    (tested with ``points_in_boxes`` on the cell centres), then each point looks up its cell. The
    exact ``points_in_boxes`` then runs on these candidates only."""
    grow = np.zeros(7)
    grow[3:5] = _GRID_CELL * np.sqrt(2.0)
    grown = boxes + grow
    reach = np.hypot(grown[:, 3], grown[:, 4])[:, None] / 2.0
    lo = np.floor((boxes[:, :2] - reach).min(axis=0))
    first = np.floor((boxes[:, :2] - reach - lo) / _GRID_CELL).astype(np.int64)
    last = np.floor((boxes[:, :2] + reach - lo) / _GRID_CELL).astype(np.int64)
    if np.prod(last.max(axis=0) + 1.0) > _GRID_MAX_CELLS:  # boxes scattered over kilometres: no pre-selection
        return np.ones(len(points), dtype=bool)
    grid = np.zeros(last.max(axis=0) + 1, dtype=bool)
    for b in range(len(boxes)):  # loops over boxes on their own few grid cells, not over points
        ii, jj = np.mgrid[first[b, 0]:last[b, 0] + 1, first[b, 1]:last[b, 1] + 1]
        centres = np.stack([lo[0] + (ii.ravel() + 0.5) * _GRID_CELL, lo[1] + (jj.ravel() + 0.5) * _GRID_CELL,
                            np.full(ii.size, boxes[b, 2])], axis=1)
        grid[ii.ravel(), jj.ravel()] |= points_in_boxes(centres, grown[b:b + 1])[:, 0]
    ij = np.floor((points[:, :2] - lo) / _GRID_CELL)
    ok = np.all((ij >= 0) & (ij < grid.shape), axis=1)
    near = np.zeros(len(points), dtype=bool)
    near[ok] = grid[ij[ok, 0].astype(np.int64), ij[ok, 1].astype(np.int64)]
    return near


# ----- azimuth windows: nuScenes-C FOV lost (fov_filter), nuScenes-R limited FOV ------------------


def keep_azimuth(frame: Frame, lo: float, hi: float) -> Frame:
    """Keep the points whose azimuth from the forward axis lies in ``[lo, hi]`` degrees (inclusive)."""
    phi = azimuth_deg(frame.points, forward_axis(frame))
    return with_points(frame, frame.points[(phi >= lo) & (phi <= hi)])


# ----- beams (BEVFusion reduce_LiDAR_beams) --------------------------------------------------------


def ring_channel(frame: Frame) -> int | None:
    """The column holding the ring index, or None: ``meta["ring_channel"]`` when given, else column 4
    when the cloud has >= 5 columns holding integers in [0, 31] (nuScenes LIDAR_TOP)."""
    if "ring_channel" in frame.meta:
        return frame.meta["ring_channel"]
    points = frame.points
    if points.shape[1] < 5:
        return None
    ring = points[:, 4]
    if len(ring) and (np.any(ring != np.round(ring)) or ring.min() < 0 or ring.max() > 31):
        return None
    return 4


def estimate_beams(
    elevation: np.ndarray, num_beams: int, fit: np.ndarray | None = None, iterations: int = 30
) -> tuple[np.ndarray, np.ndarray]:
    """Beam index per point from elevation alone -> ``(beam (N,) int, centres (B,) deg ascending)``.

    For clouds without a ring channel (KITTI). The beam centres start on the sensor's nominal
    elevations (``NOMINAL_ELEVATION_DEG``; unknown beam counts: uniform between the 0.5 and 99.5 %
    elevation quantiles) and are refined by 1-D K-means (Lloyd) on the elevations of the ``fit``
    points (bool (N,), default all), the pitch-angle clustering with which Wei et al. ("LiDAR
    Distillation", ECCV 2022) label KITTI beams. Each centre may move at most half the nominal
    spacing to its neighbours, so a unit's calibration offsets are absorbed but a beam missing from a
    cropped cloud cannot pull its neighbours out of place. In 1-D each Lloyd step is exact and
    O(B log N): clusters are contiguous runs of the sorted elevations, means come from prefix sums.
    Every point then gets its nearest centre; beam 0 is the lowest (as nuScenes rings).
    """
    if num_beams in NOMINAL_ELEVATION_DEG:
        nominal = np.asarray(NOMINAL_ELEVATION_DEG[num_beams], dtype=np.float64)
    elif len(elevation):
        nominal = np.linspace(*np.quantile(elevation, [0.005, 0.995]), num_beams)
    else:
        nominal = np.zeros(num_beams)
    if len(elevation) == 0:
        return np.zeros(0, dtype=np.int64), nominal
    spacing = np.diff(nominal)
    lower = nominal - np.concatenate([[spacing[0]], spacing]) / 2
    upper = nominal + np.concatenate([spacing, [spacing[-1]]]) / 2
    ordered = np.sort(elevation if fit is None else elevation[fit])
    prefix = np.concatenate([[0.0], np.cumsum(ordered)])
    centres = nominal.copy()
    for _ in range(iterations if len(ordered) else 0):
        bounds = np.concatenate([[0], np.searchsorted(ordered, (centres[1:] + centres[:-1]) / 2), [len(ordered)]])
        count = np.diff(bounds)
        mean = (prefix[bounds[1:]] - prefix[bounds[:-1]]) / np.maximum(count, 1)
        new = np.clip(np.where(count > 0, mean, centres), lower, upper)
        if np.allclose(new, centres, atol=1e-6):
            break
        centres = new
    beam = np.searchsorted((centres[1:] + centres[:-1]) / 2, elevation)
    return beam.astype(np.int64), centres


def lidar_beams(frame: Frame) -> int:
    """Beam count of the frame's sensor: ``meta["lidar_beams"]``, else 32 for nuScenes (HDL-32E) and
    64 otherwise (KITTI's HDL-64E)."""
    return int(frame.meta.get("lidar_beams", 32 if frame.meta.get("dataset") == "nuscenes" else 64))


def keep_beams(frame: Frame, rings32: tuple[int, ...]) -> Frame:
    """Keep the points of the beams named by HDL-32E ring ids ``rings32`` (0 = lowest).

    With a ring channel (nuScenes) the ids are used directly. Without one, beams are estimated with
    ``estimate_beams`` (``lidar_beams(frame)`` beams, fitted on the points beyond
    ``BEAM_FIT_MIN_RANGE``) and, for each requested ring, the estimated beam whose centre elevation is
    nearest to that ring's nominal elevation (``HDL32E_ELEVATION_DEG``) is kept, so that the kept
    beams look where the reference's kept beams look (a ring outside the sensor's field of view maps
    to its edge beam, so the beam count is kept).
    """
    points = frame.points
    ring_col = ring_channel(frame)
    if ring_col is not None:
        beam = np.round(points[:, ring_col]).astype(np.int64)
        chosen = np.asarray(rings32)
    else:
        far = np.linalg.norm(points[:, :3], axis=1) > BEAM_FIT_MIN_RANGE
        beam, centres = estimate_beams(elevation_deg(points), lidar_beams(frame), far if far.sum() >= 100 else None)
        targets = HDL32E_ELEVATION_DEG[list(rings32)]
        chosen = np.unique(np.abs(centres[None, :] - targets[:, None]).argmin(axis=1))
    keep = np.zeros(max(int(beam.max(initial=0)), int(np.max(chosen, initial=0))) + 1, dtype=bool)
    keep[chosen] = True
    return with_points(frame, points[keep[np.clip(beam, 0, None)] & (beam >= 0)])
