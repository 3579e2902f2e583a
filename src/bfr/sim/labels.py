"""KITTI ``label_2`` annotations of a rendered synthetic frame.

For every labelled object (Car, Van, Truck, Pedestrian, Cyclist) in front of the camera:

- **full silhouette**: the object is ray-cast *alone* (its own Embree scene) through the same pixel
  centres as the render, over the image and beyond its borders (the virtual pixels of the same
  pinhole outside the 1242 x 375 frame);
- **truncation** = fraction of the full silhouette outside the image (KITTI devkit readme:
  "fraction of the object leaving image boundaries");
- **visible mask** = the render's instance mask; visible fraction = visible pixels / in-image
  silhouette pixels; **occlusion level** from ``OCCLUSION_THRESHOLDS`` on the occluded fraction
  (0 fully visible, 1 partly, 2 largely occluded, 3 unknown: almost nothing visible);
- **2D box** = the bounding box of the visible mask (pixel centres, inclusive), as KITTI's boxes
  are drawn around the visible part of the object in the image;
- **3D box, alpha, rotation_y** from ``bfr.data.boxes.Boxes3D`` conversions.

DontCare regions (KITTI: objects "not labeled, for example because they have been too far away
from the laser scanner") are written for visible objects beyond ``MAX_LABEL_RANGE``, with a
visible box under ``MIN_LABEL_HEIGHT`` pixels, without LiDAR points, or cut by the image plane.
Clutter is never labelled: it is background.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from bfr.data.boxes import Boxes3D, points_in_boxes
from bfr.data.calib import KittiCalib
from bfr.data.kitti import boxes_to_annos, empty_annos
from bfr.sim.camera import IMAGE_SHAPE, pixel_rays
from bfr.sim.scene import Scene, ray_arrays, ray_scene

#: Occluded-fraction thresholds of occlusion levels 1, 2 and 3.
OCCLUSION_THRESHOLDS = (0.15, 0.5, 0.9)
#: KITTI's labelled range (metres from the sensor); farther visible objects become DontCare.
MAX_LABEL_RANGE = 70.0
#: Visible 2D boxes lower than this (pixels) are DontCare.
MIN_LABEL_HEIGHT = 10.0
#: Fewer visible pixels than this: the object is not in the image at all (no row).
MIN_VISIBLE_PIXELS = 6
#: How far beyond the image border the full silhouette is traced (in image widths / heights).
CANVAS_MARGIN = 1.0
#: Most rays traced for one silhouette (a coarser pixel grid beyond it).
MAX_SILHOUETTE_RAYS = 60_000


@dataclasses.dataclass
class ObjectView:
    """How one labelled object appears: ``full`` / ``inside`` silhouette pixels (all, in-image),
    ``visible`` pixels of the instance mask, ``bbox`` (4,) of the visible mask, LiDAR ``points``
    inside its box, and the derived ``truncated``, ``occluded`` and label ``kind`` ("DontCare" or
    the class, None when not in the image)."""

    index: int
    full: float
    inside: float
    visible: int
    bbox: np.ndarray
    points: int
    truncated: float
    occluded: int
    kind: str | None


def occlusion_level(visible_fraction: float) -> int:
    """KITTI occlusion level 0-3 from the visible fraction of the in-image silhouette."""
    return int(np.searchsorted(OCCLUSION_THRESHOLDS, 1.0 - visible_fraction, side="right"))


def _silhouette(scene: Scene, index: int, calib: KittiCalib, rect_depth_min: float = 0.5) -> tuple[float, float] | None:
    """(full, inside) silhouette areas in pixels of object ``index`` ray-cast alone, or None when
    part of it is behind the image plane. Large silhouettes are sampled on a coarser pixel grid
    (at most ``MAX_SILHOUETTE_RAYS`` rays) and the counts scaled by the cell area."""
    obj = scene.objects[index]
    vertices = np.concatenate([p.vertices for p in obj.parts])
    uv, depth = calib.lidar_to_img(vertices)
    if depth.min() < rect_depth_min:
        return None
    h, w = IMAGE_SHAPE
    lo = np.maximum(np.floor(uv.min(axis=0)), [-CANVAS_MARGIN * w, -CANVAS_MARGIN * h]).astype(int)
    hi = np.minimum(np.ceil(uv.max(axis=0)), [(1 + CANVAS_MARGIN) * w, (1 + CANVAS_MARGIN) * h]).astype(int)
    if np.any(hi < lo):
        return 0.0, 0.0
    step = max(1, int(np.ceil(np.sqrt(np.prod(hi - lo + 1) / MAX_SILHOUETTE_RAYS))))
    vv, uu = np.mgrid[lo[1]:hi[1] + 1:step, lo[0]:hi[0] + 1:step]
    uu, vv = uu.ravel(), vv.ravel()
    origin, dirs = pixel_rays(calib, uu.astype(np.float64), vv.astype(np.float64))
    offsets = np.cumsum([0] + [len(p.vertices) for p in obj.parts])
    alone = ray_scene(vertices, np.concatenate([p.faces + o for p, o in zip(obj.parts, offsets)]))
    hit = alone.run(*ray_arrays(origin, dirs), query="OCCLUDED") >= 0
    inside = hit & (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
    return float(hit.sum() * step**2), float(inside.sum() * step**2)


def object_views(scene: Scene, instance: np.ndarray, points: np.ndarray, calib: KittiCalib) -> list[ObjectView]:
    """Views of every labelled object of ``scene`` given the render's ``instance`` mask (H, W)
    and the LiDAR ``points`` (N, >=3)."""
    h, w = IMAGE_SHAPE
    n = len(scene.objects)
    flat = instance.ravel()
    pix = np.flatnonzero(flat >= 0)
    ids = flat[pix]
    counts = np.bincount(ids, minlength=n)
    u, v = pix % w, pix // w
    umin, vmin = np.full(n, w), np.full(n, h)
    umax, vmax = np.full(n, -1), np.full(n, -1)
    np.minimum.at(umin, ids, u)
    np.minimum.at(vmin, ids, v)
    np.maximum.at(umax, ids, u)
    np.maximum.at(vmax, ids, v)

    views = []
    for i, obj in enumerate(scene.objects):
        if not obj.labelled:
            continue
        bbox = np.array([umin[i], vmin[i], umax[i], vmax[i]], dtype=np.float64)
        visible = int(counts[i])
        view = ObjectView(i, 0.0, 0.0, visible, bbox, _points_in_box(points, obj.box), 1.0, 3, None)
        views.append(view)
        if visible < MIN_VISIBLE_PIXELS:
            continue
        far = np.hypot(obj.box[0], obj.box[1]) > MAX_LABEL_RANGE
        small = bbox[3] - bbox[1] + 1 < MIN_LABEL_HEIGHT
        sil = None if far or small or view.points == 0 else _silhouette(scene, i, calib)
        if sil is None or sil[1] == 0:  # too far / small / no LiDAR points / cut by the image plane
            view.kind = "DontCare"
            continue
        view.full, view.inside = sil
        view.truncated = 1.0 - view.inside / view.full
        view.occluded = occlusion_level(min(visible / view.inside, 1.0))
        view.kind = obj.kind
    return views


def _points_in_box(points: np.ndarray, box: np.ndarray) -> int:
    """Number of LiDAR points inside one box (``points_in_boxes`` on the points near it)."""
    r = 0.5 * np.hypot(box[3], box[4])
    near = (np.abs(points[:, 0] - box[0]) <= r) & (np.abs(points[:, 1] - box[1]) <= r)
    return int(points_in_boxes(points[near, :3], box[None]).sum())


def make_annos(scene: Scene, views: list[ObjectView], calib: KittiCalib) -> tuple[dict, Boxes3D, np.ndarray]:
    """-> (annos of the labelled rows (``bfr.data.kitti`` annos dict), their ``Boxes3D``,
    DontCare boxes (K, 4))."""
    rows = [v for v in views if v.kind not in (None, "DontCare")]
    dontcare = np.array([v.bbox for v in views if v.kind == "DontCare"], dtype=np.float64).reshape(-1, 4)
    boxes = Boxes3D(np.array([scene.objects[v.index].box for v in rows]).reshape(-1, 7))
    if not rows:
        return empty_annos(), boxes, dontcare
    annos = boxes_to_annos(
        boxes, [v.kind for v in rows], calib,
        truncated=np.array([v.truncated for v in rows]),
        occluded=np.array([v.occluded for v in rows]),
        bbox=np.array([v.bbox for v in rows]),
    )
    return annos, boxes, dontcare
