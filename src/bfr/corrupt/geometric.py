"""Geometric object corruptions (shear, scale, rotation) and spatial misalignment: the ``kitti-c-extra`` suite.

Re-implements thu-ml/3D_Corruptions_AD ``bbox_util.py`` ``shear`` / ``scale`` / ``rotation`` and
``LiDAR_corruptions.py`` ``spatial_alignment_noise``.

Object transforms work in each box's "max-2" frame: subtract the centre, divide by max(l, w, h) / 2,
rotate by -yaw; apply a per-box 3x3 map (row vectors, ``q = p A``) plus offset; map back. All boxes
at once (vectorized), each point by the first box containing it, point order preserved, any number
of channels (the reference's ``reshape(-1, 1)`` only worked for C = 4). The GT boxes follow the
objects: rotation adds its angle to the yaw, scale scales the chosen box dimension (and moves the
centre so the bottom stays put when z is scaled), shear leaves the box as is (its final clamp puts
the points back inside the box). Boxes are transformed whether or not they contain points.

Camera half (3D_Corruptions_AD ``Camera_corruptions.py`` ``ImageBBoxOperation``): each object's
image patch is warped with a thin-plate spline (Bookstein, IEEE PAMI 1989) whose control points are
the box's visible vertical edges, projected before and after the object's 3D transform, plus the
patch corners held fixed. As in the reference, the camera draws its own parameters (larger
rotations, isotropic scales), so the two modalities are not geometrically consistent; the registry
generator is split into a LiDAR and a camera stream.

The registered entries built from these primitives are in :mod:`bfr.corrupt.entries.geometric`.
"""
from __future__ import annotations

import numpy as np
import scipy.ndimage as ndi

from bfr.corrupt.frames import project
from bfr.corrupt.lidar import in_box_index, with_points
from bfr.corrupt.objects import has_objects_to_project
from bfr.data.boxes import Boxes3D, box_corners, wrap_angle
from bfr.data.frame import Frame


def _random_sign(rng: np.random.Generator, shape) -> np.ndarray:
    return rng.choice(np.array([-1.0, 1.0]), size=shape)


def transform_objects(
    frame: Frame, maps: np.ndarray, offsets: np.ndarray, clamp: bool, boxes: np.ndarray
) -> Frame:
    """Apply per-box maps in the max-2 frame to the in-box points and set the boxes to ``boxes``.

    ``maps`` (M, 3, 3) row-vector maps, ``offsets`` (M, 3) added after the map (normalised units),
    ``clamp``: divide each axis whose max |coordinate| exceeds the normalised half extent
    (dim / max dim) by the excess ratio (the shear clamp), ``boxes`` (M, 7) the new GT boxes.
    """
    gt = frame.boxes.tensor.astype(np.float64)
    box = in_box_index(frame.points, frame.boxes)
    rows = np.flatnonzero(box >= 0)
    out = frame.points.copy()
    if len(rows):
        b = box[rows]
        half = gt[:, 3:6].max(axis=1) / 2.0  # (M,)
        cos, sin = np.cos(gt[:, 6])[b], np.sin(gt[:, 6])[b]
        s = (frame.points[rows, :3].astype(np.float64) - gt[b, :3]) / half[b, None]
        local = np.stack([s[:, 0] * cos + s[:, 1] * sin, s[:, 1] * cos - s[:, 0] * sin, s[:, 2]], axis=1)
        q = np.einsum("ni,nij->nj", local, maps[b]) + offsets[b]
        if clamp:
            limit = gt[:, 3:6] / (2.0 * half[:, None])  # (M, 3) normalised half extents
            reach = np.zeros_like(limit)
            np.maximum.at(reach, b, np.abs(q))
            q /= np.where(reach > limit, reach / limit, 1.0)[b]
        world = np.stack([q[:, 0] * cos - q[:, 1] * sin, q[:, 0] * sin + q[:, 1] * cos, q[:, 2]], axis=1)
        out[rows, :3] = world * half[b, None] + gt[b, :3]
    return with_points(frame, out).replace(boxes=Boxes3D(boxes))


