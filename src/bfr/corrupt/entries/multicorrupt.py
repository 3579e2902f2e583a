"""Registered MultiCorrupt entries (suite ``multicorrupt``, ika-rwth-aachen/MultiCorrupt): the ten
corruptions at three levels, built from the primitives of :mod:`bfr.corrupt.multicorrupt` and the other
primitive modules."""
from __future__ import annotations

import numpy as np

from bfr.corrupt.camera import brightness, linear_motion_blur, map_images
from bfr.corrupt.fog_model import GAMMA, simulate_fog
from bfr.corrupt.frames import intensity_max, split_rng
from bfr.corrupt.lidar import drop_random, forward_axis, keep_beams, with_points
from bfr.corrupt.lisa import MARSHALL_GUNN
from bfr.corrupt.multicorrupt import fog_image, lisa_snow_rate, low_light, motion_points
from bfr.corrupt.registry import register
from bfr.corrupt.weather import lisa_frame, snow_image
from bfr.data.frame import Frame


SUITE = ("multicorrupt",)
_REF = "ika-rwth-aachen/MultiCorrupt converter"


def _levels(values) -> dict[int, object]:
    return {s: v for s, v in enumerate(values, start=1)}


# ----- LiDAR-only ----------------------------------------------------------------------------------

BEAM_SETS = _levels([tuple(range(1, 32, 2)), tuple(range(1, 30, 4)), (1, 9, 17, 25)])


@register("mc_beams_reducing", modality="lidar", suites=SUITE,
          severities={s: {"beams": len(r), "rings": r} for s, r in BEAM_SETS.items()},
          reference=f"{_REF}/lidar.py::reduce_LiDAR_beamsV2")
def mc_beams_reducing(frame: Frame, severity: int, rng: np.random.Generator) -> Frame:
    """Keep 16 / 8 / 4 beams: rings {1, 3, ..., 31} / {1, 5, ..., 29} / {1, 9, 17, 25} (ring channel
    when present, else elevation-estimated beams nearest to those HDL-32E rings, see ``keep_beams``)."""
    return keep_beams(frame, BEAM_SETS[severity])


POINTS_REMOVED_PCT = _levels([70, 80, 90])


@register("mc_points_reducing", modality="lidar", suites=SUITE,
          severities={s: {"removed_percent": p} for s, p in POINTS_REMOVED_PCT.items()},
          reference=f"{_REF}/lidar.py::simulate_missing_lidar_points, v0.0.2 levels")
def mc_points_reducing(frame: Frame, severity: int, rng: np.random.Generator) -> Frame:
    """Keep ``round(N (100 - p) / 100)`` uniformly random points, p = 70 / 80 / 90 % removed
    (the reference's torch ``randperm`` also shuffled the survivors; here they keep their order)."""
    n = len(frame.points)
    keep = round(n * (100 - POINTS_REMOVED_PCT[severity]) / 100)
    return with_points(frame, drop_random(frame.points, n - keep, rng))


MISALIGN = _levels([(0.2, 1.0), (0.4, 2.0), (0.6, 3.0)])

#: KITTI (x forward, y left) -> nuScenes LIDAR_TOP (x right, y forward): rotation of pi/2 about z,
#: the ``kitti_to_nu_lidar`` quaternion of the reference's ``utils/lidar_split.py``.
_X_FORWARD_TO_NUSCENES = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def _nuscenes_axes(frame: Frame) -> np.ndarray:
    """(3, 3) rotation from the frame's LiDAR axes to nuScenes LIDAR_TOP axes."""
    return _X_FORWARD_TO_NUSCENES if forward_axis(frame) == "x" else np.eye(3)


@register("mc_spatial_misalignment", modality="lidar", suites=SUITE,
          severities={s: {"probability": p, "angle_deg": a, "shift_m": (2.0, 0.0, 0.0)}
                      for s, (p, a) in MISALIGN.items()},
          reference=f"{_REF}/lidar.py::transform_points")
def mc_spatial_misalignment(frame: Frame, severity: int, rng: np.random.Generator) -> Frame:
    """With probability p = 0.2 / 0.4 / 0.6, rotate the points by theta = 1 / 2 / 3 deg about x, y and z
    (``R = Rx Ry Rz`` with the reference's sign conventions) and shift them 2 m along x, the
    reference's nuScenes LIDAR_TOP x (to the right); x-forward (KITTI) frames are mapped to those
    axes and back, so the shift is sideways there too. Boxes and calibration stay: the LiDAR is
    misaligned relative to the camera and the ground truth.
    """
    p, angle = MISALIGN[severity]
    if rng.random() >= p or len(frame.points) == 0:
        return with_points(frame, frame.points)
    c, s = np.cos(np.radians(angle)), np.sin(np.radians(angle))
    rx = np.array([[1, 0, 0], [0, c, s], [0, -s, c]])
    ry = np.array([[c, 0, -s], [0, 1, 0], [s, 0, c]])
    rz = np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]])
    to_nu = _nuscenes_axes(frame)
    transform = to_nu.T @ (rx @ ry @ rz) @ to_nu
    shift = to_nu.T @ np.array([2.0, 0.0, 0.0])
    out = frame.points.copy()
    out[:, :3] = frame.points[:, :3].astype(np.float64) @ transform.T + shift
    return with_points(frame, out)


