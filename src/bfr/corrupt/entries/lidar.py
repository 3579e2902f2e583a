"""Registered LiDAR entries: KITTI-C sensor noise, nuScenes-C FOV lost and motion compensation
(thu-ml/3D_Corruptions_AD ``LiDAR_corruptions.py``), nuScenes-R limited FOV, beam reduction, LiDAR drop
and object failure (lidar-camera-robust-benchmark, BEVFusion, MetaBEV), built from the primitives of
:mod:`bfr.corrupt.lidar` (whose conventions they follow)."""
from __future__ import annotations

import numpy as np

from bfr.corrupt.lidar import (
    azimuth_deg,
    drop_random,
    forward_axis,
    gaussian_offsets,
    impulse_offsets,
    in_box_index,
    jitter,
    keep_azimuth,
    keep_beams,
    random_rows,
    uniform_offsets,
    with_points,
)
from bfr.corrupt.registry import register
from bfr.data.frame import Frame


#: KITTI-C LiDAR source.
_KITTI_C = "thu-ml/3D_Corruptions_AD LiDAR_corruptions.py"


#: Deviations shared by the KITTI-C global noise entries (appended to their docstrings).
NOISE_DEVIATIONS = (
    "**Deviations from the reference:** extra channels after the intensity (nuScenes ring id, sweep "
    "time) are not jittered (the reference added noise to every column; docs/reference-implementations.md, "
    "'LiDAR noise: extra channels are not jittered'); the input is never modified "
    "(the reference worked in place); randomness from the frame's generator."
)


def noted(text: str):
    """Decorator appending ``text`` to an entry's docstring; place it below ``@register``, which
    records the docstring as the entry's documentation."""

    def deco(fn):
        fn.__doc__ = f"{fn.__doc__}\n\n    {text}"
        return fn

    return deco


def _kitti_c_table(values) -> dict[int, float]:
    """Severity 1..5 -> value."""
    return {s: v for s, v in enumerate(values, start=1)}


# ----- KITTI-C global LiDAR corruptions (LiDAR_corruptions.py) ------------------------------------

DENSITY = _kitti_c_table([0.2, 0.4, 0.6, 0.8, 1.0])


@register(
    "density",
    modality="lidar",
    suites=("kitti-c", "nuscenes-c"),
    severities={s: {"fraction_of_30pct": f} for s, f in DENSITY.items()},
    reference=f"{_KITTI_C}::density_dec_global",
)
def density(frame: Frame, severity: int, rng: np.random.Generator) -> Frame:
    """Density decrease: remove ``int(f * int(0.3 N))`` uniformly random points (6-30 %)."""
    n = len(frame.points)
    return with_points(frame, drop_random(frame.points, int(DENSITY[severity] * int(0.3 * n)), rng))


CUTOUT = _kitti_c_table([2, 3, 5, 7, 10])


@register(
    "cutout",
    modality="lidar",
    suites=("kitti-c", "nuscenes-c"),
    severities={s: {"clusters": k, "cluster_fraction": 0.02} for s, k in CUTOUT.items()},
    reference=f"{_KITTI_C}::cutout_local",
)
def cutout(frame: Frame, severity: int, rng: np.random.Generator) -> Frame:
    """Cutout: K times, pick a random surviving point and delete its ``int(0.02 N)`` nearest points.

    ``m = int(0.02 N)`` uses the original N (as the reference). **Deviation:** distances use x, y, z
    only; the reference also includes the intensity (and for nuScenes the ring id), which makes the
    "cluster" depend on reflectance rather than space (docs/reference-implementations.md, 'Cutout:
    cluster distances on x, y, z').
    """
    points = frame.points
    n, m = len(points), int(0.02 * len(points))
    alive = np.ones(n, dtype=bool)
    xyz = [np.ascontiguousarray(points[:, i], dtype=np.float32) for i in range(3)]
    probe = rng.choice(n, size=min(n, 2048), replace=False) if n else np.zeros(0, dtype=np.int64)
    for k in range(CUTOUT[severity]):
        if m == 0 or not alive.any():
            break
        centre = rng.integers(n)
        while not alive[centre]:  # rejection sampling: uniform over the surviving points
            centre = rng.integers(n)
        dist = (xyz[0] - xyz[0][centre]) ** 2 + (xyz[1] - xyz[1][centre]) ** 2 + (xyz[2] - xyz[2][centre]) ** 2
        # the m nearest survivors are among the (k + 1) m nearest points; a distance threshold from a
        # probe subset usually narrows the search to a few times that, else search everything
        need = min((k + 1) * m, n)
        pool = np.flatnonzero(dist <= 4.0 * np.quantile(dist[probe], min(1.0, 2.0 * need / n)))
        if len(pool) < need:
            pool = np.arange(n)
        pool = pool[np.argpartition(dist[pool], need - 1)[:need]]
        pool = pool[alive[pool]]
        alive[pool[np.argsort(dist[pool], kind="stable")[:m]]] = False
    return with_points(frame, points[alive])


