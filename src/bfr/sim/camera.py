"""The ``image_2`` camera: one primary ray per pixel through the same scene the LiDAR scans.

Geometry is KITTI's: 1242 x 375 pixels with the real P2, R0_rect and Tr_velo_to_cam of KITTI
training frame 000008 (``tests/data/fixtures/kitti/training/calib/000008.txt``, Geiger et al. 2012),
so projections written to ``calib/`` and the rendered pixels agree exactly. A pixel (row v,
column u) is the ray through image point (u, v) of the pinhole ``x_img = P2 [x_rect; 1]``.

Shading: procedural albedo textures per material (asphalt grain and lane paint, paving joints,
facade windows, foliage, corrugated containers, tarps, rock), a sky-dome ambient term plus a sun
with shadow rays, Blinn-Phong highlights on paint, glass and lights, distance haze, a sky
gradient, display gamma 2, a slight optical blur and sensor noise.
"""
from __future__ import annotations

import functools

import numpy as np

from bfr.data.calib import KittiCalib
from bfr.sim.materials import MATERIAL_ID, SPECULAR, lane_marking, value_noise
from bfr.sim.scene import SENSOR_HEIGHT, Scene, rigid

IMAGE_SHAPE = (375, 1242)  # (H, W) of KITTI image_2

#: KITTI training/calib/000008.txt (P0-P3, R0_rect, Tr_velo_to_cam, Tr_imu_to_velo), verbatim values.
KITTI_CALIB_VALUES = {
    "P0": [721.5377, 0, 609.5593, 0, 0, 721.5377, 172.854, 0, 0, 0, 1, 0],
    "P1": [721.5377, 0, 609.5593, -387.5744, 0, 721.5377, 172.854, 0, 0, 0, 1, 0],
    "P2": [721.5377, 0, 609.5593, 44.85728, 0, 721.5377, 172.854, 0.2163791, 0, 0, 1, 0.002745884],
    "P3": [721.5377, 0, 609.5593, -339.5242, 0, 721.5377, 172.854, 2.199936, 0, 0, 1, 0.002729905],
    "R0_rect": [0.9999238848686, 0.009837759658694, -0.007445048075169, -0.009869795292616, 0.9999421238899,
                -0.004278459120542, 0.007402527146041, 0.004351614043117, 0.9999631047249],
    "Tr_velo_to_cam": [0.007533744908869, -0.9999713897705, -0.0006166020175442, -0.004069766029716,
                       0.01480249036103, 0.0007280732970685, -0.9998902082443, -0.076316177845,
                       0.9998620748520, 0.007523790001869, 0.01480755023658, -0.2717806100845],
    "Tr_imu_to_velo": [0.9999976158142, 0.0007553070900030, -0.002035825978965, -0.8086758852005,
                       -0.0007854027207941, 0.9998897910118, -0.01482298038900, 0.3195559084415,
                       0.002024406101555, 0.01482454035431, 0.9998881220818, -0.7997230887413],
}


def kitti_calib() -> KittiCalib:
    """The calibration every synthetic frame uses (KITTI 000008)."""
    shapes = {"R0_rect": (3, 3)}
    return KittiCalib(**{k: np.array(v, dtype=np.float64).reshape(shapes.get(k, (3, 4)))
                         for k, v in KITTI_CALIB_VALUES.items()})


