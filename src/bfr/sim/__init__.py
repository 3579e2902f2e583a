"""The embedded synthetic world (``bfr sim``): procedural street scenes (``scene``, ``meshes``,
``materials``), an HDL-64E-like Embree LiDAR (``lidar``), a ray-cast KITTI camera (``camera``), KITTI
labels from instance masks (``labels``), the KITTI-layout writer (``generate``), the nuScenes rig and
table writer (``nuscenes``), difficulty statistics (``stats``) and the docs pictures (``preview``)."""

#: nuScenes world defaults (``bfr.sim.nuscenes``): key frames per scene, and the rendered image size as
#: a share of nuScenes' 1600 x 900 (0.22: 352 x 198).
NUSCENES_SAMPLES_PER_SCENE = 4
NUSCENES_IMAGE_SCALE = 0.22
