"""Box overlaps of the official KITTI evaluation, vectorized over box *pairs* on the CPU.

Reference behaviour: OpenPCDet ``pcdet/datasets/kitti/kitti_object_eval_python``:
``eval.py::image_box_overlap``, ``d3_box_overlap_kernel`` and ``rotate_iou.py``. The rotated
rectangle intersection is re-implemented step by step with the same float32 / float64 arithmetic the
reference kernel performs (corners, inclusive point-in-rectangle test, orientation-based segment
intersection, pseudo-angle vertex sort, fan triangulation), so IoUs sitting at a threshold land on
the same side. Each function takes two aligned arrays of boxes, ``a[p]`` against ``b[p]``, and
returns one value per pair; callers choose which pairs to compute (see ``bev_candidates``).

One deliberate departure (identical boxes must give IoU ~ 1; docs/reference-implementations.md,
'KITTI IoU: identical boxes'): the reference kernel breaks down on degenerate intersections
(coincident edges and corners, e.g. a box against itself), where float32 rounding drops corners from
its inclusive inside test and its strict crossing test finds no replacement, giving IoU 0 or 1/3 for
identical rotated boxes. Every pair is also clipped exactly (Sutherland-Hodgman in float64,
``clipped_intersection``); where the two areas disagree by more than float32 rounding can explain,
the clipped area is used. Elsewhere the reference's float32 value is kept, so IoUs at a threshold
still land on the reference's side.
"""
from __future__ import annotations

import numpy as np

#: Most vertices an intersection polygon collects: 4 + 4 corners and 4 x 4 edge crossings.
_MAX_VERTS = 24


def image_box_overlap(boxes: np.ndarray, qboxes: np.ndarray, criterion: int = -1) -> np.ndarray:
    """Axis-aligned overlap of 2D boxes ``(P, 4)`` x1 y1 x2 y2, pairwise row by row -> ``(P,)``.

    criterion -1: IoU, 0: intersection / area(boxes), 1: intersection / area(qboxes). No +1 pixel
    convention; pairs that do not overlap (``iw <= 0`` or ``ih <= 0``) are 0. Each area in its own
    input's dtype, mixed terms promoted, as ``image_box_overlap`` does (metric 0 of ``eval.py``).
    """
    b, q = np.asarray(boxes), np.asarray(qboxes)
    dtype = np.result_type(b, q, np.float32)  # integer pixel boxes divide in float64
    iw = np.minimum(b[:, 2], q[:, 2]) - np.maximum(b[:, 0], q[:, 0])
    ih = np.minimum(b[:, 3], q[:, 3]) - np.maximum(b[:, 1], q[:, 1])
    inter = iw * ih
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    area_q = (q[:, 2] - q[:, 0]) * (q[:, 3] - q[:, 1])
    if criterion == -1:
        union = area_b + area_q - inter
    elif criterion == 0:
        union = area_b
    elif criterion == 1:
        union = area_q
    else:
        raise ValueError(f"criterion must be -1, 0 or 1, got {criterion}")
    hit = (iw > 0) & (ih > 0)
    out = np.zeros(len(b), dtype=dtype)
    with np.errstate(divide="ignore", invalid="ignore"):
        out[hit] = inter[hit] / union[hit]
    return out


def _corners(rbox: np.ndarray) -> np.ndarray:
    """Corners ``(P, 4, 2)`` float32 of rotated boxes ``(P, 5)`` [cx, cy, dx, dy, angle].

    Local corners (-dx/2,-dy/2), (-dx/2,dy/2), (dx/2,dy/2), (dx/2,-dy/2); ``x' = cos x + sin y + cx``,
    ``y' = -sin x + cos y + cy`` (as ``rotate_iou.py``). cos/sin are correctly rounded to float32.
    """
    angle = rbox[:, 4].astype(np.float64)
    cos = np.cos(angle).astype(np.float32)[:, None]
    sin = np.sin(angle).astype(np.float32)[:, None]
    half_x = rbox[:, 2:3] / np.float32(2)
    half_y = rbox[:, 3:4] / np.float32(2)
    lx = np.concatenate([-half_x, -half_x, half_x, half_x], axis=1)
    ly = np.concatenate([-half_y, half_y, half_y, -half_y], axis=1)
    x = cos * lx + sin * ly + rbox[:, 0:1]
    y = -sin * lx + cos * ly + rbox[:, 1:2]
    return np.stack([x, y], axis=-1)


