"""The registered benchmark entries: each module registers ``fn(frame, severity, rng) -> Frame`` with its
modality, suites, severity table and reference (:func:`bfr.corrupt.registry.register`), built from the
primitives of the module of the same name in :mod:`bfr.corrupt`. Imported in this order, which is the
order ``bfr.corrupt.names()`` lists the entries in: camera (KITTI-C / nuScenes-C image noise and motion
blur, nuScenes-R view drop and occlusion, the imagecorruptions training mix), lidar (KITTI-C sensor noise,
nuScenes-C FOV lost and motion compensation, nuScenes-R failures), weather (KITTI-C snow, rain, fog, strong
sunlight), objects (KITTI-C object-level corruptions), geometric (the KITTI-C extra shear, scale, rotation
and spatial misalignment), multicorrupt (MultiCorrupt).
"""
from bfr.corrupt.entries import camera, lidar, weather, objects, geometric, multicorrupt  # noqa: F401
