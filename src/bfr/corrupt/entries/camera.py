"""Registered camera entries: KITTI-C / nuScenes-C image noise and motion blur
(thu-ml/3D_Corruptions_AD ``Camera_corruptions.py``), nuScenes-R view drop and lens occlusion, and
the imagecorruptions families of the training image mix (suite ``image-mix``,
bethgelab/imagecorruptions). Each applies a primitive of :mod:`bfr.corrupt.camera` to every camera
of the frame in sorted camera-name order, drawing from the entry's one generator."""
from __future__ import annotations

from typing import Callable, Mapping

import numpy as np

from bfr.corrupt.camera import (
    N_OCCLUSION_MASKS,
    brightness,
    check_image,
    contrast,
    defocus_blur,
    gaussian_noise,
    glass_blur,
    horizontal_motion_blur,
    impulse_noise,
    jpeg_compression,
    kittic_zoom_factors,
    linear_motion_blur,
    map_images,
    occlude,
    occlusion_mask,
    pixelate,
    shot_noise,
    uniform_noise,
    view_drop_order,
    zoom_blur,
)
from bfr.corrupt.registry import register
from bfr.data import Frame


KITTI_C = ("kitti-c", "nuscenes-c")
#: Suite of the imagecorruptions families that only the training image mix uses.
IMAGE_MIX = "image-mix"
IMAGECORRUPTIONS = "imagecorruptions (Michaelis et al. 2019): bethgelab/imagecorruptions corruptions.py"


def _register_image(name: str, severities: Mapping[int, object], reference: str,
                    suites: tuple[str, ...] = (IMAGE_MIX,), deviation: str = ""):
    """Register ``image_fn(image, param, rng)`` as a camera entry applying ``severities[s]``; its
    docstring (plus ``deviation``, the departures from the reference) documents the entry."""

    def deco(image_fn: Callable[..., np.ndarray]) -> Callable[..., np.ndarray]:
        def corrupt(frame: Frame, severity: int, rng: np.random.Generator) -> Frame:
            param = severities[severity]
            return map_images(frame, lambda img, g: image_fn(img, param, g), rng)

        corrupt.__name__ = corrupt.__qualname__ = name
        corrupt.__doc__ = (image_fn.__doc__ or "") + (f"\n\n    Deviation: {deviation}" if deviation else "")
        register(name, modality="camera", suites=suites, severities=severities,
                 reference=reference)(corrupt)
        return image_fn

    return deco


# --------------------------------------------------------------------------------------------
# registry entries: KITTI-C / nuScenes-C


_KITTIC_NOISE = {1: 0.08, 2: 0.12, 3: 0.18, 4: 0.26, 5: 0.38}

_register_image("gaussian_c", _KITTIC_NOISE, "KITTI-C ImageAddGaussianNoise = imagecorruptions "
                "gaussian_noise", KITTI_C + (IMAGE_MIX,),
                deviation="noise from the frame's generator (the reference: imgaug's temporary "
                "global numpy seed, the same realization for every image of a run)")(gaussian_noise)
_register_image("uniform_c", _KITTIC_NOISE, "KITTI-C ImageAddUniformNoise", KITTI_C + (IMAGE_MIX,),
                deviation="noise from the frame's generator; the reference drew from the global numpy "
                "RNG and its OpenPCDet path crashed with a TypeError on the seed argument "
                "(docs/reference-implementations.md, 'Uniform (C): the seed argument')")(uniform_noise)
_register_image("impulse_c", {1: 0.03, 2: 0.06, 3: 0.09, 4: 0.17, 5: 0.27},
                "KITTI-C ImageAddImpulseNoise = imagecorruptions impulse_noise", KITTI_C + (IMAGE_MIX,),
                deviation="a fresh realization per frame from the frame's generator (the OpenPCDet "
                "path re-seeded with 2023 for every image, so all images got the same noise)")(impulse_noise)

_MOTION_EXTENT = {1: 0.02, 2: 0.04, 3: 0.06, 4: 0.08, 5: 0.10}


def _side_camera(name: str) -> bool:
    return "LEFT" in name.upper() or "RIGHT" in name.upper()


@register("motion_blur", modality="camera", suites=KITTI_C, severities=_MOTION_EXTENT,
          reference="KITTI-C ImageMotionBlurFrontBack / ImageMotionBlurLeftRight")