CROSSTALK = _kitti_c_table([0.004, 0.008, 0.012, 0.016, 0.020])


@register(
    "crosstalk",
    modality="lidar",
    suites=("kitti-c", "nuscenes-c"),
    severities={s: {"fraction": r, "sigma": 3.0} for s, r in CROSSTALK.items()},
    reference=f"{_KITTI_C}::lidar_crosstalk_noise",
)
@noted(NOISE_DEVIATIONS)
def crosstalk(frame: Frame, severity: int, rng: np.random.Generator) -> Frame:
    """LiDAR crosstalk: ``int(r N)`` random points get N(0, 3^2) on x, y, z and intensity."""
    rows = random_rows(rng, len(frame.points), int(CROSSTALK[severity] * len(frame.points)))
    return jitter(frame, rows, gaussian_offsets, 3.0, rng)


NOISE_SCALE = _kitti_c_table([0.02, 0.04, 0.06, 0.08, 0.10])


@register(
    "gaussian_l",
    modality="lidar",
    suites=("kitti-c", "nuscenes-c"),
    severities={s: {"sigma": v} for s, v in NOISE_SCALE.items()},
    reference=f"{_KITTI_C}::gaussian_noise",
)
@noted(NOISE_DEVIATIONS)
def gaussian_l(frame: Frame, severity: int, rng: np.random.Generator) -> Frame:
    """Gaussian (L): N(0, sigma^2) on x, y, z and intensity of every point."""
    return jitter(frame, slice(None), gaussian_offsets, NOISE_SCALE[severity], rng)


@register(
    "uniform_l",
    modality="lidar",
    suites=("kitti-c", "nuscenes-c"),
    severities={s: {"half_width": v} for s, v in NOISE_SCALE.items()},
    reference=f"{_KITTI_C}::uniform_noise",
)
@noted(NOISE_DEVIATIONS)
def uniform_l(frame: Frame, severity: int, rng: np.random.Generator) -> Frame:
    """Uniform (L): U(-c, c) on x, y, z and intensity of every point."""
    return jitter(frame, slice(None), uniform_offsets, NOISE_SCALE[severity], rng)


IMPULSE_DIVISOR = _kitti_c_table([30, 25, 20, 15, 10])