# ----- camera-only -----------------------------------------------------------------------------------

BRIGHTNESS = _levels([0.5, 0.6, 0.7])


@register("mc_brightness", modality="camera", suites=SUITE,
          severities={s: {"hsv_value_delta": d} for s, d in BRIGHTNESS.items()},
          reference=f"{_REF}/img.py::brightness, v0.0.3 levels")
def mc_brightness(frame: Frame, severity: int, rng: np.random.Generator) -> Frame:
    """HSV value + 0.5 / 0.6 / 0.7 on every camera (``camera.brightness``)."""
    return map_images(frame, lambda img, g: brightness(img, BRIGHTNESS[severity]), rng)


DARK = _levels([(0.60, 250, 0.008), (0.40, 120, 0.018), (0.30, 50, 0.026)])


@register("mc_dark", modality="camera", suites=SUITE,
          severities={s: {"max_value": t, "poisson_peak": p, "gauss_sigma": g} for s, (t, p, g) in DARK.items()},
          reference=f"{_REF}/img.py::low_light + poisson_gaussian_noise")
def mc_dark(frame: Frame, severity: int, rng: np.random.Generator) -> Frame:
    """Low light: gamma-2 rescale to a maximum of 0.60 / 0.40 / 0.30, Poisson noise of peak
    10 x (25, 12, 5), Gaussian noise of sigma 0.1 x (0.08, 0.18, 0.26)."""
    return map_images(frame, lambda img, g: low_light(img, DARK[severity], g), rng)


MISSING_CAMERA = _levels([0.2, 0.4, 0.6])


@register("mc_missing_camera", modality="camera", suites=SUITE,
          severities={s: {"probability": p} for s, p in MISSING_CAMERA.items()},
          reference=f"{_REF}/img_converter.py missing camera")
def mc_missing_camera(frame: Frame, severity: int, rng: np.random.Generator) -> Frame:
    """Each camera independently (sorted names) becomes black with probability 0.2 / 0.4 / 0.6."""
    p = MISSING_CAMERA[severity]
    return map_images(frame, lambda img, g: np.zeros_like(img) if g.random() < p else img, rng)


# ----- both modalities ---------------------------------------------------------------------------------

MOTION = _levels([0.06, 0.10, 0.13])


@register("mc_motion_blur", modality="both", suites=SUITE,
          severities={s: {"s": v, "image_radius": 15, "image_sigma": 100 * v} for s, v in MOTION.items()},
          reference=f"{_REF}/lidar.py::pts_motion + img.py::img_motion_blur")
def mc_motion_blur(frame: Frame, severity: int, rng: np.random.Generator) -> Frame:
    """Motion blur, s = 0.06 / 0.10 / 0.13: points get ``motion_points``; images a linear motion blur
    of radius 15 px and Gaussian tap weights of sigma 100 s px at an angle ~ U(-45, 45) deg
    (``camera.linear_motion_blur``, the same kernel as the reference's ``imgmb``)."""
    s = MOTION[severity]
    lidar_rng, camera_rng = split_rng(rng)
    out = with_points(frame, motion_points(frame.points, s, lidar_rng))
    return map_images(out, lambda img, g: linear_motion_blur(img, (15, 100.0 * s), g), camera_rng)


SNOW = _levels([
    {"snowfall_mm_h": 0.5, "terminal_velocity_m_s": 1.2, "image_snow": (0.3, 5, 0.9, 7, 7, 0.9)},
    {"snowfall_mm_h": 2.5, "terminal_velocity_m_s": 1.6, "image_snow": (0.4, 4, 0.85, 8, 8, 0.85)},
    {"snowfall_mm_h": 1.5, "terminal_velocity_m_s": 0.4, "image_snow": (0.5, 3, 0.8, 10, 10, 0.8)},
])


@register("mc_snow", modality="both", suites=SUITE, severities=SNOW,
          reference=f"{_REF}/lidar.py (Hahner et al. CVPR 2022 LiDAR snow) + img.py::snow")
