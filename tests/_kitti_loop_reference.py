"""A literal, slow, per-frame and per-threshold loop port of the KITTI evaluation of OpenPCDet's
``kitti_object_eval_python/eval.py`` (``clean_data``, ``compute_statistics_jit``, ``get_thresholds``,
``get_mAP`` / ``get_mAP_R40``), used as an independent oracle for ``bfr.eval.kitti`` (which
computes the same thing by levels and cumulative sums) and as the benchmark's baseline.

Only the matching / thresholds / AP logic is re-stated here; overlaps come from ``bfr.eval.iou``
(tested on analytic cases on their own).
"""
from __future__ import annotations

import numpy as np

from bfr.eval.iou import box3d_iou, image_box_overlap, rotated_intersection, rotated_iou
from bfr.eval.kitti import CLASS_NAMES, MIN_OVERLAPS

MIN_HEIGHT, MAX_OCC, MAX_TRUNC = (40, 25, 25), (0, 1, 2), (0.15, 0.3, 0.5)


def _matrix(fn, a, b):
    """fn over all (row of a, row of b) pairs -> (len(a), len(b))."""
    i, j = np.meshgrid(np.arange(len(a)), np.arange(len(b)), indexing="ij")
    return fn(a[i.ravel()], b[j.ravel()]).reshape(len(a), len(b)).astype(np.float64)


def frame_overlaps(gt, dt):
    """[num_dt, num_gt] overlaps per metric (bbox, bev, 3d) of one frame."""
    def bev(a):
        return np.concatenate([a["location"][:, [0, 2]], a["dimensions"][:, [0, 2]], a["rotation_y"][:, None]], 1)

    def box7(a):
        return np.concatenate([a["location"], a["dimensions"], a["rotation_y"][:, None]], 1)

    out = [_matrix(image_box_overlap, dt["bbox"], gt["bbox"]),
           _matrix(lambda d, g: rotated_iou(g, d), bev(dt), bev(gt))]
    inter = _matrix(lambda d, g: rotated_intersection(g, d), bev(dt), bev(gt))
    d7, g7 = box7(dt), box7(gt)
    i, j = np.meshgrid(np.arange(len(d7)), np.arange(len(g7)), indexing="ij")
    out.append(box3d_iou(d7[i.ravel()], g7[j.ravel()], inter.ravel().astype(np.float32))
               .reshape(len(d7), len(g7)).astype(np.float64))
    return out


def clean(gt, dt, cls, diff):
    cur = CLASS_NAMES[cls].lower()
    ignored_gt, ignored_dt, dc = [], [], []
    n_valid = 0
    for i in range(len(gt["name"])):
        name = gt["name"][i].lower()
        height = gt["bbox"][i, 3] - gt["bbox"][i, 1]
        if name == cur:
            valid = 1
        elif (cur == "pedestrian" and name == "person_sitting") or (cur == "car" and name == "van"):
            valid = 0
        else:
            valid = -1
        ignore = (gt["occluded"][i] > MAX_OCC[diff] or gt["truncated"][i] > MAX_TRUNC[diff]
                  or height <= MIN_HEIGHT[diff])
        if valid == 1 and not ignore:
            ignored_gt.append(0)
            n_valid += 1
        elif valid == 0 or (ignore and valid == 1):
            ignored_gt.append(1)
        else:
            ignored_gt.append(-1)
        if gt["name"][i] == "DontCare":
            dc.append(gt["bbox"][i])
    for i in range(len(dt["name"])):
        height = abs(dt["bbox"][i, 3] - dt["bbox"][i, 1])
        if height < MIN_HEIGHT[diff]:
            ignored_dt.append(1)
        elif dt["name"][i].lower() == cur:
            ignored_dt.append(0)
        else:
            ignored_dt.append(-1)
    return n_valid, ignored_gt, ignored_dt, np.array(dc).reshape(-1, 4)


