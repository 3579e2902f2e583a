"""nuScenes detection metrics (mAP, ATE, ASE, AOE, AVE, AAE, NDS) through the official devkit.

The devkit's ``DetectionEval`` needs the whole nuScenes database; its metric functions do not
(``specs/evaluation.md`` §5.7). ``evaluate_nuscenes`` builds the devkit's ``EvalBoxes`` from
in-memory boxes, applies the pre-filters of ``DetectionEval.__init__`` / ``filter_eval_boxes``
(§5.2: class range on the ego distance, strict; ground truth without points; bicycles and
motorcycles inside a bicycle rack), then runs the two evaluation steps of
``DetectionEval.evaluate`` with the devkit's own ``accumulate``, ``calc_ap``, ``calc_tp`` and
``DetectionMetrics`` (including its rule that traffic cones have no attribute / velocity /
orientation error and barriers no attribute / velocity error).

Needs the optional extra ``bfr[nuscenes]`` (``nuscenes-devkit``). The devkit pins numpy<2 but its
detection-metric code runs under numpy 2 (§5.8); install it with ``pip install --no-deps
nuscenes-devkit==1.2.0`` plus the modules its package ``__init__`` imports (opencv-python-headless,
scikit-learn, pyquaternion, cachetools; matplotlib and pillow are already dependencies).

Box dicts use the nuScenes submission format: ``translation`` (x, y, z global metres),
``size`` (w, l, h), ``rotation`` (w, x, y, z quaternion), ``velocity`` (vx, vy), ``detection_name``,
``detection_score`` (predictions), ``attribute_name`` ('' if none), ``num_pts`` (ground truth:
lidar + radar points inside the box).

``evaluate_frames`` scores host detections on ``Frame`` s (``bfr.data.nuscenes``): ``frame_gt_boxes``
and ``detection_boxes`` move a frame's ground truth and a host's LiDAR-frame detections into these
global-frame box dicts.
"""
from __future__ import annotations

import logging
from typing import Any, Mapping, Sequence

import numpy as np

from bfr.data.boxes import Boxes3D
from bfr.data.frame import Frame
from bfr.data.nuscenes import DETECTION_CLASSES, yaw_quaternion

log = logging.getLogger(__name__)

#: The devkit's TP error names, in ``TP_METRICS`` order.
TP_ERRORS = ("trans_err", "scale_err", "orient_err", "vel_err", "attr_err")


def _devkit():
    try:
        from nuscenes.eval.common.config import config_factory
        from nuscenes.eval.common.data_classes import EvalBoxes
        from nuscenes.eval.common.utils import center_distance
        from nuscenes.eval.detection.algo import accumulate, calc_ap, calc_tp
        from nuscenes.eval.detection.constants import TP_METRICS
        from nuscenes.eval.detection.data_classes import DetectionBox, DetectionMetricDataList, DetectionMetrics
        from nuscenes.utils.data_classes import Box
        from nuscenes.utils.geometry_utils import points_in_box
        from pyquaternion import Quaternion
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise ImportError(
            "nuScenes metrics need the nuscenes-devkit: pip install 'bfr[nuscenes]' (or, with numpy 2, "
            "pip install --no-deps nuscenes-devkit==1.2.0 opencv-python-headless scikit-learn pyquaternion "
            f"cachetools): {err}") from err
    return dict(config_factory=config_factory, EvalBoxes=EvalBoxes, center_distance=center_distance,
                accumulate=accumulate, calc_ap=calc_ap, calc_tp=calc_tp, TP_METRICS=TP_METRICS,
                DetectionBox=DetectionBox, DetectionMetricDataList=DetectionMetricDataList,
                DetectionMetrics=DetectionMetrics, Box=Box, points_in_box=points_in_box, Quaternion=Quaternion)