def pixel_rays(calib: KittiCalib, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rays through image points (u, v) (N,) of ``image_2`` (also outside the frame) ->
    (origin (3,), unit directions (N, 3) float32) in the LiDAR frame; every ray of KITTI's
    ``rect_to_img`` pinhole passes through ``img_to_rect(u, v, 0)``."""
    origin = calib.rect_to_lidar(calib.img_to_rect(np.zeros(1), np.zeros(1), np.zeros(1)))[0]
    d = calib.rect_to_lidar(calib.img_to_rect(u, v, np.ones(len(u)))) - origin
    return origin, (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)


@functools.lru_cache(maxsize=1)
def camera_rays() -> tuple[np.ndarray, np.ndarray]:
    """(origin (3,), directions (H * W, 3) unit float32, row-major pixels) in the LiDAR frame."""
    h, w = IMAGE_SHAPE
    v, u = np.mgrid[0:h, 0:w]
    return pixel_rays(kitti_calib(), u.ravel().astype(np.float64), v.ravel().astype(np.float64))


HORIZON = np.array([0.88, 0.90, 0.93], np.float32)
ZENITH = np.array([0.35, 0.52, 0.85], np.float32)


def sky_color(d: np.ndarray) -> np.ndarray:
    """(N, 3) linear sky radiance for view directions (N, 3): pale at the horizon, blue above."""
    t = np.clip(d[:, 2:3] * 4.0, 0.0, 1.0).astype(np.float32)
    return HORIZON * (1 - t) + ZENITH * t


def _facade_coords(p: np.ndarray, n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Horizontal coordinate along a vertical wall and height above the ground, road frame."""
    along = np.where(np.abs(n[:, 1]) > np.abs(n[:, 0]), p[:, 0], p[:, 1])
    return along, p[:, 2] + SENSOR_HEIGHT


def albedo(scene: Scene, material: np.ndarray, color: np.ndarray, p: np.ndarray, n: np.ndarray) -> np.ndarray:
    """(N, 3) textured albedo at road-frame hit points ``p`` (N, 3) with normals ``n`` (N, 3).
    The points are sorted by material once, so each texture works on a contiguous slice."""
    order = np.argsort(material, kind="stable")
    bounds = np.searchsorted(material[order], np.arange(len(MATERIAL_ID) + 1))
    out, ps, ns = color[order], p[order], n[order]

    def span(name):
        i = MATERIAL_ID[name]
        return slice(bounds[i], bounds[i + 1])

    def scale(sl, factor):
        out[sl] *= np.asarray(factor, np.float32)[:, None]

    sl = span("road")
    q = ps[sl]
    scale(sl, (0.8 + 0.35 * value_noise(q, 0.04)) * (0.92 + 0.16 * value_noise(q, 1.7, 3)))
    out[sl][lane_marking(q, scene.markings)] = 0.82
    sl = span("sidewalk")
    q = ps[sl]
    joint = (np.mod(q[:, 0], 0.6) < 0.03) | (np.mod(q[:, 1], 0.6) < 0.03)
    scale(sl, (0.9 + 0.2 * value_noise(q, 0.05)) * np.where(joint, 0.7, 1.0))
    for name, cell, amount in (("grass", 0.08, 0.6), ("foliage", 0.12, 1.0), ("rock", 0.12, 0.5),
                               ("bark", 0.05, 0.4), ("fabric", 0.35, 0.25), ("cloth", 0.2, 0.15)):
        sl = span(name)
        q = ps[sl]
        scale(sl, (1 - amount / 2 + amount * value_noise(q, cell, 1)) * (0.85 + 0.3 * value_noise(q, 4 * cell, 2)))
    sl = span("facade")
    q, facade = ps[sl], out[sl]
    along, height = _facade_coords(q, ns[sl])
    win = ((np.mod(along, 3.2) > 0.9) & (np.mod(along, 3.2) < 2.3) & (np.mod(height, 3.0) > 1.0)
           & (np.mod(height, 3.0) < 2.4) & (height > 0.9) & (np.abs(ns[sl, 2]) < 0.5))
    facade[win] = np.array([0.10, 0.12, 0.15], np.float32) * (0.6 + 0.8 * value_noise(q[win], 1.0, 5))[:, None]
    facade[~win] *= (0.93 + 0.1 * value_noise(q[~win], 0.3, 6))[:, None]
    sl = span("wall")
    along, height = _facade_coords(ps[sl], ns[sl])
    mortar = (np.mod(height, 0.25) < 0.025) | (np.mod(along + 0.2 * (np.mod(height, 0.5) < 0.25), 0.4) < 0.025)
    scale(sl, np.where(mortar, 0.75, 0.9 + 0.2 * value_noise(ps[sl], 0.25, 7)))
    sl = span("ribbed")
    along, _ = _facade_coords(ps[sl], ns[sl])
    rib = np.where(np.abs(ns[sl, 2]) > 0.5, 1.0, 0.78 + 0.3 * (np.mod(along, 0.3) < 0.15))
    scale(sl, rib * (0.85 + 0.25 * value_noise(ps[sl], 0.5, 8)))
    result = np.empty_like(out)
    result[order] = out
    return result


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", a, b)


def _sunlit(scene: Scene, tri: np.ndarray, hit: np.ndarray, p: np.ndarray, n: np.ndarray,
            facing: np.ndarray, w: int) -> np.ndarray:
    """(len(hit),) bool: hit pixels (flat indices ``hit``, points ``p``, normals ``n``) that face
    the sun and see it. Shadow rays are cast from the first pixel of each 2x2 block and from
    every pixel whose triangle differs from that pixel's; the others reuse its answer (a shadow
    edge crossing one triangle is resolved to 2 px, then softened by the blur). ``w``: image width."""
    slot = np.full(len(tri), -1)
    slot[hit] = np.arange(len(hit))
    leader_pixel = (hit // w & ~1) * w + (hit % w & ~1)
    leader = slot[leader_pixel]
    reuse = (leader_pixel != hit) & (leader >= 0) & (tri[leader_pixel] == tri[hit])
    cast = np.flatnonzero(facing & ~reuse)
    visible = np.zeros(len(hit), bool)
    visible[cast] = ~scene.occluded(p[cast] + n[cast] * 0.02, np.broadcast_to(scene.sun, (len(cast), 3)))
    visible[reuse] = visible[leader[reuse]]  # same triangle: the leader faces the sun iff this pixel does
    return visible & facing


def render(scene: Scene, rng: np.random.Generator, rays: tuple[np.ndarray, np.ndarray] | None = None,
           shape: tuple[int, int] = IMAGE_SHAPE) -> tuple[np.ndarray, np.ndarray]:
    """-> (image (H, W, 3) uint8 RGB, instance (H, W) int32: the object index seen by each
    pixel, -1 for background and sky). ``rays``: (origin (3,), unit directions (H * W, 3),
    row-major pixels) in the scene frame, of a camera with image ``shape`` (H, W); default: KITTI's
    ``image_2`` (``camera_rays``)."""
    h, w = shape
    origin, dirs = camera_rays() if rays is None else rays
    tri, dist = scene.cast(origin, dirs)
    hit = np.flatnonzero(tri >= 0)
    instance = np.full(h * w, -1, np.int32)
    t = tri[hit]
    instance[hit] = scene.face_instance[t]

    rgb = np.empty((h * w, 3), np.float32)
    miss = np.flatnonzero(tri < 0)
    rgb[miss] = sky_color(dirs[miss])
    d = dirs[hit]
    p = origin.astype(np.float32) + d * dist[hit, None]
    n = scene.face_normals[t]
    n *= np.where(_dot(n, d) > 0, -1.0, 1.0).astype(np.float32)[:, None]
    material = scene.face_material[t]
    base = albedo(scene, material, scene.face_color[t], scene.to_road(p),
                  rigid(scene.road_from_velo, n, translate=False))

    sun = scene.sun.astype(np.float32)
    n_dot_l = n @ sun
    diffuse = np.where(_sunlit(scene, tri, hit, p, n, n_dot_l > 0, w), n_dot_l, np.float32(0))
    color = base * (0.32 + 0.14 * n[:, 2] + 1.1 * diffuse)[:, None]

    shiny = np.flatnonzero(SPECULAR[material] > 0)  # highlights and sky reflections
    ds, ns, ks = d[shiny], n[shiny], SPECULAR[material[shiny]]
    half = sun - ds
    half /= np.linalg.norm(half, axis=1, keepdims=True)
    spec = 0.6 * ks * (diffuse[shiny] > 0) * np.clip(_dot(ns, half), 0, 1) ** 120
    cos_view = _dot(ds, ns)
    fresnel = ks * (0.04 + 0.2 * (1 + cos_view) ** 5)
    reflect = ds - 2 * cos_view[:, None] * ns
    color[shiny] += spec[:, None] + fresnel[:, None] * sky_color(reflect)

    haze = (1 - np.exp(-dist[hit] / np.float32(350.0)))[:, None]  # towards the horizon's colour
    rgb[hit] = color * (1 - haze) + HORIZON * haze

    img = np.sqrt(np.clip(rgb.reshape(h, w, 3), 0, 1))  # display gamma 2 (cheaper than 2.2's power)
    padded = np.pad(img, ((1, 1), (1, 1), (0, 0)), mode="edge")
    img = (padded[:-2] + 2 * padded[1:-1] + padded[2:]) * np.float32(0.25)  # [1 2 1] / 4 blur: rows ...
    img = (img[:, :-2] + 2 * img[:, 1:-1] + img[:, 2:]) * np.float32(255 / 4)  # ... then columns
    img += rng.standard_normal((h, w, 1), dtype=np.float32) * np.float32(1.5) + np.float32(0.5)  # luma noise
    return np.clip(img, 0, 255, out=img).astype(np.uint8), instance.reshape(h, w)  # +0.5, truncate: round