def motion_blur(frame: Frame, severity: int, rng: np.random.Generator) -> Frame:
    """Ego-motion blur with extent c = 0.02 * severity.

    Front / back cameras (KITTI image_2, nuScenes CAM_FRONT / CAM_BACK): zoom blur about the image
    centre, factors arange(1, 1+c, 0.005) (5/9/13/17/21 layers with the original). Side cameras
    (names with LEFT / RIGHT): horizontal line blur of k = int(c * W / 2) pixels.
    Deviation: zoom layers in 8-bit fixed point (:func:`zoom_blur`, at most one grey level off).
    The MMDet3D path swapped the two classes' names and gave KITTI a linear blur; here KITTI's front
    camera gets the zoom blur, as in OpenPCDet (docs/reference-implementations.md, 'Motion blur: zoom
    blur for the KITTI front camera').
    """
    c = _MOTION_EXTENT[severity]

    def blur(img: np.ndarray, cam: str) -> np.ndarray:
        check_image(img, f"frame {frame.frame_id}, camera {cam!r}: ")
        if _side_camera(cam):
            return horizontal_motion_blur(img, int(c * img.shape[1] / 2))
        return zoom_blur(img, kittic_zoom_factors(c))

    return frame.replace(images={cam: blur(img, cam) for cam, img in frame.images.items()})


# --------------------------------------------------------------------------------------------
# registry entries: nuScenes-R


@register("camera_view_drop", modality="camera", suites=("nuscenes-r",),
          severities={k: {"views": k} for k in range(1, 7)},
          reference="nuScenes-R LoadMultiViewImageFromFiles(drop_camera) / MetaBEV View Drop")
def camera_view_drop(frame: Frame, severity: int, rng: np.random.Generator) -> Frame:
    """Replace the first k = severity views of :func:`view_drop_order` by black images.

    MetaBEV does not say which k views it drops; this project drops a fixed list, front camera first,
    so every frame loses the same views (docs/reference-implementations.md, 'View drop: a fixed order,
    front first'). A frame with fewer cameras loses them all.
    The generator is unused (the corruption is deterministic). Calibration is unchanged.
    """
    images = dict(frame.images)
    for cam in view_drop_order(images)[:severity]:
        images[cam] = np.zeros_like(images[cam])
    return frame.replace(images=images)


@register("occlusion", modality="camera", suites=("nuscenes-r",), severities={1: {"masks": N_OCCLUSION_MASKS}},
          reference="nuScenes-R LoadMaskMultiViewImageFromFiles (procedural masks)")
def occlusion(frame: Frame, severity: int, rng: np.random.Generator) -> Frame:
    """Lens occlusion: each camera gets mask id ~ U{1..16}, blended as alpha = (mask/255)^3.

    Deviation (docs/reference-implementations.md, 'Occlusion: procedural masks'): the official 16
    mask photographs (``Occlusion_mask.zip``) are unavailable, so the 16 masks are procedural lens
    dirt (:func:`_canonical_mask`: mud splashes and leaves), resized to each image (the reference
    also rotated its photographs by 90 degrees before resizing; ours are generated upright). Mask
    ids are drawn from the frame's generator instead of a seed-0 list.
    """
    def occlude_one(img: np.ndarray, g: np.random.Generator) -> np.ndarray:
        mask_id = int(g.integers(1, N_OCCLUSION_MASKS + 1))
        return occlude(img, occlusion_mask(mask_id, img.shape[:2]))

    return map_images(frame, occlude_one, rng)


# --------------------------------------------------------------------------------------------
# registry entries: imagecorruptions families of the training mix (suite "image-mix")


_register_image("shot_noise", {1: 60, 2: 25, 3: 12, 4: 5, 5: 3}, IMAGECORRUPTIONS)(shot_noise)
_register_image("defocus_blur", {1: (3, 0.1), 2: (4, 0.5), 3: (6, 0.5), 4: (8, 0.5), 5: (10, 0.5)},
                IMAGECORRUPTIONS)(defocus_blur)
_register_image("glass_blur", {1: (0.7, 1, 2), 2: (0.9, 2, 1), 3: (1.0, 2, 3), 4: (1.1, 3, 2),
                               5: (1.5, 4, 2)},
                "imagecorruptions glass_blur (Hendrycks & Dietterich 2019 table)")(glass_blur)
_register_image("linear_motion_blur", {1: (10, 3), 2: (15, 5), 3: (15, 8), 4: (15, 12), 5: (20, 15)},
                IMAGECORRUPTIONS + " motion_blur")(linear_motion_blur)
_register_image("zoom_blur", {s: tuple(np.arange(1.0, stop, step)) for s, (stop, step) in
                              enumerate([(1.11, .01), (1.16, .01), (1.21, .02), (1.26, .02),
                                         (1.31, .03)], start=1)},
                IMAGECORRUPTIONS)(zoom_blur)
_register_image("brightness", {1: 0.1, 2: 0.2, 3: 0.3, 4: 0.4, 5: 0.5}, IMAGECORRUPTIONS)(brightness)
_register_image("contrast", {1: 0.4, 2: 0.3, 3: 0.2, 4: 0.1, 5: 0.05}, IMAGECORRUPTIONS)(contrast)
_register_image("pixelate", {1: 0.6, 2: 0.5, 3: 0.4, 4: 0.3, 5: 0.25}, IMAGECORRUPTIONS)(pixelate)
_register_image("jpeg_compression", {1: 25, 2: 18, 3: 15, 4: 10, 5: 7}, IMAGECORRUPTIONS)(jpeg_compression)
