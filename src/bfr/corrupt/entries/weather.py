"""Registered KITTI-C weather entries (snow, rain, fog, strong sunlight; thu-ml/3D_Corruptions_AD),
built from the primitives of :mod:`bfr.corrupt.weather`: each corrupts the points and every camera
image, from independent LiDAR and camera streams of the entry's generator."""
from __future__ import annotations

import logging

import numpy as np

from bfr.corrupt.camera import map_images
from bfr.corrupt.fog_model import simulate_fog
from bfr.corrupt.frames import front_camera, intensity_max, project, split_rng
from bfr.corrupt.lidar import add_noise, random_rows, with_points
from bfr.corrupt.lisa import MARSHALL_GUNN, MARSHALL_PALMER
from bfr.corrupt.registry import register
from bfr.corrupt.weather import fog_image, kittic_tone, lisa_frame, rain_image, snow_image, sun_flare
from bfr.data.frame import Frame


log = logging.getLogger(__name__)

SUITES = ("kitti-c", "nuscenes-c")
_REF = "thu-ml/3D_Corruptions_AD"

#: LISA rates (mm/h) of KITTI-C ``snow_sim`` and ``rain_sim`` (the reference list's 6th value is unused).
RATES = (0.20, 0.73, 1.5625, 3.125, 7.29)
#: imagecorruptions ``snow`` (mean, std, zoom, threshold, blur radius, blur sigma, blend).
SNOW_LAYER = (
    (0.1, 0.3, 3.0, 0.5, 10, 4, 0.8),
    (0.2, 0.3, 2.0, 0.5, 12, 4, 0.7),
    (0.55, 0.3, 4.0, 0.9, 12, 8, 0.7),
    (0.55, 0.3, 4.5, 0.85, 12, 8, 0.65),
    (0.55, 0.3, 2.5, 0.85, 12, 12, 0.55),
)
#: imgaug RainLayer density range per severity (KITTI-C ``ImageAddRain``).
RAIN_DENSITY = ((0.01, 0.06), (0.06, 0.10), (0.10, 0.15), (0.15, 0.20), (0.20, 0.25))
#: Hahner fog attenuation alpha (1/m) and the camera gray ratio (KITTI-C ``fog_sim`` / ``ImageAddFog``).
FOG_ALPHA = (0.005, 0.01, 0.02, 0.03, 0.06)
FOG_GRAY = (0.1, 0.2, 0.3, 0.4, 0.5)
#: imagecorruptions ``fog`` (strength, wibble decay) per severity.
FOG_FRACTAL = ((1.5, 2.0), (2.0, 2.0), (2.5, 1.7), (2.5, 1.5), (3.0, 1.4))
#: Strong sunlight: flare sigma (px), fusion LiDAR noise ratio (``ImagePointAddSun``), LiDAR-only glare
#: ratio (``scene_glare_noise``).
SUN_SIGMA = (30, 40, 50, 60, 70)
SUN_POINT_RATIO = (0.004, 0.008, 0.012, 0.016, 0.020)
GLARE_RATIO = (0.010, 0.020, 0.030, 0.040, 0.050)

SNOW_SEVERITIES = {s: {"rate_mm_h": RATES[s - 1], "model": "Marshall-Gunn", "image_snow": SNOW_LAYER[s - 1],
                       "gray": 0.3, "value": 0.7} for s in range(1, 6)}
RAIN_SEVERITIES = {s: {"rate_mm_h": RATES[s - 1], "model": "Marshall-Palmer",
                       "rain_density": RAIN_DENSITY[s - 1], "gray": 0.3, "value": 0.7} for s in range(1, 6)}
FOG_SEVERITIES = {s: {"alpha": FOG_ALPHA[s - 1], "gamma": 1e-6, "noise_m": 1.0,
                      "image_fog": FOG_FRACTAL[s - 1], "gray": FOG_GRAY[s - 1]} for s in range(1, 6)}
SUN_SEVERITIES = {s: {"flare_sigma_px": SUN_SIGMA[s - 1], "point_noise_ratio": SUN_POINT_RATIO[s - 1],
                      "point_noise_sigma_m": 3.0, "glare_ratio_lidar_only": GLARE_RATIO[s - 1]}
                  for s in range(1, 6)}