def _corners64(rbox: np.ndarray) -> np.ndarray:
    """Corners ``(P, 4, 2)`` float64 of rotated boxes ``(P, 5)``, in the order of ``_corners``."""
    cos, sin = np.cos(rbox[:, 4:5]), np.sin(rbox[:, 4:5])
    hx, hy = rbox[:, 2:3] / 2, rbox[:, 3:4] / 2
    lx = np.concatenate([-hx, -hx, hx, hx], axis=1)
    ly = np.concatenate([-hy, hy, hy, -hy], axis=1)
    return np.stack([cos * lx + sin * ly + rbox[:, 0:1], -sin * lx + cos * ly + rbox[:, 1:2]], axis=-1)


def _inside(points: np.ndarray, rect: np.ndarray) -> np.ndarray:
    """Whether each of ``points (P, 4, 2)`` lies in rectangle ``rect (P, 4, 2)``: projections of
    AP onto AB and AD within [0, |AB|^2] and [0, |AD|^2], both ends inclusive -> ``(P, 4)``."""
    a = rect[:, None, 0]
    ab = rect[:, None, 1] - a
    ad = rect[:, None, 3] - a
    ap = points - a
    abab = ab[..., 0] * ab[..., 0] + ab[..., 1] * ab[..., 1]
    abap = ab[..., 0] * ap[..., 0] + ab[..., 1] * ap[..., 1]
    adad = ad[..., 0] * ad[..., 0] + ad[..., 1] * ad[..., 1]
    adap = ad[..., 0] * ap[..., 0] + ad[..., 1] * ap[..., 1]
    return (abab >= abap) & (abap >= 0) & (adad >= adap) & (adap >= 0)