def object_transform(frame: Frame, draw, c: float, rng: np.random.Generator) -> Frame:
    """Run ``draw(rng, c, boxes (M, 7) float64) -> (maps, offsets, clamp, new boxes)`` and apply it
    with ``transform_objects``; a frame without boxes comes back unchanged."""
    if frame.boxes is None or len(frame.boxes) == 0:
        return with_points(frame, frame.points)
    return transform_objects(frame, *draw(rng, c, frame.boxes.tensor.astype(np.float64)))


def shear_matrices(rng: np.random.Generator, c: float, m: int) -> np.ndarray:
    """(m, 3, 3) M = [[1, 0, b], [d, 1, e], [f, 0, 1]], b, d, e, f ~ +-U(c - 0.05, c + 0.05) (row vectors)."""
    coef = rng.uniform(c - 0.05, c + 0.05, size=(m, 4)) * _random_sign(rng, (m, 4))
    maps = np.tile(np.eye(3), (m, 1, 1))
    maps[:, 0, 2], maps[:, 1, 0], maps[:, 1, 2], maps[:, 2, 0] = coef.T
    return maps


def yaw_matrices(rng: np.random.Generator, c: float, half_width: float, m: int) -> tuple[np.ndarray, np.ndarray]:
    """-> (angles (m,) rad ~ +-U(c - hw, c + hw) deg, (m, 3, 3) row-vector maps ``R^T``: q = p R^T)."""
    beta = np.radians(rng.uniform(c - half_width, c + half_width, size=m) * _random_sign(rng, m))
    maps = np.tile(np.eye(3), (m, 1, 1))
    maps[:, 0, 0], maps[:, 0, 1], maps[:, 1, 0], maps[:, 1, 1] = np.cos(beta), np.sin(beta), -np.sin(beta), np.cos(beta)
    return beta, maps


def shear_maps(rng: np.random.Generator, c: float, gt: np.ndarray):
    """Shear per box; clamp; same boxes."""
    return shear_matrices(rng, c, len(gt)), np.zeros((len(gt), 3)), True, gt


def scale_maps(rng: np.random.Generator, c: float, gt: np.ndarray):
    """One random axis per box scaled by 1 +- c; a z scaling keeps the bottom fixed (offset
    (zs - 1) h / max dim); the boxes' dims (and centre z) follow."""
    m = len(gt)
    axis = rng.integers(0, 3, size=m)
    factors = np.ones((m, 3))
    factors[np.arange(m), axis] = 1.0 + c * _random_sign(rng, m)
    zs = factors[:, 2]
    offsets = np.zeros((m, 3))
    offsets[:, 2] = (zs - 1.0) * gt[:, 5] / gt[:, 3:6].max(axis=1)
    boxes = gt.copy()
    boxes[:, 3:6] *= factors
    boxes[:, 2] += (zs - 1.0) * gt[:, 5] / 2.0
    return np.einsum("mi,ij->mij", factors, np.eye(3)), offsets, False, boxes


def rotation_maps(rng: np.random.Generator, c: float, gt: np.ndarray):
    """A yaw rotation per box by +-U(c - 1, c + 1) degrees; the box yaw turns with it."""
    beta, maps = yaw_matrices(rng, c, 1.0, len(gt))
    boxes = gt.copy()
    boxes[:, 6] = wrap_angle(boxes[:, 6] + beta)
    return maps, np.zeros((len(gt), 3)), False, boxes


# ----- camera half: thin-plate-spline warp of each object's patch ---------------------------------


def _tps_kernel(d2: np.ndarray) -> np.ndarray:
    """TPS radial basis ``U = r^2 log r^2`` of squared distances (U(0) = 0)."""
    return np.where(d2 > 0, d2 * np.log(np.where(d2 > 0, d2, 1.0)), 0.0)