@register(
    "impulse_l",
    modality="lidar",
    suites=("kitti-c", "nuscenes-c"),
    severities={s: {"count": f"N//{d}", "magnitude": 0.1} for s, d in IMPULSE_DIVISOR.items()},
    reference=f"{_KITTI_C}::impulse_noise",
)
@noted(NOISE_DEVIATIONS)
def impulse_l(frame: Frame, severity: int, rng: np.random.Generator) -> Frame:
    """Impulse (L): ``N // d`` random points get +-0.1 (independent sign) on x, y, z and intensity."""
    rows = random_rows(rng, len(frame.points), len(frame.points) // IMPULSE_DIVISOR[severity])
    return jitter(frame, rows, impulse_offsets, 0.1, rng)


FOV_LOST = _kitti_c_table([105, 90, 75, 60, 45])


@register(
    "fov_lost",
    modality="lidar",
    suites=("nuscenes-c",),
    severities={s: {"azimuth_deg": (-a, a)} for s, a in FOV_LOST.items()},
    reference=f"{_KITTI_C}::fov_filter",
)
def fov_lost(frame: Frame, severity: int, rng: np.random.Generator) -> Frame:
    """FOV lost: keep the azimuth window [-a, a] around the forward axis, a = 105 ... 45 deg.

    **Deviation** (docs/reference-implementations.md, 'FOV lost: measured from the forward axis'): the
    reference measures the angle from +y (nuScenes forward); here it is measured from
    ``meta["forward_axis"]`` so that KITTI (x forward) keeps its front sector too.
    """
    return keep_azimuth(frame, -FOV_LOST[severity], FOV_LOST[severity])


LIMITED_FOV = {1: {"azimuth_deg": (-60.0, 60.0)}}


@register(
    "limited_fov",
    modality="lidar",
    suites=("nuscenes-r",),
    severities=LIMITED_FOV,
    reference="Yu et al. lidar-camera-robust-benchmark, LoadPointsFromMultiSweeps point_cloud_angle_range; "
    "MetaBEV Table 2 'Limited Field'",
)
def limited_fov(frame: Frame, severity: int, rng: np.random.Generator) -> Frame:
    """Limited LiDAR FOV: keep azimuths in [-60, 60] deg (inclusive) around the forward axis."""
    return keep_azimuth(frame, *LIMITED_FOV[severity]["azimuth_deg"])


# ----- motion compensation (fulltrajectory_noise) --------------------------------------------------

MOTION_COMP = {s: {"sigma_t": ct, "sigma_r": cr} for s, (ct, cr) in enumerate(
    [(0.02, 0.002), (0.04, 0.004), (0.06, 0.006), (0.08, 0.008), (0.10, 0.010)], start=1)}

#: Time slices of one sweep (reference ``lidar_split.num_step``).
MOTION_SLICES = 100


@register(
    "motion_compensation",
    modality="lidar",
    suites=("nuscenes-c",),
    severities=MOTION_COMP,
    reference=f"{_KITTI_C}::fulltrajectory_noise + utils/lidar_split.py",
)
def motion_compensation(frame: Frame, severity: int, rng: np.random.Generator) -> Frame:
    """Motion compensation error: the sweep is split into 100 azimuth (= time) slices and each slice's
    compensation pose gets N(0, cr^2) on its 9 rotation entries and N(0, ct^2) on its translation.

    Slices are equal azimuth intervals between the cloud's min and max azimuth, as in the reference
    ``lidar_split``. Slice t's points become ``(I + E_t) p + d_t``. **Deviation:** the reference first
    undoes the ego motion interpolated between two poses (G_t) and then re-applies the noisy pose
    (G_t + E_t); the result differs from ours by ``E_t (G_t^-1 - I) p``, i.e. noise (<= 0.01) times the
    ego motion within one sweep (~1 m), a few millimetres, so no ego poses are needed. Unlike the
    reference (which returns only x, y, z, reordered by slice), intensity and extra channels are kept
    and the point order is preserved.
    """
    points = frame.points
    if len(points) == 0:
        return with_points(frame, points)
    params = MOTION_COMP[severity]
    phi = azimuth_deg(points, forward_axis(frame))
    lo, hi = phi.min(), phi.max()
    width = max(hi - lo, 1e-9) / MOTION_SLICES
    slice_of = np.clip(np.floor((phi - lo) / width), 0, MOTION_SLICES - 1).astype(np.int64)
    rot = np.eye(3) + rng.normal(size=(MOTION_SLICES, 3, 3)) * params["sigma_r"]
    trans = rng.normal(size=(MOTION_SLICES, 3)) * params["sigma_t"]
    xyz = points[:, :3].astype(np.float64)
    moved = np.einsum("nij,nj->ni", rot[slice_of], xyz) + trans[slice_of]
    out = points.copy()
    out[:, :3] = moved
    return with_points(frame, out)


#: BEVFusion ``reduce_LiDAR_beams`` 4-beam ids 7, 9, 11, 13 (counted from the top) as
#: HDL-32E ring ids (ring = 31 - id): elevations +1.3, -1.3, -4.0, -6.7 deg.
BEVFUSION_4_BEAMS = (18, 20, 22, 24)


@register(
    "beam_reduction",
    modality="lidar",
    suites=("nuscenes-r",),
    severities={1: {"beams": 4, "rings": BEVFUSION_4_BEAMS}},
    reference="mit-han-lab/bevfusion loading_utils.py::reduce_LiDAR_beams, used by MetaBEV",
)
def beam_reduction(frame: Frame, severity: int, rng: np.random.Generator) -> Frame:
    """Beam reduction to 4 beams: BEVFusion's beam ids 7, 9, 11, 13 (= HDL-32E rings 24, 22, 20, 18).

    **Deviation** (docs/reference-implementations.md, 'Beam reduction: ring channel first'): the
    reference bins elevation into fixed 32-beam intervals; here the ring channel is used when present
    (exact on nuScenes) and beams are estimated by elevation clustering otherwise (``keep_beams``), so
    that a 64-beam KITTI cloud also keeps 4 beams.
    """
    return keep_beams(frame, BEVFUSION_4_BEAMS)


@register(
    "lidar_drop",
    modality="lidar",
    suites=("nuscenes-r",),
    severities={1: {"points": 0}},
    reference="MetaBEV 'LiDAR missing' extreme sensor failure (implementation unpublished)",
)
def lidar_drop(frame: Frame, severity: int, rng: np.random.Generator) -> Frame:
    """LiDAR drop: the point cloud becomes empty, (0, C). Hosts must accept an empty cloud
    (docs/reference-implementations.md, 'LiDAR drop: an empty cloud')."""
    return with_points(frame, frame.points[:0])


OBJECT_FAILURE = {1: {"rate": 0.5}}


@register(
    "object_failure",
    modality="lidar",
    suites=("nuscenes-r",),
    severities=OBJECT_FAILURE,
    reference="Yu et al. lidar-camera-robust-benchmark Randomdropforeground; MetaBEV 'Missing Objects'",
)
def object_failure(frame: Frame, severity: int, rng: np.random.Generator) -> Frame:
    """Object failure: with probability 0.5 per frame, delete every point inside every GT box.

    The Bernoulli draw comes from the frame's generator (the reference precomputes it with seed 0
    over the nuScenes sample order). Boxes are kept (they are still the ground truth).
    """
    hit = rng.random() < OBJECT_FAILURE[severity]["rate"]
    if not hit or frame.boxes is None or len(frame.boxes) == 0:
        return frame.replace(points=frame.points.copy())
    return with_points(frame, frame.points[in_box_index(frame.points, frame.boxes) < 0])
