"""Camera corruptions: each checked against an analytic value, an independent reference
(scipy zoom, colorsys, block means) or a property of its formula, on synthetic and real images."""
from __future__ import annotations

import colorsys

import numpy as np
import pytest
import scipy.ndimage as ndi

from bfr.corrupt import apply, camera, info, names
from bfr.corrupt.entries import camera as camera_entries
from bfr.data import Frame
from bfr.data.kitti import read_image


def _rng(seed: int = 0) -> np.random.Generator:
    return np.random.default_rng(seed)


def _gray(value: int = 128, shape=(120, 200)) -> np.ndarray:
    return np.full(shape + (3,), value, dtype=np.uint8)


@pytest.fixture(scope="module")
def kitti_image(kitti_fixture_root) -> np.ndarray:
    return read_image(kitti_fixture_root / "training" / "image_2" / "000008.png")


# ----- noise: the statistics of out - in follow the formula ---------------------------------------


def test_gaussian_noise_std_and_truncation_bias():
    out = camera.gaussian_noise(_gray(), 0.08, _rng()).astype(np.float64)
    diff = out - 128
    assert diff.std() == pytest.approx(0.08 * 255, rel=0.02)
    # uint8 cast truncates (imagecorruptions' np.uint8): mean shift of -0.5 grey levels
    assert diff.mean() == pytest.approx(-0.5, abs=0.1)


def test_uniform_noise_range_and_std():
    c = 0.18
    diff = camera.uniform_noise(_gray(), c, _rng()).astype(np.float64) - 128
    assert diff.min() >= -c * 255 - 1 and diff.max() <= c * 255
    assert diff.std() == pytest.approx(c * 255 / np.sqrt(3), rel=0.02)


def test_impulse_noise_fraction_salt_and_pepper():
    amount = 0.09
    out = camera.impulse_noise(_gray(), amount, _rng())
    assert set(np.unique(out)) == {0, 128, 255}
    assert (out != 128).mean() == pytest.approx(amount, rel=0.05)
    assert (out == 255).mean() == pytest.approx(amount / 2, rel=0.08)


def test_shot_noise_is_poisson():
    scale = 60
    out = camera.shot_noise(_gray(128), scale, _rng()).astype(np.float64) / 255
    lam = 128 / 255
    assert out.std() == pytest.approx(np.sqrt(lam / scale), rel=0.03)
    assert out.mean() == pytest.approx(lam, abs=0.005)


def test_shot_noise_counts_follow_the_poisson_pmf():
    """scale 3: outputs 0 / 85 / 170 / 255 are counts 0 / 1 / 2 / >=3 of Poisson(3 v / 255)."""
    from scipy.stats import poisson

    v = 100
    out = camera.shot_noise(_gray(v, (300, 300)), 3, _rng(7))
    lam = 3 * v / 255
    expect = [poisson.pmf(0, lam), poisson.pmf(1, lam), poisson.pmf(2, lam), poisson.sf(2, lam)]
    n = out.size
    for level, p in zip((0, 85, 170, 255), expect):
        count = (out == level).sum()
        assert abs(count - n * p) <= 5 * np.sqrt(n * p * (1 - p)), (level, count / n, p)
    assert np.isin(out, (0, 85, 170, 255)).all()


# ----- blur -------------------------------------------------------------------------------------


def _zoom_source_coords(n: int, z: float) -> np.ndarray:
    """Source index of each of n output pixels for a centre crop ceil(n/z) upsampled by z with
    corner-aligned interpolation (scipy.ndimage.zoom's grid) and trimmed back to n (KITTI-C
    ``ImageBBoxMotionBlurFrontBack``)."""
    c = int(np.ceil(n / z))
    out = int(round(c * z))
    return (n - c) // 2 + (np.arange(n) + (out - n) // 2) * (c - 1) / (out - 1)


