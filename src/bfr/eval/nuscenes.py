"""nuScenes detection metrics (mAP, ATE, ASE, AOE, AVE, AAE, NDS) through the official devkit.

The devkit's ``DetectionEval`` needs the whole nuScenes database; its metric functions
(``nuscenes/eval/detection/algo.py``, ``data_classes.py``) do not. ``evaluate_nuscenes`` builds the
devkit's ``EvalBoxes`` from in-memory boxes, applies the pre-filters of ``DetectionEval.__init__`` /
``filter_eval_boxes`` (class range on the ego distance, strict; ground truth without points;
bicycles and motorcycles inside a bicycle rack), then runs the two evaluation steps of
``DetectionEval.evaluate`` with the devkit's own ``accumulate``, ``calc_ap``, ``calc_tp`` and
``DetectionMetrics`` (including its rule that traffic cones have no attribute / velocity /
orientation error and barriers no attribute / velocity error).

Needs the optional extra ``bfr[nuscenes]`` (``nuscenes-devkit``). The devkit pins numpy<2 but its
detection-metric code runs under numpy 2 (docs/reference-implementations.md, 'nuScenes devkit under
numpy 2'); install it with ``pip install --no-deps nuscenes-devkit==1.2.0`` plus the modules its
package ``__init__`` imports (opencv-python-headless, scikit-learn, pyquaternion, cachetools;
matplotlib and pillow are already dependencies).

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


def _prepared(gt: Mapping[str, Sequence[Mapping]], pred: Mapping[str, Sequence[Mapping]],
              ego_positions: Mapping[str, Sequence[float]] | None, bike_racks: Mapping[str, Sequence[Mapping]] | None,
              config: str, classes: Sequence[str] | None):
    """The devkit, its detection config restricted to ``classes`` and the filtered ground-truth and
    prediction ``EvalBoxes`` (the checks and pre-filters of ``DetectionEval.__init__``)."""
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
    return dk, cfg, gt_boxes, pred_boxes


def _metrics(dk, cfg, curve) -> Any:
    """The devkit's ``DetectionMetrics`` from ``curve(name, dist_th) -> DetectionMetricData`` (step 2
    of ``DetectionEval.evaluate``: AP per threshold, TP errors at ``dist_th_tp`` with the devkit's rule
    that traffic cones have no attribute / velocity / orientation error and barriers no attribute /
    velocity error)."""
    metrics = dk["DetectionMetrics"](cfg)
    for name in cfg.class_names:
        for th in cfg.dist_ths:
            metrics.add_label_ap(name, th, dk["calc_ap"](curve(name, th), cfg.min_recall, cfg.min_precision))
        for err in dk["TP_METRICS"]:
            not_applicable = ((name == "traffic_cone" and err in ("attr_err", "vel_err", "orient_err"))
                              or (name == "barrier" and err in ("attr_err", "vel_err")))
            value = np.nan if not_applicable else dk["calc_tp"](curve(name, cfg.dist_th_tp), cfg.min_recall, err)
            metrics.add_label_tp(name, err, value)
    return metrics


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
    dk, cfg, gt_boxes, pred_boxes = _prepared(gt, pred, ego_positions, bike_racks, config, classes)
    # DetectionEval.evaluate, step 1: accumulate per class and distance threshold
    data = dk["DetectionMetricDataList"]()
    for name in cfg.class_names:
        for th in cfg.dist_ths:
            data.set(name, th, dk["accumulate"](gt_boxes, pred_boxes, name, dk["center_distance"], th))
    out = _metrics(dk, cfg, lambda name, th: data[(name, th)]).serialize()
    log.info("nuScenes evaluation of %d samples: mAP %.4f NDS %.4f", len(gt), out["mean_ap"], out["nd_score"])
    return out


class NuScenesEvaluator:
    """nuScenes mAP / NDS of one set of predictions, re-evaluable on re-weighted samples (a bootstrap).

    The arguments are those of :func:`evaluate_nuscenes`; with ``weights=None`` :meth:`metrics` gives
    its ``mean_ap``, ``nd_score`` and ``mean_dist_aps``. The devkit's ``accumulate`` matches the
    predictions of a class, in descending score (ties: the later box first), each to the nearest
    ground truth of its sample not yet taken (BEV centre distance below the threshold). A sample's
    matches do not depend on the other samples, so they are computed once here; a resample in which
    sample ``i`` appears ``w_i`` times repeats its predictions and ground truths ``w_i`` times, and the
    precision / recall curve and the cumulative TP errors (NaN-aware running means, the devkit's
    ``cummean``) are rebuilt from those counts, then scored by the devkit's ``calc_ap`` / ``calc_tp`` /
    ``DetectionMetrics``. Equal to running the devkit on the resampled set up to the order of equal
    scores of different samples."""

    def __init__(self, gt: Mapping[str, Sequence[Mapping]], pred: Mapping[str, Sequence[Mapping]],
                 ego_positions: Mapping[str, Sequence[float]] | None = None,
                 bike_racks: Mapping[str, Sequence[Mapping]] | None = None,
                 config: str = "detection_cvpr_2019", classes: Sequence[str] | None = None) -> None:
        self.dk, self.cfg, gt_boxes, pred_boxes = _prepared(gt, pred, ego_positions, bike_racks, config, classes)
        self.tokens = list(gt)
        index = {t: i for i, t in enumerate(self.tokens)}
        self.matches = {}
        for name in self.cfg.class_names:
            gt_sample = np.array([index[b.sample_token] for b in gt_boxes.all if b.detection_name == name], np.int64)
            for th in self.cfg.dist_ths:
                self.matches[(name, th)] = (gt_sample, *self._match(gt_boxes, pred_boxes, name, th, index))

    def _match(self, gt_boxes, pred_boxes, name: str, th: float, index: Mapping[str, int]):
        """Per prediction of class ``name`` in the devkit's order: (sample index (P,), true positive (P,),
        score (P,), TP errors (P, 5) in ``TP_METRICS`` order, NaN for false positives)."""
        from nuscenes.eval.common.utils import attr_acc, scale_iou, velocity_l2, yaw_diff

        dk = self.dk
        preds = [b for b in pred_boxes.all if b.detection_name == name]
        scores = np.array([b.detection_score for b in preds], dtype=np.float64)
        order = np.lexsort((np.arange(len(preds)), scores))[::-1]
        taken = set()
        sample, tp, errors = [], [], []
        period = np.pi if name == "barrier" else 2 * np.pi
        for i in order:
            box = preds[i]
            best, best_j = np.inf, None
            for j, g in enumerate(gt_boxes[box.sample_token]):
                if g.detection_name == name and (box.sample_token, j) not in taken:
                    d = dk["center_distance"](g, box)
                    if d < best:
                        best, best_j = d, j
            sample.append(index[box.sample_token])
            if best < th:
                taken.add((box.sample_token, best_j))
                g = gt_boxes[box.sample_token][best_j]
                found = {"trans_err": dk["center_distance"](g, box), "vel_err": velocity_l2(g, box),
                         "scale_err": 1 - scale_iou(g, box), "orient_err": yaw_diff(g, box, period=period),
                         "attr_err": 1 - attr_acc(g, box)}
                errors.append([found[k] for k in dk["TP_METRICS"]])
                tp.append(True)
            else:
                errors.append([np.nan] * len(dk["TP_METRICS"]))
                tp.append(False)
        return (np.array(sample, np.int64), np.array(tp, bool), scores[order],
                np.array(errors, np.float64).reshape(-1, len(dk["TP_METRICS"])))

    def _curve(self, name: str, th: float, weights: np.ndarray | None):
        """The devkit's ``DetectionMetricData`` of (class, threshold) on the samples repeated ``weights`` times
        (TP error curves only at the devkit's ``dist_th_tp``, zeros elsewhere: nothing reads them there)."""
        from nuscenes.eval.detection.data_classes import DetectionMetricData

        gt_sample, sample, tp, conf, errors = self.matches[(name, th)]
        if weights is None:
            npos, reps = len(gt_sample), np.ones(len(sample), np.int64)
        else:
            npos, reps = int(weights[gt_sample].sum()), weights[sample]
        if npos == 0 or not (tp & (reps > 0)).any():
            return DetectionMetricData.no_predictions()
        tp, conf, errors = np.repeat(tp, reps), np.repeat(conf, reps), np.repeat(errors, reps, axis=0)
        tps = np.cumsum(tp).astype(float)
        fps = np.cumsum(~tp).astype(float)
        recall_grid = np.linspace(0, 1, DetectionMetricData.nelem)
        precision = np.interp(recall_grid, tps / npos, tps / (tps + fps), right=0)
        confidence = np.interp(recall_grid, tps / npos, conf, right=0)
        matched, matched_conf = errors[tp], conf[tp]
        curves = {key: np.zeros(len(recall_grid)) for key in self.dk["TP_METRICS"]}
        for k, key in enumerate(self.dk["TP_METRICS"] if th == self.cfg.dist_th_tp else ()):
            x = matched[:, k]
            valid = ~np.isnan(x)
            if not valid.any():
                running = np.ones(len(x))
            else:
                count = np.cumsum(valid)
                running = np.divide(np.cumsum(np.where(valid, x, 0.0)), count, out=np.zeros(len(x)), where=count != 0)
            curves[key] = np.interp(confidence[::-1], matched_conf[::-1], running[::-1])[::-1]
        return DetectionMetricData(recall=recall_grid, precision=precision, confidence=confidence, **curves)

    def metrics(self, weights: np.ndarray | None = None) -> dict[str, Any]:
        """``{"mean_ap", "nd_score", "mean_dist_aps"}`` with sample ``i`` counted ``weights[i]`` times
        ((n_samples,) integers in the order of ``gt``; None: once each)."""
        if weights is not None:
            weights = np.asarray(weights, dtype=np.int64)
            if weights.shape != (len(self.tokens),):
                raise ValueError(f"weights of shape {weights.shape}, expected ({len(self.tokens)},)")
        curves: dict[tuple[str, float], Any] = {}

        def curve(name: str, th: float) -> Any:
            if (name, th) not in curves:  # the TP errors read the dist_th_tp curve five times
                curves[(name, th)] = self._curve(name, th, weights)
            return curves[(name, th)]

        m = _metrics(self.dk, self.cfg, curve)
        return {"mean_ap": float(m.mean_ap), "nd_score": float(m.nd_score),
                "mean_dist_aps": {k: float(v) for k, v in m.mean_dist_aps.items()}}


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