def tps_fit(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Thin-plate spline f with f(src_i) = dst_i (Bookstein 1989): -> (weights (K, 2), affine (3, 2)).

    ``src``, ``dst``: (K, 2), K >= 3 points not all collinear. Solves ``[[U, P], [P^T, 0]] [w; a] =
    [dst; 0]`` with ``U_ij = U(|src_i - src_j|)``, ``P = [1, x, y]``.
    """
    k = len(src)
    system = np.zeros((k + 3, k + 3))
    system[:k, :k] = _tps_kernel(((src[:, None] - src[None]) ** 2).sum(-1))
    system[:k, k] = 1.0
    system[:k, k + 1:] = src
    system[k:, :k] = system[:k, k:].T
    rhs = np.zeros((k + 3, 2))
    rhs[:k] = dst
    solution = np.linalg.lstsq(system, rhs, rcond=None)[0]
    return solution[:k], solution[k:]


def tps_apply(src: np.ndarray, weights: np.ndarray, affine: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Evaluate the spline of ``tps_fit(src, ...)`` at ``xy`` (n, 2) -> (n, 2)."""
    basis = _tps_kernel(((xy[:, None] - src[None]) ** 2).sum(-1))
    return affine[0] + xy @ affine[1:] + basis @ weights


#: Grid step (px) at which the spline is evaluated; pixels in between interpolate it bilinearly.
_TPS_STEP = 4
#: Fixed control points per side of a warped patch.
_BORDER_ANCHORS = 8


def _visible_edges(box: np.ndarray) -> np.ndarray:
    """Bottom-corner indices (0-3) of the vertical edges facing the sensor at the origin: the 2
    nearest when only one face is visible (the sensor lies within the box's length or width slab),
    else the 3 nearest (two faces), as ``ImageBBoxOperation`` chooses them."""
    c, s = np.cos(box[6]), np.sin(box[6])
    ex, ey = -(box[0] * c + box[1] * s), -(box[1] * c - box[0] * s)  # sensor in the box frame
    one_face = abs(ex) <= box[3] / 2 or abs(ey) <= box[4] / 2
    bottom = box_corners(box[None])[0, :4, :2]
    return np.argsort(np.hypot(bottom[:, 0], bottom[:, 1]))[: 2 if one_face else 3]


def warp_patch(image: np.ndarray, src_uv: np.ndarray, dst_uv: np.ndarray) -> np.ndarray:
    """Move image content at ``src_uv`` (K, 2) to ``dst_uv`` inside a patch: the bounding rectangle of
    both point sets grown by 50 %, whose border stays fixed (``_BORDER_ANCHORS`` points per side). Output
    pixels sample the input (bilinear, border clamped) at the spline mapping dst -> src (backward warping)."""
    h, w = image.shape[:2]
    lo, hi = np.minimum(src_uv.min(0), dst_uv.min(0)), np.maximum(src_uv.max(0), dst_uv.max(0))
    grow = 0.25 * (hi - lo)
    u0, v0 = np.maximum(np.floor(lo - grow), 0).astype(int)
    u1, v1 = np.minimum(np.ceil(hi + grow), [w - 1, h - 1]).astype(int)
    if u1 - u0 < 2 or v1 - v0 < 2:
        return image
    t = np.linspace(0.0, 1.0, _BORDER_ANCHORS + 1)[:-1]
    anchors = np.concatenate([  # the patch border, held fixed so the warp meets the image seamlessly
        np.stack([u0 + t * (u1 - u0), np.full_like(t, v0)], 1), np.stack([np.full_like(t, u1), v0 + t * (v1 - v0)], 1),
        np.stack([u1 - t * (u1 - u0), np.full_like(t, v1)], 1), np.stack([np.full_like(t, u0), v1 - t * (v1 - v0)], 1),
    ])
    scale = float(max(u1 - u0, v1 - v0))  # work in patch units for a well-conditioned system
    origin = anchors[0]
    ctrl_dst = (np.vstack([dst_uv, anchors]) - origin) / scale
    ctrl_src = (np.vstack([src_uv, anchors]) - origin) / scale
    weights, affine = tps_fit(ctrl_dst, ctrl_src)
    # the spline is smooth: evaluate it every _TPS_STEP px and interpolate bilinearly in between
    nu, nv = -(-(u1 - u0) // _TPS_STEP) + 1, -(-(v1 - v0) // _TPS_STEP) + 1
    cv, cu = np.mgrid[0:nv, 0:nu] * _TPS_STEP
    coarse = np.stack([cu.ravel() + u0, cv.ravel() + v0], axis=1).astype(np.float64)
    coarse = (tps_apply(ctrl_dst, weights, affine, (coarse - origin) / scale) * scale + origin).reshape(nv, nu, 2)
    vv, uu = np.mgrid[0:v1 - v0 + 1, 0:u1 - u0 + 1] / _TPS_STEP
    sample = [ndi.map_coordinates(coarse[..., k], [vv, uu], order=1, mode="nearest") for k in (1, 0)]  # v, u
    # sample the input only around where the patch reads from
    r0, c0 = (max(int(np.floor(a.min())) - 1, 0) for a in sample)
    r1, c1 = min(int(np.ceil(sample[0].max())) + 2, h), min(int(np.ceil(sample[1].max())) + 2, w)
    crop = image[r0:r1, c0:c1].astype(np.float32)
    coords = [np.clip(sample[0] - r0, 0, r1 - r0 - 1), np.clip(sample[1] - c0, 0, c1 - c0 - 1)]
    out = image.copy()
    for ch in range(image.shape[2]):
        values = ndi.map_coordinates(crop[..., ch], coords, order=1, mode="nearest")
        out[v0:v1 + 1, u0:u1 + 1, ch] = np.clip(np.rint(values), 0, 255).astype(np.uint8)
    return out


def warp_objects(frame: Frame, transforms: np.ndarray) -> dict[str, np.ndarray]:
    """Every camera with each object's patch warped so that its visible vertical edges follow the 3D
    map ``transforms`` (M, 3, 3) (row vectors, box frame, about the box centre); boxes far to near,
    skipped unless all their control corners, before and after, lie in the image in front of the
    camera (``ImageBBoxOperation``)."""
    images = dict(frame.images)
    if not has_objects_to_project(frame, "the camera half of shear / scale / rotation"):
        return images
    gt = frame.boxes.tensor.astype(np.float64)
    corners = box_corners(gt).astype(np.float64)  # (M, 8, 3)
    cos, sin = np.cos(gt[:, 6])[:, None], np.sin(gt[:, 6])[:, None]
    rel = corners - gt[:, None, :3]
    local = np.stack([rel[..., 0] * cos + rel[..., 1] * sin, rel[..., 1] * cos - rel[..., 0] * sin, rel[..., 2]], -1)
    moved = np.einsum("mki,mij->mkj", local, transforms)
    target = np.stack([moved[..., 0] * cos - moved[..., 1] * sin, moved[..., 0] * sin + moved[..., 1] * cos,
                       moved[..., 2]], -1) + gt[:, None, :3]
    far_to_near = np.argsort(-np.hypot(gt[:, 0], gt[:, 1]), kind="stable")
    cameras = getattr(frame.calib, "cameras", None)
    for cam, img in frame.images.items():
        if cameras is not None and cam not in cameras:
            continue
        out = img
        for b in far_to_near:
            edges = _visible_edges(gt[b])
            sel = np.concatenate([edges, edges + 4])
            uv, depth = project(frame, cam, np.vstack([corners[b, sel], target[b, sel]]))
            h, w = img.shape[:2]
            inside = (depth > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
            if inside.all():
                out = warp_patch(out, uv[: len(sel)], uv[len(sel):])
        images[cam] = out
    return images


def perturb_pose(pose: np.ndarray, sigma_t: float, sigma_r: float, rng: np.random.Generator) -> np.ndarray:
    """A copy of a (3, 4) or (4, 4) rigid pose with N(0, sigma_r^2) added to each of the 9 rotation
    entries (not re-orthonormalised, as the reference) and N(0, sigma_t^2) to the 3 translations."""
    out = np.array(pose, dtype=np.float64, copy=True)
    out[:3, :3] += rng.normal(0.0, sigma_r, size=(3, 3))
    out[:3, 3] += rng.normal(0.0, sigma_t, size=3)
    return out