def test_zoom_blur_matches_the_spec_by_explicit_coordinates():
    """Independent reference: each layer sampled bilinearly at explicit source coordinates."""
    img = _rng(1).integers(0, 256, (37, 53, 3), dtype=np.uint8)
    factors = np.arange(1.0, 1.21, 0.02)
    x = img / 255.0
    h, w = x.shape[:2]
    acc = x.copy()
    for z in factors:
        rr, cc = np.meshgrid(_zoom_source_coords(h, z), _zoom_source_coords(w, z), indexing="ij")
        acc += np.stack([ndi.map_coordinates(x[:, :, k], [rr, cc], order=1) for k in range(3)], axis=2)
    ref = (np.clip(acc / (len(factors) + 1), 0, 1) * 255).astype(np.uint8)
    out = camera.zoom_blur(img, factors)
    assert np.abs(out.astype(int) - ref).max() <= 1  # Pillow's 8-bit layers: at most one grey level
    assert (out == ref).mean() > 0.8


def test_kittic_motion_blur_layer_counts():
    # ImageMotionBlurFrontBack: arange(1, 1+c, 0.005) gives 5/9/13/17/21 zoom layers for c = 0.02 ... 0.10
    # (the float end point 1+c is just above the last step, so the factor 1+c itself is included)
    counts = [len(camera.kittic_zoom_factors(info("motion_blur").severities[s])) for s in range(1, 6)]
    assert counts == [5, 9, 13, 17, 21]
    assert np.allclose(camera.kittic_zoom_factors(0.06, 4), [1.0, 1.02, 1.04, 1.06])


def test_motion_blur_front_zoom_and_side_horizontal():
    img = np.zeros((60, 100, 3), np.uint8)
    img[:, 50] = 255  # a vertical line
    frame = Frame("f", np.zeros((0, 4), np.float32), {"CAM_FRONT": img, "CAM_FRONT_LEFT": img})
    out = apply(frame, "motion_blur", 5, seed=0)
    side = out.images["CAM_FRONT_LEFT"]
    k = int(0.10 * 100 / 2)  # 5 px line, imgaug MotionBlur(k, angle=90)
    row = side[30, :, 0].astype(int)
    assert (row > 0).sum() == k and abs(row[row > 0] - 255 / k).max() <= 1
    front = out.images["CAM_FRONT"]
    # zoom about the centre: the vertical line at the centre column stays in place, the rows all alike
    assert front[:, 50, 0].min() > 0 and (front[:, 50] == front[30, 50]).all()


def test_defocus_spreads_an_edge_over_the_disk_diameter():
    img = np.zeros((81, 81, 3), np.uint8)
    img[:, 40:] = 255
    for radius in (3, 10):
        row = camera.defocus_blur(img, (radius, 0.5))[40, :, 0]
        ramp = np.count_nonzero((row > 0) & (row < 255))
        assert 2 * radius - 1 <= ramp <= 2 * radius + 3, (radius, ramp)
        assert row[:40 - radius - 2].max() == 0 and row[40 + radius + 2:].min() >= 254
    assert (camera.defocus_blur(_gray(90), (6, 0.5)) == 90).all()  # flat image kept (kernel sums to 1)


def test_line_kernel_weights_and_direction():
    k = camera.line_kernel(10, 3, 0.0)
    taps = np.exp(-np.arange(21) ** 2 / 18.0)
    assert k.sum() == pytest.approx(1.0)
    centre = k.shape[0] // 2
    assert np.count_nonzero(k) == 21 and np.count_nonzero(k[centre]) == 21  # one horizontal row
    assert np.allclose(np.sort(k[centre][k[centre] > 0])[::-1], taps / taps.sum())
    diag = camera.line_kernel(10, 3, 45.0)
    ys, xs = np.nonzero(diag)
    assert np.array_equal(ys, xs) or np.array_equal(ys, xs[::-1])  # taps on a diagonal