def mc_snow(frame: Frame, severity: int, rng: np.random.Generator) -> Frame:
    """Snowfall (0.5 mm/h, 1.2 m/s) / (2.5, 1.6) / (1.5, 0.4).

    **Deviations.** LiDAR: the reference renders snowflakes with Hahner et al.'s LiDAR_snow_sim, which
    needs nuScenes lidarseg ground labels and particle files; here LISA in Marshall-Gunn mode
    (``bfr.corrupt.lisa``) at the equivalent rate ``lisa_snow_rate`` (0.42 / 1.56 / 3.75 mm/h), lost
    points dropped. Camera: imagecorruptions-style snow with the reference's layer tuples
    (``weather.snow_image``, layer std 0.3); the reference's 0.9 brightness factor after whitening is
    applied to the input instead (the whitening constant then differs by 0.05 (1 - blend), at most
    0.01 of full scale).
    """
    p = SNOW[severity]
    lidar_rng, camera_rng = split_rng(rng)
    rate = lisa_snow_rate(p["snowfall_mm_h"], p["terminal_velocity_m_s"])
    out = lisa_frame(frame, MARSHALL_GUNN, rate, lidar_rng)
    mean, zoom, threshold, radius, sigma, blend = p["image_snow"]
    params = (mean, 0.3, zoom, threshold, radius, sigma, blend)

    def snow_one(img: np.ndarray, g: np.random.Generator) -> np.ndarray:
        darker = (img.astype(np.float32) * np.float32(0.9)).astype(np.uint8)
        return snow_image(darker, params, g)

    return map_images(out, snow_one, camera_rng)


FOG = _levels([
    {"alpha": 0.02, "beta": 0.008, "noise_m": 10.0, "strength": 2.0, "haze_beta": 0.0005},
    {"alpha": 0.03, "beta": 0.008, "noise_m": 10.0, "strength": 3.0, "haze_beta": 0.001},
    {"alpha": 0.06, "beta": 0.05, "noise_m": 10.0, "strength": 4.0, "haze_beta": 0.002},
])


@register("mc_fog", modality="both", suites=SUITE, severities=FOG,
          reference=f"{_REF}/lidar.py::simulate_fog (Hahner et al. ICCV 2021) + img.py::fog")
def mc_fog(frame: Frame, severity: int, rng: np.random.Generator) -> Frame:
    """Fog (alpha, beta) = (0.02, 0.008) / (0.03, 0.008) / (0.06, 0.05), range noise 10 m; camera fog
    strength 2 / 3 / 4 with haze beta 0.0005 / 0.001 / 0.002 (``fog_image``).

    LiDAR via ``fog_model.simulate_fog`` with the reference's explicit backscatter beta: the model's
    ``beta / beta_0`` is matched by passing ``gamma = 1e-6 * (0.046 / MOR) / beta``. Deviation: the fog
    echo intensity is capped at 255 (the reference commented the cap out); intensities are scaled to
    0-255 inside the model and back (KITTI reflectance).
    """
    p = FOG[severity]
    lidar_rng, camera_rng = split_rng(rng)
    mor = np.log(20.0) / p["alpha"]
    gamma = GAMMA * (0.046 / mor) / p["beta"]
    points, _ = simulate_fog(frame.points, p["alpha"], lidar_rng, noise=p["noise_m"],
                             intensity_scale=255.0 / intensity_max(frame), gamma=gamma)
    out = with_points(frame, points)
    return map_images(out, lambda img, g: fog_image(img, p["strength"], p["haze_beta"], g), camera_rng)


TEMPORAL = _levels([0.2, 0.4, 0.6])
#: Corruptions that need the previous sample of a sequence (``frame.meta["prev_frame"]``).
NEEDS_PREVIOUS_FRAME = ("mc_temporal_misalignment",)


@register("mc_temporal_misalignment", modality="both", suites=SUITE,
          severities={s: {"probability": p} for s, p in TEMPORAL.items()},
          reference=f"{_REF} temporal misalignment (lidar_converter.py / img_converter.py)")
def mc_temporal_misalignment(frame: Frame, severity: int, rng: np.random.Generator) -> Frame:
    """With probability p = 0.2 / 0.4 / 0.6, the point cloud is replaced by the previous sample's, and,
    independently per camera (sorted names), each image by the previous sample's image.

    Needs the previous sample as a ``Frame`` in ``frame.meta["prev_frame"]`` (``None`` for the first
    sample of a scene: nothing is replaced, as in the reference). Boxes and calibration stay those of
    the current sample.
    """
    if "prev_frame" not in frame.meta:
        raise ValueError(
            f"frame {frame.frame_id}: mc_temporal_misalignment needs the previous sample in "
            "meta['prev_frame'] (a Frame, or None for the first sample of a scene)"
        )
    prev = frame.meta["prev_frame"]
    p = TEMPORAL[severity]
    lidar_rng, camera_rng = split_rng(rng)
    stale_lidar = lidar_rng.random() < p
    if prev is None:
        return with_points(frame, frame.points)
    images = {}
    for cam, img in sorted(frame.images.items()):
        stale = camera_rng.random() < p
        images[cam] = prev.images[cam] if stale and cam in prev.images else img
    return with_points(frame, prev.points if stale_lidar else frame.points).replace(images=images)
