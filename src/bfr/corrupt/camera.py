"""Camera corruptions: KITTI-C image noise and motion blur, nuScenes-R view drop and lens occlusion,
and the imagecorruptions families of the training image mix.

Every image function here takes an ``(H, W, 3)`` uint8 RGB image and returns a new ``(H, W, 3)``
uint8 image; the input is never written. Randomness comes only from the ``numpy.random.Generator``
passed in. Registry entries (``fn(frame, severity, rng) -> Frame``) apply the image function to
every camera of the frame in sorted camera-name order, drawing from one generator, and leave the
points, calibration and boxes untouched (shared, not copied).

Sources (re-implemented from their published behaviour; no code copied):

* imagecorruptions (Michaelis et al., "Benchmarking Robustness in Object Detection", 2019, after
  Hendrycks & Dietterich, ICLR 2019; bethgelab/imagecorruptions ``corruptions.py``): formulas and
  severity tables of gaussian / shot / impulse noise, defocus / glass / motion / zoom blur,
  brightness, contrast, pixelate, JPEG. Like the reference ``corrupt()``, the float result in
  [0, 255] is cast to uint8 by truncation.
* KITTI-C ``Camera_corruptions.py`` (Dong et al., CVPR 2023; thu-ml/3D_Corruptions_AD).
* nuScenes-R (Yu et al., 2023; kcyu2014/lidar-camera-robust-benchmark) and MetaBEV (Ge et al., 2023).

The registered entries built from these primitives are in :mod:`bfr.corrupt.entries.camera`.
"""
from __future__ import annotations

import functools
import io
import os
from concurrent.futures import ThreadPoolExecutor
from typing import Callable

import numpy as np
import scipy.fft
import scipy.ndimage as ndi
from PIL import Image

from bfr.data import Frame


ImageFn = Callable[[np.ndarray, np.random.Generator], np.ndarray]

#: nuScenes camera order of view drop: front first, then front sides, back sides, back
#: (docs/reference-implementations.md, 'View drop: a fixed order, front first').
VIEW_DROP_ORDER = ("CAM_FRONT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT",
                   "CAM_BACK_RIGHT", "CAM_BACK")


# --------------------------------------------------------------------------------------------
# helpers


def check_image(image: np.ndarray, where: str = "") -> None:
    """Raise ``ValueError`` unless ``image`` is an (H, W, 3) uint8 array (``where`` starts the message)."""
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        got = f"{image.dtype} array of shape {image.shape}" if isinstance(image, np.ndarray) else type(image).__name__
        raise ValueError(f"{where}camera corruption expects an (H, W, 3) uint8 image, got {got}")


def to_unit(image: np.ndarray) -> np.ndarray:
    """uint8 (H, W, 3) -> float32 in [0, 1]."""
    check_image(image)
    return image.astype(np.float32) / np.float32(255.0)


def to_uint8(x: np.ndarray) -> np.ndarray:
    """float in [0, 1] (any range: clipped) -> uint8 by truncation of x*255, as imagecorruptions."""
    return (np.clip(x, 0.0, 1.0) * np.float32(255.0)).astype(np.uint8)


def map_images(frame: Frame, image_fn: ImageFn, rng: np.random.Generator,
               cameras: list[str] | None = None) -> Frame:
    """Apply ``image_fn(image, rng)`` to each camera (sorted names, or ``cameras``) of ``frame``."""
    images = dict(frame.images)
    for cam in sorted(images) if cameras is None else cameras:
        check_image(images[cam], f"frame {frame.frame_id}, camera {cam!r}: ")
        images[cam] = image_fn(images[cam], rng)
    return frame.replace(images=images)