def test_local_shuffle_is_a_local_permutation():
    h, w, d = 40, 50, 3
    idx = np.arange(h * w).reshape(h, w)
    src = np.stack([idx % 256, idx // 256, np.full_like(idx, 7)], axis=2).astype(np.uint8)  # pixel id
    out = camera.local_shuffle(src, d, 2, _rng())
    assert (out[:, :, 2] == 7).all()  # channels move together
    moved_from = out[:, :, 0].astype(int) + 256 * out[:, :, 1].astype(int)
    assert np.array_equal(np.sort(moved_from.ravel()), idx.ravel())  # permutation
    dy = np.abs(moved_from // w - np.arange(h)[:, None])
    dx = np.abs(moved_from % w - np.arange(w)[None, :])
    # one swap moves a pixel by <= d per axis; chains of later swaps carry a few pixels further
    disp = np.maximum(dx, dy)
    assert 0.5 < disp.mean() <= 2 * d and np.median(disp[disp > 0]) <= d
    assert (moved_from != idx).mean() > 0.5
    # the border rows and columns outside the scan range only move when a swap reaches them
    assert np.array_equal(out[0], src[0])


def test_glass_blur_flat_image_unchanged_and_edges_blurred():
    for v in (0, 77, 255):  # blur of a flat image is flat, and shuffling it changes nothing
        assert (camera.glass_blur(_gray(v), (0.7, 1, 2), _rng()) == v).all()
    img = np.zeros((40, 40, 3), np.uint8)
    img[:, 20:] = 255
    out = camera.glass_blur(img, (1.5, 4, 2), _rng())
    assert 0 < out[20, 20, 0] < 255 and 0 < out[20, 19, 0] < 255


def test_horizontal_blur_preserves_horizontal_structure():
    img = np.zeros((20, 30, 3), np.uint8)
    img[10] = 200
    assert np.array_equal(camera.horizontal_motion_blur(img, 7), img)


# ----- photometric / digital ----------------------------------------------------------------------


def test_brightness_matches_colorsys_hsv():
    img = _rng(2).integers(0, 256, (8, 9, 3), dtype=np.uint8)
    img[0, 0] = 0  # black pixel: S = 0, becomes gray
    out = camera.brightness(img, 0.3)
    for (i, j), _ in np.ndenumerate(img[:, :, 0]):
        hh, ss, vv = colorsys.rgb_to_hsv(*(img[i, j] / 255.0))
        ref = np.array(colorsys.hsv_to_rgb(hh, ss, min(vv + 0.3, 1.0))) * 255
        assert np.abs(out[i, j] - np.floor(ref + 1e-4)).max() <= 1, (i, j)


def test_contrast_keeps_means_scales_deviation():
    img = _rng(3).integers(60, 200, (50, 70, 3), dtype=np.uint8)
    out = camera.contrast(img, 0.2).astype(np.float64)
    assert np.allclose(out.mean(axis=(0, 1)), img.mean(axis=(0, 1)), atol=0.6)
    assert out.std(axis=(0, 1)) == pytest.approx(0.2 * img.std(axis=(0, 1)), rel=0.05)


def test_pixelate_equals_block_means():
    img = _rng(4).integers(0, 256, (16, 24, 3), dtype=np.uint8)
    out = camera.pixelate(img, 0.5)
    blocks = img.reshape(8, 2, 12, 2, 3).mean(axis=(1, 3))
    ref = np.repeat(np.repeat(blocks, 2, axis=0), 2, axis=1)
    assert np.abs(out.astype(float) - ref).max() <= 1


def test_jpeg_error_grows_as_quality_falls(kitti_image):
    img = kitti_image[:128, :256]
    err = [np.abs(camera.jpeg_compression(img, q).astype(int) - img).mean() for q in (25, 15, 7)]
    assert 0 < err[0] < err[1] < err[2]


# ----- nuScenes-R sensor failures ------------------------------------------------------------------


def _six_views(h=32, w=48) -> dict[str, np.ndarray]:
    g = _rng(5)
    return {cam: g.integers(1, 256, (h, w, 3), dtype=np.uint8) for cam in camera.VIEW_DROP_ORDER}


def test_camera_view_drop_blacks_out_k_views_front_first():
    views = _six_views()
    frame = Frame("s", np.zeros((3, 5), np.float32), views)
    for k in range(1, 7):
        out = apply(frame, "camera_view_drop", k)
        dropped = [c for c, im in out.images.items() if not im.any()]
        assert sorted(dropped) == sorted(camera.VIEW_DROP_ORDER[:k])
        for cam in camera.VIEW_DROP_ORDER[k:]:
            assert out.images[cam] is views[cam]
    assert "CAM_FRONT" in [c for c, im in apply(frame, "camera_view_drop", 1).images.items() if not im.any()]


def test_occlusion_blend_formula_by_hand():
    img = np.full((1, 3, 3), 200, np.uint8)
    mask = np.array([[[255] * 3, [0] * 3, [128] * 3]], np.uint8)
    out = camera.occlude(img, mask)
    a = (128 / 255) ** 3
    assert out[0, 0, 0] == 200 and out[0, 1, 0] == 0
    assert abs(int(out[0, 2, 0]) - int(a * 200 + (1 - a) * 128)) <= 1


def test_occlusion_masks_are_distinct_dirt_blobs():
    masks = [camera.occlusion_mask(i, (90, 160)) for i in range(1, camera.N_OCCLUSION_MASKS + 1)]
    covered = [(m.min(axis=2) < 128).mean() for m in masks]
    assert all(0.005 < c < 0.6 for c in covered), covered
    assert len({m.tobytes() for m in masks}) == camera.N_OCCLUSION_MASKS
    assert np.array_equal(camera.occlusion_mask(3, (90, 160)), masks[2])  # fixed per id
    with pytest.raises(ValueError, match="1..16"):
        camera.occlusion_mask(17, (10, 10))


def test_occlusion_entry_darkens_images(kitti_image):
    frame = Frame("000008", np.zeros((0, 4), np.float32), {"image_2": kitti_image})
    out = apply(frame, "occlusion", 1, seed=3).images["image_2"]
    changed = (out != kitti_image).any(axis=2).mean()
    assert 0.005 < changed < 0.8
    assert out.astype(int).sum() < kitti_image.astype(int).sum()


# ----- moving object helper -------------------------------------------------------------------------


def test_convex_hull_mask_of_a_square_and_behind_camera_corners():
    corners = np.array([[[10, 5], [30, 5], [30, 25], [10, 25]]], float)
    mask = camera.convex_hull_mask(corners, np.ones((1, 4), bool), (40, 50))
    assert mask.sum() == 21 * 21 and mask[5:26, 10:31].all()
    assert not camera.convex_hull_mask(corners, np.array([[True, True, False, False]]), (40, 50)).any()


def test_moving_object_blurs_only_inside_the_mask(kitti_image):
    mask = np.zeros(kitti_image.shape[:2], bool)
    mask[150:250, 400:700] = True
    out = camera.moving_object_image(kitti_image, mask, 0.06)
    assert np.array_equal(out[~mask], kitti_image[~mask])
    ref = camera.zoom_blur(kitti_image, np.linspace(1, 1.06, 4))
    assert np.array_equal(out[mask], ref[mask]) and not np.array_equal(out[mask], kitti_image[mask])


# ----- every camera entry: uint8 shape kept, change grows with severity, on the real image --------


@pytest.mark.parametrize("name", [n for n in names() if info(n).fn.__module__ == camera_entries.__name__])
def test_camera_entry_changes_more_with_severity(name, kitti_image):
    img = kitti_image[100:228, 300:556]  # a 128 x 256 crop keeps the test fast
    frame = Frame("000008", np.zeros((5, 4), np.float32), {"image_2": img})
    diffs = []
    for s in sorted(info(name).severities):
        out = apply(frame, name, s, seed=1).images["image_2"]
        assert out.dtype == np.uint8 and out.shape == img.shape
        diffs.append(np.abs(out.astype(int) - img).mean())
    assert diffs[0] > 0.5, f"{name} severity 1 barely changes the image: {diffs[0]}"
    if name not in ("occlusion", "camera_view_drop"):  # masks drawn at random / all views dropped
        assert all(b >= 0.95 * a for a, b in zip(diffs, diffs[1:])), diffs
        assert diffs[-1] > diffs[0], diffs


def test_bad_image_is_rejected_naming_frame_and_camera():
    with pytest.raises(ValueError, match="uint8"):
        camera.gaussian_noise(np.zeros((4, 4, 3), np.float32), 0.1, _rng())
    frame = Frame("000123", np.zeros((0, 4), np.float32), {"image_2": np.zeros((4, 4), np.uint8)})
    for name in ("gaussian_c", "motion_blur", "occlusion"):
        with pytest.raises(ValueError, match=r"frame 000123, camera 'image_2'.*\(4, 4\)"):
            apply(frame, name, 1)
