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
"""
from __future__ import annotations

import logging
from typing import Mapping, Sequence

import numpy as np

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
                      config: str = "detection_cvpr_2019") -> dict:
    """nuScenes detection metrics of ``pred`` against ``gt`` (both ``{sample_token: [box dict]}``).

    ``ego_positions``: ``{sample_token: (x, y, z)}`` of the LIDAR_TOP ego pose (None: translations
    are already ego-relative); ``bike_racks``: ``{sample_token: [box dict]}`` of the
    ``static_object.bicycle_rack`` annotations. Returns the devkit's ``DetectionMetrics.serialize()``
    (``mean_ap``, ``nd_score``, ``tp_errors``, ``label_aps``, ...).
    """
    dk = _devkit()
    cfg = dk["config_factory"](config)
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