def _filter_image(image: np.ndarray, kernel: np.ndarray, pad_mode: str) -> np.ndarray:
    """Correlate each channel of ``image`` (H, W, 3) uint8 with ``kernel`` (kh, kw), odd sizes, by
    FFT; clip and truncate to uint8.

    ``pad_mode`` is a ``numpy.pad`` mode for the border ("reflect" = OpenCV BORDER_REFLECT_101,
    "edge" = replicate).
    """
    check_image(image)
    kh, kw = kernel.shape
    x = image.astype(np.float32)
    padded = np.pad(x, ((kh // 2, kh // 2), (kw // 2, kw // 2), (0, 0)), mode=pad_mode)
    flipped = kernel[::-1, ::-1].astype(np.float32)[:, :, None]
    size = [scipy.fft.next_fast_len(n, real=True) for n in padded.shape[:2]]
    out = scipy.fft.irfftn(
        scipy.fft.rfftn(padded, s=size, axes=(0, 1)) * scipy.fft.rfftn(flipped, s=size, axes=(0, 1)),
        s=size, axes=(0, 1))
    out = out[kh - 1:kh - 1 + x.shape[0], kw - 1:kw - 1 + x.shape[1]]
    # drop the FFT round-off (~1e-4 grey levels) so flat regions stay flat under the truncation
    return np.clip(np.round(out, 2), 0, 255).astype(np.uint8)


def _gaussian(x: np.ndarray, sigma: float) -> np.ndarray:
    """scikit-image ``filters.gaussian`` per channel: nearest border, truncate 4 sigma."""
    return ndi.gaussian_filter(x, sigma=(sigma, sigma, 0), mode="nearest", truncate=4.0)


# --------------------------------------------------------------------------------------------
# noise


def gaussian_noise(image: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """x/255 + N(0, sigma^2), clipped (imagecorruptions ``gaussian_noise``; KITTI-C Gaussian (C))."""
    x = to_unit(image)
    return to_uint8(x + rng.standard_normal(x.shape, dtype=np.float32) * np.float32(sigma))


def uniform_noise(image: np.ndarray, half_width: float, rng: np.random.Generator) -> np.ndarray:
    """x/255 + U(-c, c), clipped (KITTI-C ``Camera_corruptions.py`` ``ImageAddUniformNoise``)."""
    x = to_unit(image)
    noise = rng.random(x.shape, dtype=np.float32) * np.float32(2 * half_width) - np.float32(half_width)
    return to_uint8(x + noise)


def impulse_noise(image: np.ndarray, amount: float, rng: np.random.Generator) -> np.ndarray:
    """Salt and pepper on each channel value independently: a fraction ``amount`` of the values
    becomes 0 or 1 with equal odds (scikit-image ``random_noise(mode='s&p')`` as used by
    imagecorruptions ``impulse_noise``)."""
    x = to_unit(image)
    flip = rng.random(x.shape, dtype=np.float32) < amount
    salt = rng.random(x.shape, dtype=np.float32) < 0.5
    x[flip] = salt[flip].astype(np.float32)
    return to_uint8(x)


_GUIDE_BUCKETS = 64


@functools.lru_cache(maxsize=8)
def _poisson_tables(scale: float) -> tuple[np.ndarray, np.ndarray]:
    """For the 256 grey levels v, lambda_v = (v/255) * scale: the Poisson CDF over k = 0..K
    (256, K+1), ending at exactly 1, and a guide table (256, 64): the smallest k whose CDF
    reaches j/64 (Chen & Asau 1974 guide tables for inverse-CDF sampling)."""
    from scipy.stats import poisson

    lam = (np.arange(256, dtype=np.float32) / np.float32(255.0) * np.float32(scale)).astype(np.float64)
    k = np.arange(int(np.ceil(lam.max() + 12 * np.sqrt(lam.max()) + 20)) + 1)
    cdf = poisson.cdf(k[None, :], lam[:, None])
    cdf[:, -1] = 1.0
    levels = np.arange(_GUIDE_BUCKETS) / _GUIDE_BUCKETS
    guide = (cdf[:, :, None] < levels[None, None, :]).sum(axis=1)
    return cdf, guide


def shot_noise(image: np.ndarray, scale: float, rng: np.random.Generator) -> np.ndarray:
    """Poisson(x*scale)/scale (imagecorruptions ``shot_noise``).

    The Poisson counts are drawn by exact inverse-CDF sampling with guide tables over the 256
    possible rates of a uint8 image (a few vectorized steps instead of numpy's per-value
    rejection sampler; same distribution, another realization than ``Generator.poisson``).
    """
    check_image(image)
    cdf, guide = _poisson_tables(float(scale))
    v = image.reshape(-1)
    u = rng.random(v.size)
    k = guide[v, (u * _GUIDE_BUCKETS).astype(np.intp)]
    todo = np.flatnonzero(cdf[v, k] < u)
    while todo.size:  # walk up from the guide's start to the smallest k with CDF(k) >= u
        k[todo] += 1
        todo = todo[cdf[v[todo], k[todo]] < u[todo]]
    return to_uint8((k.astype(np.float32) / np.float32(scale)).reshape(image.shape))


# --------------------------------------------------------------------------------------------
# blur


def defocus_blur(image: np.ndarray, params: tuple[float, float], rng=None) -> np.ndarray:
    """Aliased disc kernel of ``radius``, itself smoothed by a 3x3 (radius <= 8) or 5x5 Gaussian of
    sigma ``alias_blur``, correlated with each channel, reflect-101 border (imagecorruptions)."""
    radius, alias_blur = params
    half = max(8, int(radius))
    ax = np.arange(-half, half + 1, dtype=np.float64)
    disk = ((ax[:, None] ** 2 + ax[None, :] ** 2) <= radius ** 2).astype(np.float64)
    disk /= disk.sum()
    ksize = 3 if radius <= 8 else 5
    g = np.exp(-((np.arange(ksize) - (ksize - 1) / 2) ** 2) / (2 * alias_blur ** 2))
    g /= g.sum()
    kernel = ndi.convolve1d(ndi.convolve1d(disk, g, axis=0, mode="mirror"), g, axis=1, mode="mirror")
    return _filter_image(image, kernel, "reflect")


def _disjoint_swap_classes(height: int, width: int, max_delta: int) -> list[np.ndarray]:
    """Flat pixel indices of the scan range split into lattice classes of step 2*max_delta+1:
    the swaps of one class never touch each other (sources and targets all distinct)."""
    step = 2 * max_delta + 1
    rows = np.arange(max_delta + 1, height - max_delta + 1)  # the reference's scan range
    cols = np.arange(max_delta + 1, width - max_delta + 1)
    return [(rows[r0::step, None] * width + cols[None, c0::step]).ravel()
            for r0 in range(step) for c0 in range(step) if rows[r0::step].size and cols[c0::step].size]


def local_shuffle(x: np.ndarray, max_delta: int, iterations: int, rng: np.random.Generator) -> np.ndarray:
    """Swap each pixel of the scan range with a random neighbour, ``iterations`` times; a copy.

    The scan range is rows max_delta+1 .. H-max_delta and the same for columns (0-based); pixel
    (h, w) swaps with (h+dy, w+dx), dx, dy uniform integers in [-max_delta, max_delta) (the
    reference's ``randint`` high end is exclusive). Deviation from imagecorruptions: the reference
    visits the pixels one by one in reverse raster order (a serial loop); here they are split into
    (2*max_delta+1)^2 lattice classes whose swaps cannot touch each other, and each class swaps at
    once. The result is still a permutation of local pixels with the same displacement law; only
    the visiting order (hence the realization) differs.
    """
    h, w = x.shape[:2]
    # pack each pixel's channels into one uint32 (3 x uint8 + a zero byte), so a swap moves a pixel
    packed = np.zeros((h, w, 4), np.uint8)
    packed[:, :, :x.shape[2]] = x
    flat = packed.view(np.uint32).reshape(-1)
    for _ in range(iterations):
        for src in _disjoint_swap_classes(h, w, max_delta):
            d = rng.integers(-max_delta, max_delta, size=(2, src.size), dtype=np.int8)
            dst = src + d[0].astype(np.int64) * w + d[1]
            a, b = flat.take(src), flat.take(dst)
            flat.put(src, b)
            flat.put(dst, a)
    return packed[:, :, :x.shape[2]].copy()


def glass_blur(image: np.ndarray, params: tuple[float, int, int], rng: np.random.Generator) -> np.ndarray:
    """Gaussian blur (cast to uint8), :func:`local_shuffle`, Gaussian blur (imagecorruptions
    ``glass_blur``); ``params = (sigma, max_delta, iterations)``.

    Deviation: the shuffle swaps lattice classes of pixels at once instead of one pixel at a time
    in reverse raster order (same displacement law, another realization), see :func:`local_shuffle`.
    """
    sigma, max_delta, iterations = params
    x = (_gaussian(to_unit(image), sigma) * np.float32(255.0)).astype(np.uint8)
    x = local_shuffle(x, max_delta, iterations, rng)
    return to_uint8(_gaussian(x.astype(np.float32) / np.float32(255.0), sigma))


def line_kernel(radius: int, sigma: float, angle_deg: float) -> np.ndarray:
    """One-sided motion kernel: 2*radius+1 taps with Gaussian weights exp(-i^2 / 2 sigma^2),
    tap i at offset round(i*(cos a, sin a)) behind the pixel (ImageMagick-style motion blur used
    by imagecorruptions master). Returns a square (2k+1, 2k+1) correlation kernel."""
    width = 2 * int(radius) + 1
    taps = np.arange(width, dtype=np.float64)
    weights = np.exp(-taps ** 2 / (2 * sigma ** 2))
    weights /= weights.sum()
    a = np.deg2rad(angle_deg)
    dy = -np.ceil(taps * np.sin(a) - 0.5).astype(int)
    dx = -np.ceil(taps * np.cos(a) - 0.5).astype(int)
    k = int(max(np.abs(dx).max(), np.abs(dy).max()))
    kernel = np.zeros((2 * k + 1, 2 * k + 1))
    # the output at p sums weights[i] * x[p - (dy_i, dx_i)], i.e. a correlation tap at -(dy, dx)
    np.add.at(kernel, (k - dy, k - dx), weights)
    return kernel


def linear_motion_blur(image: np.ndarray, params: tuple[int, float], rng: np.random.Generator) -> np.ndarray:
    """Linear motion blur of ``params = (radius, sigma)`` at an angle ~ U(-45, 45) degrees,
    replicated border (imagecorruptions ``motion_blur``)."""
    radius, sigma = params
    angle = rng.uniform(-45.0, 45.0)
    return _filter_image(image, line_kernel(radius, sigma, angle), "edge")


_ZOOM_THREADS = min(2, os.cpu_count() or 1)


def _zoom_sum(image: np.ndarray, factors: np.ndarray) -> np.ndarray:
    """Sum over ``factors`` of centre zooms of ``image``, (H, W, 3) uint32.

    Per factor z: the centre crop ceil(H/z) x ceil(W/z) upsampled by z with corner-aligned bilinear
    interpolation (= ``scipy.ndimage.zoom(order=1)``, the reference) and trimmed to H x W about the
    centre. Each layer is resampled by Pillow straight from the crop's source window (its ``box``
    argument), so only the H x W output is computed. Deviation: Pillow resamples in 8-bit fixed
    point and rounds each layer to uint8, so the mean of the layers differs from the float
    reference by at most one grey level.
    """
    h, w = image.shape[:2]
    pil = Image.fromarray(image)
    acc = np.zeros(image.shape, np.uint32)
    for z in factors:
        ch, cw = int(np.ceil(h / z)), int(np.ceil(w / z))
        top, left = (h - ch) // 2, (w - cw) // 2
        oh, ow = int(round(ch * z)), int(round(cw * z))
        th, tw = (oh - h) // 2, (ow - w) // 2
        sy = (ch - 1) / (oh - 1) if oh > 1 else 1.0  # source pixels per output pixel
        sx = (cw - 1) / (ow - 1) if ow > 1 else 1.0
        # Pillow samples output pixel i at source x0 + (i + 0.5) * sx - 0.5; the reference at
        # left + (i + tw) * sx: solve for the window origin
        y0 = top + th * sy + 0.5 - 0.5 * sy
        x0 = left + tw * sx + 0.5 - 0.5 * sx
        layer = pil.resize((w, h), Image.Resampling.BILINEAR, box=(x0, y0, x0 + w * sx, y0 + h * sy))
        acc += np.asarray(layer)
    return acc


def zoom_blur(image: np.ndarray, factors, rng=None) -> np.ndarray:
    """(x + sum of centre zooms by ``factors``) / (len(factors) + 1), zoom about the image centre
    (imagecorruptions ``zoom_blur``; KITTI-C ``ImageMotionBlurFrontBack``).

    Deviation: layers resampled in 8-bit fixed point by Pillow (:func:`_zoom_sum`), at most one
    grey level from the float reference."""
    check_image(image)
    factors = np.asarray(factors, dtype=np.float64)
    # Pillow releases the GIL while resampling: two threads each sum every other layer (the
    # integer sums are exact, so the result does not depend on the split)
    chunks = [factors[i::_ZOOM_THREADS] for i in range(min(_ZOOM_THREADS, len(factors)))]
    with ThreadPoolExecutor(max_workers=max(len(chunks), 1)) as pool:
        total = sum(pool.map(lambda f: _zoom_sum(image, f), chunks), image.astype(np.uint32))
    return (total // (len(factors) + 1)).astype(np.uint8)


def horizontal_motion_blur(image: np.ndarray, length: int, rng=None) -> np.ndarray:
    """Mean over a centred horizontal line of ``length`` pixels, reflect-101 border (imgaug
    ``MotionBlur(k=length, angle=90)``, KITTI-C ``ImageMotionBlurLeftRight``)."""
    x = ndi.uniform_filter1d(to_unit(image), size=max(int(length), 1), axis=1, mode="mirror")
    return to_uint8(x)


def kittic_zoom_factors(extent: float, layers: int | None = None) -> np.ndarray:
    """KITTI-C zoom factors for extent c: arange(1, 1+c, 0.005), or linspace(1, 1+c, layers)."""
    if layers is not None:
        return np.linspace(1.0, 1.0 + extent, layers)
    return np.arange(1.0, 1.0 + extent, 0.005)


# --------------------------------------------------------------------------------------------
# photometric / digital


def brightness(image: np.ndarray, delta: float, rng=None) -> np.ndarray:
    """HSV value channel + delta, clipped (imagecorruptions ``brightness``).

    Hue and saturation are unchanged, and RGB is proportional to V at fixed (H, S), so the RGB
    triple is scaled by V'/V; black pixels (V = 0, S = 0 in scikit-image) become gray V'."""
    x = to_unit(image)
    v = x.max(axis=2, keepdims=True)
    v_new = np.clip(v + np.float32(delta), 0.0, 1.0)
    scale = np.divide(v_new, v, out=np.zeros_like(v), where=v > 0)
    out = np.where(v > 0, x * scale, v_new)
    return to_uint8(out)


def contrast(image: np.ndarray, factor: float, rng=None) -> np.ndarray:
    """(x - channel mean) * factor + channel mean (imagecorruptions ``contrast``)."""
    x = to_unit(image)
    mean = x.mean(axis=(0, 1), keepdims=True, dtype=np.float64).astype(np.float32)
    return to_uint8((x - mean) * np.float32(factor) + mean)


def pixelate(image: np.ndarray, factor: float, rng=None) -> np.ndarray:
    """Box-downsample by ``factor`` and box-upsample back with Pillow (imagecorruptions)."""
    check_image(image)
    h, w = image.shape[:2]
    small = Image.fromarray(image).resize((max(int(w * factor), 1), max(int(h * factor), 1)), Image.Resampling.BOX)
    return np.asarray(small.resize((w, h), Image.Resampling.BOX), dtype=np.uint8).copy()


def jpeg_compression(image: np.ndarray, quality: int, rng=None) -> np.ndarray:
    """Round trip through a JPEG of ``quality`` with Pillow (imagecorruptions)."""
    check_image(image)
    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="JPEG", quality=int(quality))
    buf.seek(0)
    return np.asarray(Image.open(buf).convert("RGB"), dtype=np.uint8).copy()


# --------------------------------------------------------------------------------------------
# sensor failures (nuScenes-R / MetaBEV)


#: Number of procedural occlusion masks (the official nuScenes-R set has 16;
#: docs/reference-implementations.md, 'Occlusion: procedural masks').
N_OCCLUSION_MASKS = 16
_MASK_SHAPE = (450, 800)  # canonical mask resolution (half a nuScenes image), resized per camera


@functools.lru_cache(maxsize=N_OCCLUSION_MASKS)
def _canonical_mask(mask_id: int) -> np.ndarray:
    """Procedural lens-dirt mask ``mask_id`` in 1..16 at the canonical size, (h, w, 3) uint8.

    White (255) where the lens is clean; dark, coloured blobs where dirt covers it. Odd ids are
    mud / dirt splashes (metaballs: a sum of Gaussian bumps around a few splash centres,
    thresholded with a soft edge, brown to gray), even ids are leaves (pointed ellipses: the lens
    of two circles, rotated, dark green to brown). The layout is fixed per id (generator seeded
    with the id), so the same id always gives the same mask.
    """
    g = np.random.default_rng(10_000 + mask_id)
    h, w = _MASK_SHAPE
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    yy /= h
    xx /= w
    if mask_id % 2:  # mud / dirt splashes
        n_splash = g.integers(1, 4)
        field = np.zeros((h, w), np.float32)
        for _ in range(n_splash):
            cy, cx = g.uniform(0.15, 0.85), g.uniform(0.1, 0.9)
            for _ in range(g.integers(6, 14)):
                by, bx = cy + g.normal(0, 0.08), cx + g.normal(0, 0.06)
                s = g.uniform(0.015, 0.05)
                field += np.exp(-((yy - by) ** 2 * (h / w) ** 2 + (xx - bx) ** 2) / (2 * s * s))
        cover = np.clip((field - 0.5) / 0.4, 0.0, 1.0)
        colour = np.array([g.uniform(50, 110), g.uniform(35, 80), g.uniform(20, 50)])
    else:  # leaves
        cover = np.zeros((h, w), np.float32)
        for _ in range(g.integers(1, 4)):
            cy, cx = g.uniform(0.1, 0.9), g.uniform(0.1, 0.9)
            length, angle = g.uniform(0.12, 0.3), g.uniform(0, np.pi)
            u = ((xx - cx) * np.cos(angle) + (yy - cy) * (h / w) * np.sin(angle)) / length
            v = (-(xx - cx) * np.sin(angle) + (yy - cy) * (h / w) * np.cos(angle)) / length
            # lens of two unit circles centred at (0, +-0.6): pointed tips at u = +-0.8
            inside = np.minimum(1 - np.hypot(u, v - 0.6), 1 - np.hypot(u, v + 0.6))
            cover = np.maximum(cover, np.clip(inside / 0.05, 0.0, 1.0))
        colour = np.array([g.uniform(30, 90), g.uniform(50, 100), g.uniform(15, 40)])
    mask = 255.0 - cover[:, :, None] * (255.0 - colour[None, None, :])
    return np.clip(mask, 0, 255).astype(np.uint8)


def occlusion_mask(mask_id: int, shape: tuple[int, int]) -> np.ndarray:
    """Mask ``mask_id`` (1..16) resized to ``shape = (H, W)``, (H, W, 3) uint8."""
    if not 1 <= mask_id <= N_OCCLUSION_MASKS:
        raise ValueError(f"occlusion mask id must be in 1..{N_OCCLUSION_MASKS}, got {mask_id}")
    h, w = shape
    return np.asarray(Image.fromarray(_canonical_mask(mask_id)).resize((w, h), Image.Resampling.BILINEAR))


def occlude(image: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """alpha = (mask/255)^3 per pixel and channel; alpha*image + (1-alpha)*mask (nuScenes-R
    ``LoadMaskMultiViewImageFromFiles``)."""
    check_image(image)
    m = mask.astype(np.float32)
    alpha = (m / np.float32(255.0)) ** 3
    return (alpha * image + (1 - alpha) * m).astype(np.uint8)


def view_drop_order(cameras) -> list[str]:
    """Cameras in view-drop order: :data:`VIEW_DROP_ORDER` first, then the rest sorted by name."""
    known = [c for c in VIEW_DROP_ORDER if c in cameras]
    return known + sorted(c for c in cameras if c not in VIEW_DROP_ORDER)


# --------------------------------------------------------------------------------------------
# moving object: the camera part, for ``bfr.corrupt.objects``


def convex_hull_mask(corners_uv: np.ndarray, valid: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Union of the filled convex hulls of each box's valid projected corners, (H, W) bool.

    ``corners_uv``: (M, K, 2) pixel coordinates (u, v); ``valid``: (M, K) bool (e.g. depth > 0).
    Boxes with fewer than 3 valid corners add nothing. Used by Moving Object (C), as in KITTI-C
    ``ImageBBoxMotionBlurFrontBack``.
    """
    from scipy.spatial import ConvexHull, QhullError

    h, w = shape
    mask = np.zeros((h, w), dtype=bool)
    for uv, ok in zip(np.asarray(corners_uv, np.float64), np.asarray(valid, bool)):
        pts = uv[ok]
        if len(pts) < 3:
            continue
        try:
            hull = ConvexHull(pts)
        except QhullError:  # degenerate (collinear) corners: no area
            continue
        u0, v0 = np.floor(pts.min(0)).astype(int)
        u1, v1 = np.ceil(pts.max(0)).astype(int)
        u0, v0, u1, v1 = max(u0, 0), max(v0, 0), min(u1, w - 1), min(v1, h - 1)
        if u0 > u1 or v0 > v1:
            continue
        vv, uu = np.mgrid[v0:v1 + 1, u0:u1 + 1]
        # inside iff every facet inequality n.x + c <= 0 holds (pixel centres at integer coords)
        eq = hull.equations
        inside = (uu[..., None] * eq[:, 0] + vv[..., None] * eq[:, 1] + eq[:, 2] <= 1e-9).all(-1)
        mask[v0:v1 + 1, u0:u1 + 1] |= inside
    return mask


def moving_object_image(image: np.ndarray, mask: np.ndarray, extent: float) -> np.ndarray:
    """Zoom-blur the whole image with extent c, keep the blurred pixels inside ``mask`` (H, W) bool.

    Factors: linspace(1, 1+c, 4) if c > 0.02 else arange(1, 1+c, 0.005) (KITTI-C
    ``Camera_corruptions.py`` ``ImageBBoxMotionBlurFrontBack``); the zoom is about the image centre.
    """
    check_image(image)
    if not mask.any():
        return image.copy()
    factors = kittic_zoom_factors(extent, 4 if extent > 0.02 else None)
    return np.where(mask[:, :, None], zoom_blur(image, factors), image)