@register("snow", modality="both", suites=SUITES, severities=SNOW_SEVERITIES,
          reference=f"{_REF} snow_sim (LISA, Marshall-Gunn) + ImageAddSnow")
def snow(frame: Frame, severity: int, rng: np.random.Generator) -> Frame:
    """Snowfall at a water-equivalent rate R = 0.2 / 0.73 / 1.5625 / 3.125 / 7.29 mm/h.

    LiDAR: LISA in Marshall-Gunn mode (ice, n = 1.3031), see :mod:`bfr.corrupt.lisa`. Camera:
    imagecorruptions snow at the same severity, then gray 0.3 and value 0.7 (:func:`kittic_tone`).

    Deviations from the reference: LISA's lost points are dropped and its label / intensity-loss
    columns are not returned (docs/reference-implementations.md, 'LISA rain and snow: lost points are
    dropped'); the ice Mie table is computed here (the reference needed PyMieScatt and minutes); the
    Monte Carlo is vectorized (same law, tabulated); randomness comes from the frame's generator, not
    global numpy. As in the reference (same page, 'LISA: dim returns are lost at every rate'), a
    return weaker than the detection floor ``0.9 / 120^2`` is lost even at the lowest rate: every
    zero-reflectance point and dim far points (about 20 % of KITTI 000008) disappear at severity 1
    already.
    """
    p = SNOW_SEVERITIES[severity]
    lidar_rng, camera_rng = split_rng(rng)
    out = lisa_frame(frame, MARSHALL_GUNN, p["rate_mm_h"], lidar_rng)
    return map_images(
        out, lambda img, r: kittic_tone(snow_image(img, p["image_snow"], r), p["gray"], p["value"]), camera_rng
    )


@register("rain", modality="both", suites=SUITES, severities=RAIN_SEVERITIES,
          reference=f"{_REF} rain_sim (LISA, Marshall-Palmer) + ImageAddRain")
def rain(frame: Frame, severity: int, rng: np.random.Generator) -> Frame:
    """Rain at R = 0.2 / 0.73 / 1.5625 / 3.125 / 7.29 mm/h.

    LiDAR: LISA in Marshall-Palmer mode (water, n = 1.328): attenuation, range noise, particle
    returns, lost points. Camera: an imgaug-style rain layer (:func:`rain_image`), then gray 0.3
    and value 0.7.

    Deviations: LiDAR output is x, y, z, intensity (+ the input's extra channels) with lost points
    dropped, not LISA's N x 6 array with zero rows (docs/reference-implementations.md, 'LISA rain and
    snow: lost points are dropped'); the Monte Carlo is vectorized (same law, tabulated,
    :mod:`bfr.corrupt.lisa`); the camera layer is a re-implementation, not bit-identical to imgaug.
    As in the reference (same page, 'LISA: dim returns are lost at every rate'), returns weaker than
    the detection floor ``0.9 / 120^2`` (every zero-reflectance point, dim far points) are lost at
    every rate, about 20 % of KITTI 000008 at severity 1.
    """
    p = RAIN_SEVERITIES[severity]
    lidar_rng, camera_rng = split_rng(rng)
    out = lisa_frame(frame, MARSHALL_PALMER, p["rate_mm_h"], lidar_rng)
    return map_images(
        out, lambda img, r: kittic_tone(rain_image(img, p["rain_density"], r), p["gray"], p["value"]), camera_rng
    )


@register("fog", modality="both", suites=SUITES, severities=FOG_SEVERITIES,
          reference=f"{_REF} fog_sim (Hahner et al. ICCV 2021) + ImageAddFog")