def _eval_boxes(dk, boxes: Mapping[str, Sequence[Mapping]], ego: Mapping[str, Sequence[float]] | None,
                is_gt: bool, side: str):
    """``EvalBoxes`` of ``DetectionBox`` with ``ego_translation`` = translation - ego position."""
    out = dk["EvalBoxes"]()
    for token, rows in boxes.items():
        offset = np.zeros(3) if ego is None else np.asarray(ego[token], dtype=np.float64)
        made = []
        for i, b in enumerate(rows):
            try:
                translation = tuple(float(v) for v in b["translation"])
                made.append(dk["DetectionBox"](
                    sample_token=token, translation=translation,
                    size=tuple(float(v) for v in b["size"]), rotation=tuple(float(v) for v in b["rotation"]),
                    velocity=tuple(float(v) for v in b.get("velocity", (np.nan, np.nan)))[:2],
                    ego_translation=tuple(float(v) for v in np.asarray(translation) - offset),
                    num_pts=int(b.get("num_pts", -1)) if is_gt else -1,
                    detection_name=str(b["detection_name"]),
                    detection_score=-1.0 if is_gt else float(b["detection_score"]),
                    attribute_name=str(b.get("attribute_name", ""))))
            except (KeyError, TypeError, ValueError, AssertionError) as err:
                raise ValueError(f"{side} sample {token!r} box {i}: {type(err).__name__}: {err}") from None
        out.add_boxes(token, made)
    return out


def _filter(dk, eval_boxes, class_range: Mapping[str, float], racks: Mapping[str, Sequence[Mapping]] | None):
    """``filter_eval_boxes`` without the database: class range (ego xy distance, strict), boxes with
    ``num_pts == 0``, bicycles / motorcycles whose centre is inside a bicycle-rack box of the sample."""
    for token in eval_boxes.sample_tokens:
        kept = [b for b in eval_boxes[token] if b.ego_dist < class_range[b.detection_name] and b.num_pts != 0]
        rack_boxes = [dk["Box"](r["translation"], r["size"], dk["Quaternion"](r["rotation"]))
                      for r in (racks or {}).get(token, [])]
        if rack_boxes:
            kept = [b for b in kept if b.detection_name not in ("bicycle", "motorcycle") or not any(
                dk["points_in_box"](rack, np.asarray(b.translation, dtype=np.float64)[:, None]).any()
                for rack in rack_boxes)]
        eval_boxes.boxes[token] = kept
    return eval_boxes


def evaluate_nuscenes(gt: Mapping[str, Sequence[Mapping]], pred: Mapping[str, Sequence[Mapping]],
                      ego_positions: Mapping[str, Sequence[float]] | None = None,
                      bike_racks: Mapping[str, Sequence[Mapping]] | None = None,
                      config: str = "detection_cvpr_2019", classes: Sequence[str] | None = None) -> dict:
    """nuScenes detection metrics of ``pred`` against ``gt`` (both ``{sample_token: [box dict]}``).

    ``ego_positions``: ``{sample_token: (x, y, z)}`` of the LIDAR_TOP ego pose (None: translations
    are already ego-relative); ``bike_racks``: ``{sample_token: [box dict]}`` of the
    ``static_object.bicycle_rack`` annotations; ``classes``: the detection classes that mAP and the
    TP errors average over (default: the config's ten; a world without some classes scores only
    those it has, as a class without ground truth scores AP 0). Returns the devkit's
    ``DetectionMetrics.serialize()`` (``mean_ap``, ``nd_score``, ``mean_dist_aps`` (per-class AP),
    ``tp_errors``, ``label_aps``, ...).
    """
    dk = _devkit()
    cfg = dk["config_factory"](config)
    if classes is not None:
        unknown = sorted(set(classes) - set(cfg.class_names))
        if unknown or not classes:
            raise ValueError(f"classes must be a non-empty subset of {list(cfg.class_names)}; unknown: {unknown}")
        cfg.class_names = [name for name in cfg.class_names if name in set(classes)]
    if set(gt) != set(pred):
        missing, extra = sorted(set(gt) - set(pred)), sorted(set(pred) - set(gt))
        raise ValueError(f"prediction samples differ from ground-truth samples: missing {missing[:5]} "
                         f"({len(missing)}), extra {extra[:5]} ({len(extra)})")
    for token, rows in pred.items():
        if len(rows) > cfg.max_boxes_per_sample:
            raise ValueError(f"sample {token!r}: {len(rows)} predictions, at most {cfg.max_boxes_per_sample}")
    if ego_positions is not None and not set(gt) <= set(ego_positions):
        raise ValueError(f"no ego position for samples {sorted(set(gt) - set(ego_positions))[:5]}")
    gt_boxes = _filter(dk, _eval_boxes(dk, gt, ego_positions, True, "gt"), cfg.class_range, bike_racks)
    pred_boxes = _filter(dk, _eval_boxes(dk, pred, ego_positions, False, "pred"), cfg.class_range, bike_racks)
    # DetectionEval.evaluate, step 1: accumulate per class and distance threshold
    data = dk["DetectionMetricDataList"]()
    for name in cfg.class_names:
        for th in cfg.dist_ths:
            data.set(name, th, dk["accumulate"](gt_boxes, pred_boxes, name, dk["center_distance"], th))
    # step 2: AP per threshold, TP errors at dist_th_tp with the devkit's not-applicable rules
    metrics = dk["DetectionMetrics"](cfg)
    for name in cfg.class_names:
        for th in cfg.dist_ths:
            metrics.add_label_ap(name, th, dk["calc_ap"](data[(name, th)], cfg.min_recall, cfg.min_precision))
        for err in dk["TP_METRICS"]:
            not_applicable = ((name == "traffic_cone" and err in ("attr_err", "vel_err", "orient_err"))
                              or (name == "barrier" and err in ("attr_err", "vel_err")))
            value = np.nan if not_applicable else dk["calc_tp"](data[(name, cfg.dist_th_tp)], cfg.min_recall, err)
            metrics.add_label_tp(name, err, value)
    out = metrics.serialize()
    log.info("nuScenes evaluation of %d samples: mAP %.4f NDS %.4f", len(gt), out["mean_ap"], out["nd_score"])
    return out


