"""KITTI-C weather: snow, rain, fog and strong sunlight, on both modalities (thu-ml/3D_Corruptions_AD
``LiDAR_corruptions.py`` ``snow_sim`` / ``rain_sim`` / ``fog_sim`` / ``scene_glare_noise`` and
``Camera_corruptions.py`` ``ImageAddSnow`` / ``ImageAddRain`` / ``ImageAddFog`` / ``ImagePointAddSun``).

Each entry corrupts the LiDAR points and every camera image of a frame. The registry's generator
is split (``rng.spawn(2)``) into one stream for the points and one for the images, so the image
realization does not depend on the point cloud and vice versa. Calibration, boxes and labels are
shared with the input frame, untouched.

LiDAR physics lives in :mod:`bfr.corrupt.lisa` (rain, snow), :mod:`bfr.corrupt.fog_model` (fog)
and :mod:`bfr.corrupt.mie`. Camera parts re-implement, from their published behaviour:
imagecorruptions ``snow`` and ``fog`` (Michaelis et al. 2019, bethgelab/imagecorruptions), imgaug
0.4.0 ``RainLayer`` (Jung et al., imgaug), Automold ``add_sun_flare`` (Saxena, "Automold", 2018) as
modified by KITTI-C, and KITTI-C's gray / value post-processing. Intensity scale: KITTI reflectance
is in [0, 1], nuScenes intensity in 0-255 (``frame.meta["dataset"] == "nuscenes"``).

The registered entries built from these primitives are in :mod:`bfr.corrupt.entries.weather`.
"""
from __future__ import annotations

import numpy as np
from PIL import Image

from bfr.corrupt.camera import line_kernel, to_uint8, to_unit
from bfr.corrupt.frames import intensity_max
from bfr.corrupt.lidar import with_points
from bfr.corrupt.lisa import LOST, ParticleModel, lisa
from bfr.data.frame import Frame


# ----- shared helpers ---------------------------------------------------------------------------


def kittic_tone(image: np.ndarray, gray: float, value: float | None) -> np.ndarray:
    """KITTI-C's weather post-processing of a uint8 image (the gray and HSV-value steps of
    ``ImageAddSnow`` / ``ImageAddRain``).

    ``img = uint8(gray * 128 + (1 - gray) * img)``; then, if ``value`` is given, the HSV value is
    rescaled to ``V / max(V) * 256 * value``. At fixed hue and saturation RGB is proportional to V,
    so the rescale multiplies RGB by ``256 * value / max(V)`` (exact, without the reference's
    8-bit HSV round trip).
    """
    x = (np.float32(gray * 128.0) + np.float32(1.0 - gray) * image.astype(np.float32)).astype(np.uint8)
    if value is None:
        return x
    v_max = float(x.max())
    if v_max == 0:
        return x
    return np.clip(x.astype(np.float32) * np.float32(256.0 * value / v_max), 0, 255).astype(np.uint8)