def fog(frame: Frame, severity: int, rng: np.random.Generator) -> Frame:
    """Fog of attenuation alpha = 0.005 / 0.01 / 0.02 / 0.03 / 0.06 per metre.

    LiDAR: Hahner et al.'s hard + soft target model (:mod:`bfr.corrupt.fog_model`), gamma 1e-6,
    range noise 1 m (variant 'v1'); points move to their fog echo or lose intensity, none is
    removed. Camera: imagecorruptions fog at the same severity, then gray ratio 0.1 ... 0.5.

    Deviations (docs/reference-implementations.md, 'Fog: intensity scale', 'Fog: one soft-target
    table per severity', 'Fog: backscattering follows alpha'): KITTI reflectance is multiplied by
    255 before the model and divided after (the reference passed [0, 1] and turned almost every
    point into fog); every severity uses the soft-target table of its own alpha (computed here; the
    reference silently shared tables when some were missing); the range noise draws from the
    frame's generator (reference: a module-level ``default_rng(42)``); the fog backscattering
    beta = 0.046 / MOR follows each severity's alpha (the reference's ``ParameterSet`` applied the
    keyword alpha after deriving beta from its default alpha 0.06, so its beta was that of severity 5
    at every severity).
    """
    p = FOG_SEVERITIES[severity]
    lidar_rng, camera_rng = split_rng(rng)
    scale = intensity_max(frame)
    points, _ = simulate_fog(frame.points, p["alpha"], lidar_rng, noise=p["noise_m"],
                             intensity_scale=255.0 / scale, gamma=p["gamma"])
    out = with_points(frame, points)
    return map_images(out, lambda img, r: kittic_tone(fog_image(img, p["image_fog"], r), p["gray"], None),
                      camera_rng)


@register("strong_sunlight", modality="both", suites=SUITES, severities=SUN_SEVERITIES,
          reference=f"{_REF} ImagePointAddSun (fusion) / scene_glare_noise (LiDAR only)")
def strong_sunlight(frame: Frame, severity: int, rng: np.random.Generator) -> Frame:
    """Sun glare: a flare of sigma 30 ... 70 px in the front camera, and on LiDAR the points
    under the sun disc removed and N(0, 3^2) added to x, y, z of 0.4 ... 2.0 % of the rest.

    The points removed are those whose projection into the front camera lies within the sun
    radius of the sun centre and in front of the camera (depth >= 0). Other cameras are untouched.
    Points of a frame without camera or without calibration get the reference's LiDAR-only
    variant (``scene_glare_noise``): N(0, 2^2) on x, y, z and intensity of 1 ... 5 % of the points
    (the camera, if any, still gets the flare).

    Deviations (docs/reference-implementations.md, 'Strong sunlight: the flare is rendered'): the
    reference's flare raised on numpy >= 1.24 inside ``try/except: pass``, leaving the image unchanged
    and removing no point; here the flare and the removal happen.
    The sun's random draws come from the frame's camera stream.
    """
    p = SUN_SEVERITIES[severity]
    lidar_rng, camera_rng = split_rng(rng)
    points = frame.points
    camera = front_camera(frame)
    if camera is None:
        return with_points(frame, _glare_lidar_only(points, p["glare_ratio_lidar_only"], lidar_rng))
    image, centre, radius = sun_flare(frame.images[camera], p["flare_sigma_px"], camera_rng)
    out = frame.replace(images={**frame.images, camera: image})
    if frame.calib is None:  # the sun cannot be placed in the point cloud
        return with_points(out, _glare_lidar_only(points, p["glare_ratio_lidar_only"], lidar_rng))
    uv, depth = project(frame, camera, points)
    under_sun = (depth >= 0) & (np.linalg.norm(uv - centre, axis=1) < radius)
    kept = points[~under_sun]
    rows = random_rows(lidar_rng, len(kept), int(p["point_noise_ratio"] * len(kept)))
    kept = add_noise(kept, rows, lidar_rng.normal(0.0, p["point_noise_sigma_m"], size=(len(rows), 3)))
    log.debug("strong_sunlight %s: %d points under the sun removed", frame.frame_id, int(under_sun.sum()))
    return with_points(out, kept)


def _glare_lidar_only(points: np.ndarray, ratio: float, rng: np.random.Generator) -> np.ndarray:
    """KITTI-C ``scene_glare_noise``: N(0, 2^2) on x, y, z and intensity of ``ratio`` of the points."""
    rows = random_rows(rng, len(points), int(ratio * len(points)))
    width = min(points.shape[1], 4)
    return add_noise(points, rows, rng.normal(0.0, 2.0, size=(len(rows), width)))