#: Speeds (m/s) above which ``default_attribute`` calls an object moving.
MOVING_SPEED = 0.2


def default_attribute(name: str, speed: float) -> str:
    """The attribute a detection of class ``name`` moving at ``speed`` m/s gets when the detector
    predicts none (the rule of mmdet3d's nuScenes result writer): vehicles moving or parked (a bus
    stopped), cycles with a rider when moving and without when not, pedestrians moving or standing,
    none for cones and barriers."""
    moving = speed > MOVING_SPEED
    if name in ("car", "truck", "bus", "trailer", "construction_vehicle"):
        return "vehicle.moving" if moving else ("vehicle.stopped" if name == "bus" else "vehicle.parked")
    if name in ("bicycle", "motorcycle"):
        return "cycle.with_rider" if moving else "cycle.without_rider"
    if name == "pedestrian":
        return "pedestrian.moving" if moving else "pedestrian.standing"
    return ""


def _global_boxes(frame: Frame, boxes: Boxes3D, velocity: np.ndarray) -> list[dict]:
    """Box dicts (translation, size, rotation, velocity) of LiDAR-frame ``boxes`` (M,) with LiDAR-frame
    ``velocity`` (M, 2) in the global frame of ``frame``: upright, heading = the box's x axis moved
    into the global frame."""
    lidar2global = frame.calib.lidar2global
    rot, shift = lidar2global[:3, :3], lidar2global[:3, 3]
    box = np.asarray(boxes.tensor, dtype=np.float64).reshape(-1, 7)
    centre = box[:, :3] @ rot.T + shift
    heading = np.column_stack([np.cos(box[:, 6]), np.sin(box[:, 6]), np.zeros(len(box))]) @ rot.T
    v = np.column_stack([np.asarray(velocity, dtype=np.float64).reshape(-1, 2), np.zeros(len(box))]) @ rot.T
    return [{"translation": centre[i].tolist(), "size": [box[i, 4], box[i, 3], box[i, 5]],
             "rotation": yaw_quaternion(np.arctan2(heading[i, 1], heading[i, 0])), "velocity": v[i, :2].tolist()}
            for i in range(len(box))]