def _edge_crossings(p1: np.ndarray, p2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Crossings of every edge i of ``p1`` with every edge j of ``p2`` (orientation tests with
    strict ``>``, then the line-line intersection formula) -> points ``(P, 4, 4, 2)``, mask ``(P, 4, 4)``."""
    a = p1[:, :, None, :]
    b = np.roll(p1, -1, axis=1)[:, :, None, :]
    c = p2[:, None, :, :]
    d = np.roll(p2, -1, axis=1)[:, None, :, :]
    ba0, ba1 = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]
    da0, da1 = d[..., 0] - a[..., 0], d[..., 1] - a[..., 1]
    ca0, ca1 = c[..., 0] - a[..., 0], c[..., 1] - a[..., 1]
    acd = da1 * ca0 > ca1 * da0
    bcd = (d[..., 1] - b[..., 1]) * (c[..., 0] - b[..., 0]) > (c[..., 1] - b[..., 1]) * (d[..., 0] - b[..., 0])
    abc = ca1 * ba0 > ba1 * ca0
    abd = da1 * ba0 > ba1 * da0
    hit = (acd != bcd) & (abc != abd)
    dc0, dc1 = d[..., 0] - c[..., 0], d[..., 1] - c[..., 1]
    abba = a[..., 0] * b[..., 1] - b[..., 0] * a[..., 1]
    cddc = c[..., 0] * d[..., 1] - d[..., 0] * c[..., 1]
    dh = ba1 * dc0 - ba0 * dc1
    with np.errstate(divide="ignore", invalid="ignore"):
        x = (abba * dc0 - ba0 * cddc) / dh
        y = (abba * dc1 - ba1 * cddc) / dh
    return np.stack([x, y], axis=-1), hit


def _polygon_area(points: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Area (float64) of the convex polygon through the valid ``points (P, V, 2)`` float32, collected
    in the reference order: sort by pseudo-angle around the vertex centroid (stable, like the
    reference's insertion sort), then sum |triangle| over the fan from the first vertex."""
    num = valid.sum(axis=1)
    # compact the valid vertices to the front, keeping their order
    order = np.argsort(~valid, axis=1, kind="stable")
    pts = np.take_along_axis(points, order[..., None], axis=1)
    width = max(int(num.max(initial=0)), 1)
    pts = pts[:, :width]
    valid = np.arange(width)[None, :] < num[:, None]
    pts = np.where(valid[..., None], pts, np.float32(0))
    centre = np.zeros((len(pts), 2), dtype=np.float32)
    for k in range(width):  # sequential float32 sum, as the reference accumulates
        centre += pts[:, k]
    with np.errstate(divide="ignore", invalid="ignore"):
        centre = (centre.astype(np.float64) / np.maximum(num, 1)[:, None]).astype(np.float32)
        v = pts - centre[:, None, :]
        dist = np.sqrt(v[..., 0] * v[..., 0] + v[..., 1] * v[..., 1])
        vx = v[..., 0] / dist
        vy = v[..., 1] / dist
    key = np.where(vy < 0, (-2.0 - vx.astype(np.float64)).astype(np.float32), vx)
    key = np.where(valid, key, np.float32(np.inf))
    order = np.argsort(key, axis=1, kind="stable")
    pts = np.take_along_axis(pts, order[..., None], axis=1)
    area = np.zeros(len(pts), dtype=np.float64)
    p0 = pts[:, 0]
    for k in range(width - 2):
        b, c = pts[:, k + 1], pts[:, k + 2]
        tri = (p0[:, 0] - c[:, 0]) * (b[:, 1] - c[:, 1]) - (p0[:, 1] - c[:, 1]) * (b[:, 0] - c[:, 0])
        area += np.where(k < num - 2, np.abs(tri.astype(np.float64) / 2.0), 0.0)
    return area


#: Disagreement (m^2) between the reference kernel and exact clipping above which the reference is
#: taken to have failed on a degenerate intersection: float32 corners of boxes within 100 m are off
#: by < 1e-5 m, so a non-degenerate reference area differs from the exact one by < ~1e-4 m^2.
DEGENERATE_TOLERANCE = 1e-3


def reference_intersection(rbox1: np.ndarray, rbox2: np.ndarray) -> np.ndarray:
    """Intersection area (float64) of rotated rectangles ``rbox1[p]`` and ``rbox2[p]`` ``(P, 5)``
    [cx, cy, dx, dy, angle] computed in float32 as ``rotate_iou.py::inter`` does (rbox1 = query box),
    degenerate-intersection failures included."""
    r1 = np.asarray(rbox1, dtype=np.float32).reshape(-1, 5)
    r2 = np.asarray(rbox2, dtype=np.float32).reshape(-1, 5)
    c1, c2 = _corners(r1), _corners(r2)
    in1, in2 = _inside(c1, c2), _inside(c2, c1)
    # reference order: corner i of box 1, corner i of box 2, ..., then crossings (i major)
    corner_pts = np.stack([c1, c2], axis=2).reshape(-1, 8, 2)
    corner_ok = np.stack([in1, in2], axis=2).reshape(-1, 8)
    cross_pts, cross_ok = _edge_crossings(c1, c2)
    pts = np.concatenate([corner_pts, cross_pts.reshape(-1, 16, 2)], axis=1)
    ok = np.concatenate([corner_ok, cross_ok.reshape(-1, 16)], axis=1)
    return _polygon_area(pts, ok)


def clipped_intersection(rbox1: np.ndarray, rbox2: np.ndarray) -> np.ndarray:
    """Exact intersection area (float64) of rotated rectangles ``(P, 5)``: box 1 clipped by the four
    half-planes of box 2 (Sutherland-Hodgman), then the shoelace area. Boundary points count as
    inside, so coincident edges and corners are handled like any other intersection."""
    r1 = np.asarray(rbox1, dtype=np.float64).reshape(-1, 5)
    r2 = np.asarray(rbox2, dtype=np.float64).reshape(-1, 5)
    # the corner order of ``_corners`` is clockwise; reversed it is counter-clockwise
    poly = _corners64(r1)[:, ::-1]
    clip = _corners64(r2)[:, ::-1]
    with np.errstate(divide="ignore", invalid="ignore"):  # unused slots and parallel edges give nan
        return _clip_area(poly, clip)


def _clip_area(poly: np.ndarray, clip: np.ndarray) -> np.ndarray:
    """Area of convex quads ``poly (P, 4, 2)`` clipped by convex quads ``clip (P, 4, 2)``, both
    counter-clockwise; at most 8 vertices survive four half-plane clips of a quad."""
    P = len(poly)
    verts = np.zeros((P, 8, 2))
    verts[:, :4] = poly
    count = np.full(P, 4)
    for e in range(4):
        a, b = clip[:, e], clip[:, (e + 1) % 4]
        edge = b - a
        slot = np.arange(8)[None, :]
        valid = slot < count[:, None]
        nxt = np.where(slot + 1 < count[:, None], slot + 1, 0)
        q = np.take_along_axis(verts, nxt[..., None], axis=1)
        side_p = edge[:, None, 0] * (verts[..., 1] - a[:, None, 1]) - edge[:, None, 1] * (verts[..., 0] - a[:, None, 0])
        side_q = np.take_along_axis(side_p, nxt, axis=1)
        keep = valid & (side_p >= 0)
        cross = valid & ((side_p >= 0) != (side_q >= 0))
        t = side_p / (side_p - side_q)
        point = verts + t[..., None] * (q - verts)
        # each vertex emits itself (if inside) then the crossing of its outgoing edge (if any)
        cand = np.stack([verts, point], axis=2).reshape(P, 16, 2)
        ok = np.stack([keep, cross], axis=2).reshape(P, 16)
        order = np.argsort(~ok, axis=1, kind="stable")[:, :8]
        verts = np.take_along_axis(cand, order[..., None], axis=1)
        count = np.minimum(ok.sum(axis=1), 8)
    slot = np.arange(8)[None, :]
    valid = slot < count[:, None]
    nxt = np.where(slot + 1 < count[:, None], slot + 1, 0)
    q = np.take_along_axis(verts, nxt[..., None], axis=1)
    cross = verts[..., 0] * q[..., 1] - verts[..., 1] * q[..., 0]
    return np.where(count >= 3, 0.5 * np.abs(np.where(valid, cross, 0.0).sum(axis=1)), 0.0)


def rotated_intersection(rbox1: np.ndarray, rbox2: np.ndarray, chunk: int = 65536) -> np.ndarray:
    """Intersection area (float64) of rotated rectangles ``rbox1[p]`` and ``rbox2[p]`` ``(P, 5)``
    [cx, cy, dx, dy, angle]: the reference kernel's float32 area (``reference_intersection``), or
    the exact clipped area where the kernel fails on a degenerate intersection (module docstring)."""
    r1 = np.asarray(rbox1, dtype=np.float32).reshape(-1, 5)
    r2 = np.asarray(rbox2, dtype=np.float32).reshape(-1, 5)
    out = np.zeros(len(r1), dtype=np.float64)
    for s in range(0, len(r1), chunk):
        ref = reference_intersection(r1[s:s + chunk], r2[s:s + chunk])
        exact = clipped_intersection(r1[s:s + chunk], r2[s:s + chunk])
        out[s:s + chunk] = np.where(np.abs(ref - exact) > DEGENERATE_TOLERANCE, exact, ref)
    return out


def rotated_iou(rbox1: np.ndarray, rbox2: np.ndarray, inter: np.ndarray | None = None) -> np.ndarray:
    """Rotated BEV IoU (float32) of pairs ``(P, 5)``: ``inter / (area1 + area2 - inter)`` with the
    areas as float32 products and the division in float64 (``devRotateIoUEval``, criterion -1)."""
    r1 = np.asarray(rbox1, dtype=np.float32).reshape(-1, 5)
    r2 = np.asarray(rbox2, dtype=np.float32).reshape(-1, 5)
    if inter is None:
        inter = rotated_intersection(r1, r2)
    union = (r1[:, 2] * r1[:, 3] + r2[:, 2] * r2[:, 3]).astype(np.float64) - inter
    with np.errstate(divide="ignore", invalid="ignore"):
        return (inter / union).astype(np.float32)


def box3d_iou(boxes: np.ndarray, qboxes: np.ndarray, bev_inter: np.ndarray) -> np.ndarray:
    """3D IoU (float32) of camera boxes ``(P, 7)`` [x, y, z, l, h, w, ry] (y down, bottom centre).

    ``bev_inter`` is the float32-stored rotated intersection of the pairs; height overlap
    ``min(y_a, y_b) - max(y_a - h_a, y_b - h_b)`` and volumes in the inputs' dtype
    (``d3_box_overlap_kernel``, metric 2 of ``eval.py``); each volume in its own input's dtype,
    mixed terms promoted as numba promotes them. Pairs without overlap are 0.
    """
    b, q = np.asarray(boxes), np.asarray(qboxes)
    rinc = np.asarray(bev_inter, dtype=np.float32)
    iw = np.minimum(b[:, 1], q[:, 1]) - np.maximum(b[:, 1] - b[:, 4], q[:, 1] - q[:, 4])
    hit = (rinc > 0) & (iw > 0)
    inter = iw[hit] * rinc[hit]
    vol_b = b[hit, 3] * b[hit, 4] * b[hit, 5]
    vol_q = q[hit, 3] * q[hit, 4] * q[hit, 5]
    out = np.zeros(len(b), dtype=np.float32)
    with np.errstate(divide="ignore", invalid="ignore"):
        out[hit] = inter / (vol_b + vol_q - inter)
    return out


def bev_candidates(rbox1: np.ndarray, rbox2: np.ndarray) -> np.ndarray:
    """Mask of pairs whose rotated rectangles ``(P, 5)`` can intersect: centre distance within the
    sum of the half-diagonals (plus a margin far above float32 rounding). Pairs outside have an
    intersection of exactly 0 in the reference too (no corner inside, no edge crossing)."""
    r1 = np.asarray(rbox1, dtype=np.float64)
    r2 = np.asarray(rbox2, dtype=np.float64)
    reach = 0.5 * (np.hypot(r1[:, 2], r1[:, 3]) + np.hypot(r2[:, 2], r2[:, 3]))
    dist = np.hypot(r1[:, 0] - r2[:, 0], r1[:, 1] - r2[:, 1])
    return dist <= reach * (1 + 1e-4) + 1e-3
