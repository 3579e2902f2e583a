"""bfr.eval: exact evaluators and robustness metrics.

- ``bfr.eval.kitti``: the official KITTI 3D object evaluation (AP11 / AP_R40; bbox, bev, 3d, aos;
  ``evaluate``, ``evaluate_full``, ``KittiEvaluator``); overlaps in ``bfr.eval.iou``.
- ``bfr.eval.nuscenes``: nuScenes mAP / TP errors / NDS through the devkit on in-memory boxes.
- ``bfr.eval.robustness``: AP_cor, RCE, severity-2 aggregates, nuScenes-R ratio, MultiCorrupt RA.
- ``bfr.eval.bootstrap``: paired frame bootstrap of an AP difference.
- ``bfr.eval.hosts``: ``evaluate_host`` (a detector's KITTI metrics on frames, camera on or zeroed).
- ``bfr.eval.cli``: ``bfr eval kitti``.
"""