def frame_gt_boxes(frame: Frame) -> list[dict]:
    """Ground-truth box dicts of a nuScenes ``Frame`` (``bfr.data.nuscenes``): its detection-class
    boxes in the global frame with ``detection_name``, ``attribute_name`` (labels ``attribute``, ''
    where absent), ``velocity`` (labels ``velocity``, NaN where unknown) and ``num_pts`` (lidar +
    radar points, -1 where unknown)."""
    labels = frame.labels
    names = np.asarray(labels["name"])
    keep = np.flatnonzero(np.isin(names, DETECTION_CLASSES))
    attributes = np.asarray(labels.get("attribute", [""] * len(names)))
    points = np.asarray(labels.get("num_lidar_pts", np.full(len(names), -1)), dtype=np.int64)
    radar = np.asarray(labels.get("num_radar_pts", np.zeros(len(names))), dtype=np.int64)
    num_pts = np.where(points < 0, -1, points + np.maximum(radar, 0))
    rows = _global_boxes(frame, frame.boxes[keep], np.asarray(labels["velocity"]).reshape(-1, 2)[keep])
    return [{**row, "detection_name": str(names[i]), "attribute_name": str(attributes[i]), "num_pts": int(num_pts[i])}
            for row, i in zip(rows, keep)]


def detection_boxes(frame: Frame, detections: Mapping[str, Any]) -> list[dict]:
    """Submission box dicts of a host's detections on ``frame``. ``detections``: ``boxes``
    (``Boxes3D`` (M,), LiDAR frame, geometric-centre z), ``scores`` (M,), ``names`` (M,) detection
    class names, ``velocity`` (M, 2) vx, vy in the LiDAR frame, and optionally ``attributes`` (M,)
    (default: ``default_attribute`` of the class and speed)."""
    for key in ("boxes", "scores", "names", "velocity"):
        if key not in detections:
            raise ValueError(f"frame {frame.frame_id}: detections lack {key!r}")
    boxes, scores = detections["boxes"], np.asarray(detections["scores"], dtype=np.float64).reshape(-1)
    names, velocity = np.asarray(detections["names"]).reshape(-1), np.asarray(detections["velocity"], dtype=np.float64)
    m = len(boxes)
    if len(scores) != m or len(names) != m or velocity.shape != (m, 2):
        raise ValueError(f"frame {frame.frame_id}: {m} boxes but scores {scores.shape}, names {names.shape}, "
                         f"velocity {velocity.shape} (expected ({m},), ({m},), ({m}, 2))")
    unknown = sorted(set(names.tolist()) - set(DETECTION_CLASSES))
    if unknown:
        raise ValueError(f"frame {frame.frame_id}: detection names {unknown} are not nuScenes detection classes")
    speed = np.hypot(velocity[:, 0], velocity[:, 1])
    attributes = detections.get("attributes")
    attributes = [default_attribute(n, s) for n, s in zip(names, speed)] if attributes is None else list(attributes)
    return [{**row, "detection_name": str(names[i]), "detection_score": float(scores[i]),
             "attribute_name": str(attributes[i])} for i, row in enumerate(_global_boxes(frame, boxes, velocity))]


def evaluate_frames(frames: Sequence[Frame], detections: Sequence[Mapping[str, Any]],
                    classes: Sequence[str] | None = None) -> dict:
    """nuScenes mAP / NDS of ``detections`` (one ``detection_boxes`` dict per frame, in order) on
    nuScenes ``frames``, through ``evaluate_nuscenes`` with each frame's LiDAR ego pose. ``classes``:
    the classes averaged over (default: those with ground truth in ``frames``). Returns the devkit's
    serialized metrics: ``mean_ap``, ``nd_score``, ``mean_dist_aps`` (per-class AP), ``tp_errors``, ..."""
    if len(frames) != len(detections):
        raise ValueError(f"{len(frames)} frames but {len(detections)} detection sets")
    gt = {f.frame_id: frame_gt_boxes(f) for f in frames}
    pred = {f.frame_id: detection_boxes(f, d) for f, d in zip(frames, detections)}
    ego = {f.frame_id: f.calib.ego2global[:3, 3].tolist() for f in frames}
    if classes is None:
        present = {b["detection_name"] for rows in gt.values() for b in rows}
        classes = [name for name in DETECTION_CLASSES if name in present]
        if not classes:
            raise ValueError("no ground-truth box of a detection class in these frames; pass classes=")
    return evaluate_nuscenes(gt, pred, ego_positions=ego, classes=classes)