def _resize(plane: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Bicubic resize of a float (h, w) plane to ``shape`` (H, W)."""
    img = Image.fromarray(np.ascontiguousarray(plane, dtype=np.float32))
    return np.asarray(img.resize((shape[1], shape[0]), Image.BICUBIC), dtype=np.float32)


def _zoom_bilinear(plane: np.ndarray, zoom: float) -> np.ndarray:
    """``scipy.ndimage.zoom(plane, zoom, order=1)`` (corner-aligned bilinear) via torch, float32."""
    import torch  # here, not at the top: reading and corrupting frames does not need torch otherwise

    h, w = plane.shape
    size = (int(round(h * zoom)), int(round(w * zoom)))
    with torch.no_grad():
        t = torch.nn.functional.interpolate(torch.from_numpy(plane)[None, None], size=size,
                                            mode="bilinear", align_corners=True)
    return t[0, 0].numpy()


def _line_blur(plane: np.ndarray, kernel: np.ndarray) -> np.ndarray:
    """Correlate a float32 (H, W) plane with a sparse (2k+1, 2k+1) line kernel, replicated border
    (as imagecorruptions' shift-and-add ``_motion_blur``): the kernel's few taps (2 radius + 1) are
    summed as shifted copies of the plane."""
    k = kernel.shape[0] // 2
    h, w = plane.shape
    padded = np.pad(plane, k, mode="edge")
    out = np.zeros_like(plane)
    for i, j in np.argwhere(kernel != 0):
        out += np.float32(kernel[i, j]) * padded[i : i + h, j : j + w]
    return out


def lisa_frame(frame: Frame, model: ParticleModel, rate: float, rng: np.random.Generator) -> Frame:
    """``frame`` with LISA applied to its points; lost points are dropped
    (docs/reference-implementations.md, 'LISA rain and snow: lost points are dropped')."""
    scale = intensity_max(frame)
    points, labels = lisa(frame.points, rate, model, rng, intensity_scale=1.0 / scale)
    return with_points(frame, points[labels != LOST])


# ----- snow ---------------------------------------------------------------------------------------


def snow_image(image: np.ndarray, params: tuple, rng: np.random.Generator) -> np.ndarray:
    """imagecorruptions ``snow`` with ``params = (mean, std, zoom, threshold, radius, sigma, blend)``.

    A normal(mean, std) layer, zoomed about its centre (drawn directly at the crop size
    ``ceil(H / zoom) x ceil(W / zoom)`` and upsampled, order 1), thresholded, clipped to [0, 1],
    motion-blurred (one-sided line kernel, angle ~ U(-135, -45) degrees, replicated border) and quantized
    to 8 bits;
    the image is whitened ``x <- b x + (1 - b) max(x, 1.5 gray + 0.5)`` and the layer plus the
    layer rotated by 180 degrees is added.
    """
    mean, std, zoom, threshold, radius, sigma, blend = params
    x = to_unit(image)
    h, w = x.shape[:2]
    ch, cw = int(np.ceil(h / zoom)), int(np.ceil(w / zoom))
    layer = rng.normal(mean, std, size=(ch, cw)).astype(np.float32)
    layer = _zoom_bilinear(layer, zoom)
    top, left = (layer.shape[0] - h) // 2, (layer.shape[1] - w) // 2
    layer = layer[top : top + h, left : left + w]
    layer = np.clip(np.where(layer < threshold, 0.0, layer), 0.0, 1.0)
    kernel = line_kernel(int(radius), float(sigma), rng.uniform(-135.0, -45.0))
    layer = _line_blur(layer, kernel)
    layer = (np.round(np.clip(layer, 0, 1) * 255.0) / 255.0).astype(np.float32)[..., None]
    gray = x @ np.array([0.299, 0.587, 0.114], dtype=np.float32)
    x = blend * x + (1 - blend) * np.maximum(x, gray[..., None] * 1.5 + 0.5)
    return to_uint8(x + layer + layer[::-1, ::-1])


# ----- rain ---------------------------------------------------------------------------------------


def streak_blur(plane: np.ndarray, length: int, angle_deg: float) -> np.ndarray:
    """imgaug ``MotionBlur(k=length, angle, direction=1)`` of a float (H, W) plane: a centred line of
    ``length`` taps tilted by ``angle_deg`` from the vertical, weights falling linearly from 1 at
    the upper end to 0 at the lower end, normalized (sum ``length / 2``). Zero border.

    Rows are sheared by ``round(y tan(angle))`` so that the line becomes a column; the ramp-weighted
    window sums come from two running sums (of ``s_j`` and ``j s_j``) along it; rows are sheared back.
    O(H W) for any length.
    """
    h, w = plane.shape
    shift = np.round(np.arange(h) * np.tan(np.radians(angle_deg))).astype(np.intp)
    shift -= shift.min()
    width = w + int(shift.max())
    # flat index of pixel (y, x) in the sheared (h + 1, width) array, whose row 0 stays zero
    flat = ((np.arange(1, h + 1) * width + shift)[:, None] + np.arange(w)[None, :]).ravel()
    sheared = np.zeros((h + 1) * width)
    sheared[flat] = plane.ravel()
    sheared = sheared.reshape(h + 1, width)
    rows = np.arange(h + 1, dtype=np.float64)[:, None]  # row j of the plane is row j + 1 here
    s0 = np.cumsum(sheared, axis=0)
    s1 = np.cumsum(sheared * rows, axis=0)
    c = length // 2
    y = np.arange(1, h + 1)
    lo = np.clip(y - c - 1, 0, h)  # window of taps i = 0 .. length-1 at rows y - c + i
    hi = np.clip(y - c + length - 1, 0, h)
    ramp = 1.0 + (y - c) / (length - 1.0)  # weight of tap i = ramp - (row of tap) / (length - 1)
    window = ramp[:, None] * (s0[hi] - s0[lo]) - (s1[hi] - s1[lo]) / (length - 1.0)
    return (window.ravel()[flat - width] / (length / 2.0)).astype(np.float32).reshape(h, w)


def rain_image(image: np.ndarray, density_range: tuple[float, float], rng: np.random.Generator) -> np.ndarray:
    """One imgaug ``RainLayer`` with the parameters of KITTI-C's ``ImageAddRain``.

    Per image: density ~ U(density_range), density uniformity ~ U(0.8, 1), drop size ~ U(0.4, 0.6),
    angle ~ U(-15, 15) degrees from vertical, speed ~ U(0.04, 0.2). Salt noise (values 128-255) at
    the drop resolution ``(1 - drop_size) * (H, W)``, gated by a bicubically upsampled 8 x 8
    Beta(1, 1 - uniformity) field, upsampled bicubically and motion-blurred along the fall
    direction over ``speed * max(H, W)`` pixels (:func:`streak_blur`); the drops blend the image
    toward a drop gray level with weight ``min(1.3 * layer / 255, 1)``. As in imgaug's rain layer
    there is no Gaussian blur (its blur fraction is drawn but unused, so it is not drawn here) and
    drop_size_uniformity is unused. The drop gray level is imgaug's pseudo-random one
    (:func:`rain_drop_gray`): 240 unless the first image row holds almost no rain.
    """
    h, w = image.shape[:2]
    density = rng.uniform(*density_range)
    uniformity = rng.uniform(0.8, 1.0)
    drop_size = rng.uniform(0.4, 0.6)
    angle = rng.uniform(-15.0, 15.0)
    speed = rng.uniform(0.04, 0.20)
    scale = 1.0 - drop_size
    hd, wd = max(int(h * scale), 1), max(int(w * scale), 1)
    salt = rng.random((hd, wd)) < density
    noise = np.zeros((hd, wd), dtype=np.float32)
    noise[salt] = 255.0 * (0.5 + np.abs(rng.beta(0.5, 0.5, int(salt.sum())) - 0.5))  # bright salt
    gate = rng.beta(1.0, max(1.0 - uniformity, 1e-3), size=(8, 8)).astype(np.float32)
    noise = np.floor(noise * np.clip(_resize(gate, (hd, wd)), 0.0, 1.0))  # imgaug keeps it uint8
    noise = np.clip(_resize(noise, (h, w)), 0.0, 255.0)
    length = int(speed * max(h, w))
    if length > 1:
        noise = streak_blur(noise, max(length, 3), angle)
    alpha = np.clip(1.3 * noise / 255.0, 0.0, 1.0)[..., None].astype(np.float32)
    drop_gray = np.float32(rain_drop_gray(noise) / 255.0)
    return to_uint8((1 - alpha) * to_unit(image) + alpha * drop_gray)


def rain_drop_gray(layer: np.ndarray) -> float:
    """The gray level (0-255) imgaug 0.4.0's ``RainLayer`` blends its drops toward, from the blurred
    drop layer (H, W) in 0-255: with ``s`` the sum of the first 1000 values of the layer repeated
    over 3 channels (s = 1 if it is 0), ``110 + (240 - 110) mod s``. That is 240 whenever s > 130,
    i.e. on any image whose first row has a little rain; the level is a function of the layer
    rather than a separate random draw."""
    first = np.repeat(np.asarray(layer, dtype=np.float64).ravel()[:334], 3)[:1000]
    total = float(first.sum())
    return 110.0 + (240.0 - 110.0) % (total if total > 0 else 1.0)


# ----- fog ----------------------------------------------------------------------------------------

_FRACTAL_MARGIN = 64  # px; the fine levels (step <= 32) move information at most 62 px
_FINE_STEP = 32  # levels of this step and finer run on the cropped window only


def plasma_fractal(shape: tuple[int, int], decay: float, rng: np.random.Generator) -> np.ndarray:
    """Diamond-square plasma fractal (Fournier, Fussell & Carpenter, CACM 1982) as imagecorruptions
    draws it: a periodic map of side ``2^k >= max(shape)``, corner value 0, each new point the
    mean of its 4 neighbours plus ``wibble * U(-wibble, wibble)``, ``wibble = 100`` divided by
    ``decay`` per level; normalized by the map's minimum and maximum and cropped to ``shape``.

    Levels of step > 32 are drawn on the whole map, the finer ones only on the crop plus a 64 px
    margin (exact there: the levels of step 32 ... 2 reach 62 px in all). The normalization uses
    the extremes of the whole map's points on the 32 px grid and of the finished window; the
    pixels not drawn could exceed them only by the fine levels' noise (about 1 % of the range for
    decay 1.4, less for larger decays), so the result is clipped to [0, 1]. Deviation: that
    approximation of the whole-map extremes, and a different random stream.
    """
    h, w = shape
    size = 1 << int(np.ceil(np.log2(max(h, w, 2))))
    a = np.zeros((size, size), dtype=np.float64)
    wibble, step = 100.0, size
    m = 0
    lo, hi = np.inf, -np.inf
    if size > 4 * _FRACTAL_MARGIN:
        while step > _FINE_STEP:
            _diamond_square_level(a, step, wibble, rng)
            step, wibble = step // 2, wibble / decay
        grid = a[::step, ::step]  # every point drawn so far
        lo, hi = grid.min(), grid.max()
        m = _FRACTAL_MARGIN
        n_rows, n_cols = (-(-(n + 2 * m) // _FINE_STEP) * _FINE_STEP for n in (h, w))
        a = a[np.ix_(np.arange(-m, n_rows - m) % size, np.arange(-m, n_cols - m) % size)]
    while step >= 2:
        _diamond_square_level(a, step, wibble, rng)
        step, wibble = step // 2, wibble / decay
    lo, hi = min(lo, a.min()), max(hi, a.max())
    out = a[m : m + h, m : m + w]
    if hi <= lo:
        return np.zeros((h, w), dtype=np.float32)
    return np.clip((out - lo) / (hi - lo), 0.0, 1.0).astype(np.float32)


def _diamond_square_level(a: np.ndarray, step: int, wibble: float, rng: np.random.Generator) -> None:
    """One diamond-square level in place on ``a`` (both sides multiples of ``step``), whose points
    on the ``step`` grid are set; neighbours are periodic (``np.roll``)."""
    half = step // 2
    amp = wibble * wibble
    corners = a[0::step, 0::step]
    s = corners + np.roll(corners, -1, 0)
    s = s + np.roll(s, -1, 1)
    a[half::step, half::step] = s / 4.0 + rng.uniform(-amp, amp, size=s.shape)
    centres = a[half::step, half::step]
    # edge midpoints on corner rows: corners left / right, centres above / below
    ring = corners + np.roll(corners, -1, 1) + centres + np.roll(centres, 1, 0)
    a[0::step, half::step] = ring / 4.0 + rng.uniform(-amp, amp, size=s.shape)
    # edge midpoints on corner columns: corners above / below, centres left / right
    ring = corners + np.roll(corners, -1, 0) + centres + np.roll(centres, 1, 1)
    a[half::step, 0::step] = ring / 4.0 + rng.uniform(-amp, amp, size=s.shape)


def fog_image(image: np.ndarray, params: tuple[float, float], rng: np.random.Generator) -> np.ndarray:
    """imagecorruptions ``fog``: ``clip((x + c0 * fractal) * max(x) / (max(x) + c0))`` with
    ``params = (c0, wibble decay)``, ``x`` in [0, 1]."""
    strength, decay = params
    x = to_unit(image)
    peak = float(x.max())
    x = x + np.float32(strength) * plasma_fractal(x.shape[:2], decay, rng)[..., None]
    return to_uint8(x * np.float32(peak / (peak + strength)))


# ----- strong sunlight ------------------------------------------------------------------------------


def _gaussian_blob(u: np.ndarray, v: np.ndarray, cu: float, cv: float, sigma: float) -> np.ndarray:
    """(H, W) float32 ``exp(-((u - cu)^2 + (v - cv)^2) / (2 sigma^2))`` as an outer product."""
    gu = np.exp(-((u - cu) ** 2) / (2.0 * sigma**2)).astype(np.float32)
    gv = np.exp(-((v - cv) ** 2) / (2.0 * sigma**2)).astype(np.float32)
    return gv[:, None] * gu[None, :]


def _brighter(image: np.ndarray, flared: np.ndarray) -> np.ndarray:
    """Automold's "only brighter": ``flared`` (float, 0-255) cast to uint8 where its HLS lightness
    exceeds that of the uint8 ``image``, ``image`` elsewhere."""
    flared = np.clip(flared, 0, 255).astype(np.uint8)

    def lightness2(a: np.ndarray) -> np.ndarray:  # twice the HLS lightness, max + min
        r, g, b = a[..., 0], a[..., 1], a[..., 2]
        return np.maximum(np.maximum(r, g), b).astype(np.int16) + np.minimum(np.minimum(r, g), b)

    return np.where((lightness2(flared) > lightness2(image))[..., None], flared, image)


def sun_flare(image: np.ndarray, sigma: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, float]:
    """Automold ``add_sun_flare`` as KITTI-C's ``ImagePointAddSun`` configures it: one secondary flare
    and a white Gaussian main flare of standard deviation ``sigma`` px.

    Sun centre ``(u, v) ~ (U(0.25, 0.75) W, U(0.30, 0.45) H)``. The secondary flare sits at a
    random point (10 px steps of u) of the line from the sun through the image centre: radius
    ~ randint(1, H/15), colour ~ randint(205, 255) per channel, opacity ~ U(0.2, 0.5), blended
    with weight ``opacity * min(4 exp(-d^2 / 2 r^2), 1)`` ("finetune 4"). Main flare: blend toward
    white with weight ``min(1.5 exp(-d^2 / 2 sigma^2), 1)``. After each flare a pixel is only
    replaced where its HLS lightness grows.

    Returns:
        ``(image, centre_uv (2,), sun_radius_px)``: the flared image, the sun centre and half
        the horizontal extent of the main-flare mask (weight > 0.8, i.e. about 1.12 sigma).
    """
    h, w = image.shape[:2]
    u0, v0 = rng.uniform(0.25, 0.75) * w, rng.uniform(0.30, 0.45) * h
    u = np.arange(w, dtype=np.float32)
    v = np.arange(h, dtype=np.float32)
    x = to_unit(image) * np.float32(255.0)
    # secondary flare on the sun -> image-centre line
    du, dv = w / 2.0 - u0, h / 2.0 - v0
    slope = dv / du if du != 0 else 0.0
    us = np.arange(0, w, 10, dtype=np.float64)
    vs = v0 + (us - u0) * slope
    inside = (vs >= 0) & (vs < h)
    out = image
    if inside.any():
        n_line = int(inside.sum())
        pick = rng.integers(0, n_line - 1) if n_line > 1 else 0
        cu, cv = us[inside][pick], vs[inside][pick]
        radius = rng.integers(1, max(int(h / 15), 2))
        colour = rng.integers(205, 255, size=3).astype(np.float32)
        opacity = np.float32(rng.uniform(0.2, 0.5))
        weight = opacity * np.minimum(np.float32(4.0) * _gaussian_blob(u, v, cu, cv, float(radius)), 1.0)
        out = _brighter(out, (1 - weight[..., None]) * x + weight[..., None] * colour)
        x = out.astype(np.float32)
    main = np.minimum(np.float32(1.5) * _gaussian_blob(u, v, u0, v0, sigma), np.float32(1.0))[..., None]
    out = _brighter(out, (1 - main) * x + main * np.float32(255.0))
    mask_cols = np.flatnonzero((main[..., 0] > 0.8).any(axis=0))
    sun_radius = (mask_cols[-1] - mask_cols[0] + 1) / 2.0 if mask_cols.size else 0.0
    return out, np.array([u0, v0]), float(sun_radius)
