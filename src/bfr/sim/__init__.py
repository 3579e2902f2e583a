"""The embedded synthetic KITTI-format world (``bfr sim``): procedural street scenes (``scene``,
``meshes``, ``materials``), an HDL-64E-like Embree LiDAR (``lidar``), a ray-cast KITTI camera
(``camera``), KITTI labels from instance masks (``labels``), the dataset writer (``generate``),
difficulty statistics (``stats``) and the docs pictures (``preview``)."""

#: File at a generated dataset's root recording which world the frames come from (resume safety, and
#: so that evaluation records can name the world their frames regenerate from).
MANIFEST = "bfr_sim.json"