def statistics(ov, gt, dt, ign_gt, ign_dt, dc, metric, min_ov, thresh, compute_fp):
    """Returns tp, fp, fn, similarity, tp scores (one frame, one threshold)."""
    nd, ng = len(dt["name"]), len(gt["name"])
    scores = dt["score"]
    assigned = [False] * nd
    below = [compute_fp and scores[j] < thresh for j in range(nd)]
    tp = fp = fn = 0
    tp_scores, deltas = [], []
    for i in range(ng):
        if ign_gt[i] == -1:
            continue
        det, valid_det, max_ov, took_ignored = -1, -10000000, 0.0, False
        for j in range(nd):
            if ign_dt[j] == -1 or assigned[j] or below[j]:
                continue
            o = ov[j, i]
            if not compute_fp and o > min_ov and scores[j] > valid_det:
                det, valid_det = j, scores[j]
            elif compute_fp and o > min_ov and (o > max_ov or took_ignored) and ign_dt[j] == 0:
                max_ov, det, valid_det, took_ignored = o, j, 1, False
            elif compute_fp and o > min_ov and valid_det == -10000000 and ign_dt[j] == 1:
                det, valid_det, took_ignored = j, 1, True
        if valid_det == -10000000 and ign_gt[i] == 0:
            fn += 1
        elif valid_det != -10000000 and (ign_gt[i] == 1 or ign_dt[det] == 1):
            assigned[det] = True
        elif valid_det != -10000000:
            tp += 1
            tp_scores.append(scores[det])
            deltas.append(gt["alpha"][i] - dt["alpha"][det])
            assigned[det] = True
    sim = 0.0
    if compute_fp:
        for j in range(nd):
            if not (assigned[j] or ign_dt[j] == -1 or ign_dt[j] == 1 or below[j]):
                fp += 1
        if metric == 0 and len(dc):
            cover = _matrix(lambda a, b: image_box_overlap(a, b, 0), dt["bbox"], dc)
            for k in range(len(dc)):
                for j in range(nd):
                    if assigned[j] or ign_dt[j] != 0 or below[j]:
                        continue
                    if cover[j, k] > min_ov:
                        assigned[j] = True
                        fp -= 1
        sim = sum((1.0 + np.cos(d)) / 2.0 for d in deltas)
    return tp, fp, fn, sim, tp_scores


def thresholds_loop(scores, num_gt):
    scores = sorted(scores, reverse=True)
    current, out = 0.0, []
    for i, s in enumerate(scores):
        left = (i + 1) / num_gt
        right = (i + 2) / num_gt if i < len(scores) - 1 else left
        if (right - current) < (current - left) and i < len(scores) - 1:
            continue
        out.append(s)
        current += 1 / 40.0
    return out


def loop_reference_result(gt_annos, dt_annos, classes):
    """AP_R40 arrays {metric: [class, difficulty, overlap set]} incl. "aos" when alphas are given."""
    ids = [CLASS_NAMES.index(c) for c in classes]
    overlaps = [frame_overlaps(g, d) for g, d in zip(gt_annos, dt_annos)]
    out = {m: np.zeros((len(ids), 3, 2)) for m in ("bbox", "bev", "3d", "aos")}
    for a, cls in enumerate(ids):
        for diff in range(3):
            cleaned = [clean(g, d, cls, diff) for g, d in zip(gt_annos, dt_annos)]
            num_gt = sum(c[0] for c in cleaned)
            for k in range(2):
                for metric, name in enumerate(("bbox", "bev", "3d")):
                    min_ov = MIN_OVERLAPS[k, metric, cls]
                    scores = []
                    for f, (_, ig, idt, dc) in enumerate(cleaned):
                        scores += statistics(overlaps[f][metric], gt_annos[f], dt_annos[f], ig, idt, dc, metric,
                                             min_ov, 0.0, False)[4]
                    thr = thresholds_loop(scores, num_gt) if scores else []
                    prec, aos = np.zeros(41), np.zeros(41)
                    for t, th in enumerate(thr):
                        tp = fp = sim = 0.0
                        for f, (_, ig, idt, dc) in enumerate(cleaned):
                            s = statistics(overlaps[f][metric], gt_annos[f], dt_annos[f], ig, idt, dc, metric,
                                           min_ov, th, True)
                            tp, fp, sim = tp + s[0], fp + s[1], sim + s[3]
                        prec[t], aos[t] = tp / (tp + fp), sim / (tp + fp)
                    prec = np.array([prec[i:].max() for i in range(41)])
                    aos = np.array([aos[i:].max() for i in range(41)])
                    out[name][a, diff, k] = prec[1:].sum() / 40 * 100
                    if metric == 0:
                        out["aos"][a, diff, k] = aos[1:].sum() / 40 * 100
    return out
