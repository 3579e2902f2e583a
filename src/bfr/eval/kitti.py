"""The official KITTI 3D object evaluation (AP11 and AP_R40; bbox / bev / 3d / aos), exact and fast.

Re-implemented from OpenPCDet ``pcdet/datasets/kitti/kitti_object_eval_python/eval.py``
(``get_official_eval_result``): difficulty filters with their exact boundary comparisons
(``clean_data``), the neighbouring classes (Van for Car, Person_sitting for Pedestrian) and DontCare
regions, the threshold-collection pass and the false-positive pass of ``compute_statistics_jit``, the
41 score thresholds of ``get_thresholds`` and the interpolated precision of ``get_mAP`` /
``get_mAP_R40``, both overlap sets (``min_overlaps``) and the printed table.

How it is fast. The reference loops over frames x thresholds in numba. Here every overlap is
computed once (``bfr.eval.iou``, vectorized over box pairs). Matching is a greedy pass over the
ground truths of a frame in file order; it is run for all frames at once, one ground-truth rank at
a time, on the sparse list of (gt, det) pairs whose overlap passes the threshold. Because a frame's
false-positive pass depends on the score threshold only through *which of its own detections* are
kept, it is evaluated once per distinct detection score of the frame ("levels"), and the totals at
any threshold are cumulative sums of per-level increments. Those increments are per frame, so a
bootstrap resample of frames reuses them with frame weights (``KittiEvaluator.ap``).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Mapping, NamedTuple, Sequence

import numpy as np

# The difficulty filters (Easy, Moderate, Hard) of ``clean_data``, with the KITTI definitions.
from bfr.data.kitti import DIFFICULTIES, MAX_OCCLUSION, MAX_TRUNCATION, MIN_HEIGHT
from bfr.eval.iou import bev_candidates, box3d_iou, image_box_overlap, rotated_intersection, rotated_iou

log = logging.getLogger(__name__)

#: Class ids of the reference evaluator (``class_to_name`` in ``eval.py``).
CLASS_NAMES = ("Car", "Pedestrian", "Cyclist", "Van", "Person_sitting", "Truck")
#: ``min_overlaps`` [overlap set (strict, loose), metric (bbox, bev, 3d), class] of ``eval.py``.
MIN_OVERLAPS = np.array([
    [[0.7, 0.5, 0.5, 0.7, 0.5, 0.7]] * 3,
    [[0.7, 0.5, 0.5, 0.7, 0.5, 0.5], [0.5, 0.25, 0.25, 0.5, 0.25, 0.5], [0.5, 0.25, 0.25, 0.5, 0.25, 0.5]],
])
#: Ground-truth class that is ignored (not missed) when evaluating a class (``clean_data``).
NEIGHBOUR_CLASS = {"car": "van", "pedestrian": "person_sitting"}
METRICS = ("bbox", "bev", "3d")
#: Name of each metric in the result-dict keys (OpenPCDet ``ret_dict``).
KEY_METRICS = {"bbox": "image", "bev": "bev", "3d": "3d", "aos": "aos"}
N_SAMPLE_PTS = 41
#: ``NO_DETECTION`` sentinel of ``compute_statistics_jit``: a score must exceed it to be matched.
_NO_DETECTION = -10000000.0
_BIG = np.iinfo(np.int64).max
#: Columns of the (N, k) fields of an annos dict.
_WIDTH = {"bbox": 4, "dimensions": 3, "location": 3}
ANNO_FIELDS = ("name", "truncated", "occluded", "alpha", "bbox", "dimensions", "location", "rotation_y")


class KittiEvalInputError(ValueError):
    """Evaluator inputs are inconsistent (frame count, negative dimensions, non-finite values).

    ``frame`` is the 0-based frame position, ``row`` the 0-based object row in that frame (or None),
    ``side`` "gt" or "dt".
    """

    def __init__(self, message: str, side: str | None = None, frame: int | None = None, row: int | None = None):
        self.side, self.frame, self.row = side, frame, row
        super().__init__(message)


def class_index(name: str | int) -> int:
    """Index of a class in ``CLASS_NAMES`` (names compared case-insensitively; ints pass through)."""
    if isinstance(name, (int, np.integer)):
        if not 0 <= int(name) < len(CLASS_NAMES):
            raise ValueError(f"class id {name} not in 0..{len(CLASS_NAMES) - 1} ({', '.join(CLASS_NAMES)})")
        return int(name)
    lowered = [c.lower() for c in CLASS_NAMES]
    if str(name).lower() not in lowered:
        raise ValueError(f"unknown KITTI class {name!r}; expected one of {', '.join(CLASS_NAMES)}")
    return lowered.index(str(name).lower())


# ----- flattened annotations --------------------------------------------------------------------
@dataclass
class _Boxes:
    """All objects of one side (gt or dt), concatenated over frames in order."""

    frame: np.ndarray        # (N,) int64 frame position
    name: np.ndarray         # (N,) lower-case class names
    raw_name: np.ndarray     # (N,) names as given (DontCare is matched case-sensitively)
    fields: dict             # field -> concatenated array (dtype of the inputs)
    start: np.ndarray        # (F + 1,) row offsets per frame

    @classmethod
    def stack(cls, annos: Sequence[Mapping[str, np.ndarray]], side: str, with_score: bool) -> "_Boxes":
        keys = ANNO_FIELDS + (("score",) if with_score else ())
        counts = np.array([len(a["name"]) for a in annos], dtype=np.int64)
        fields = {}
        for key in keys[1:]:
            width = _WIDTH.get(key)
            try:
                parts = [a[key] for a in annos]
            except KeyError:
                f = next(i for i, a in enumerate(annos) if key not in a)
                raise KittiEvalInputError(f"{side} frame {f}: annos dict has no field {key!r}", side, f) from None
            rows = np.fromiter((len(p) for p in parts), dtype=np.int64, count=len(parts))
            arr = np.concatenate(parts) if parts else np.zeros((0, width) if width else 0)
            shape_ok = arr.ndim == (2 if width else 1) and (not width or arr.shape[1] == width)
            if (rows != counts).any() or not shape_ok:
                f = int(np.flatnonzero((rows != counts) | np.array(
                    [np.shape(p)[1:] != ((width,) if width else ()) for p in parts]))[0])
                raise KittiEvalInputError(f"{side} frame {f}: field {key!r} has shape {np.shape(parts[f])}, "
                                          f"expected ({counts[f]}{', ' + str(width) if width else ''})", side, f)
            fields[key] = arr
        raw = np.concatenate([np.asarray(a["name"]).astype(str) for a in annos]) if annos else np.zeros(0, str)
        start = np.concatenate([[0], np.cumsum(counts)])
        boxes = cls(np.repeat(np.arange(len(annos)), counts), np.char.lower(raw), raw, fields, start)
        boxes._validate(side)
        return boxes

    def _validate(self, side: str) -> None:
        dontcare = self.raw_name == "DontCare"
        for key, arr in self.fields.items():
            bad = ~np.isfinite(np.asarray(arr, dtype=np.float64))
            if bad.ndim > 1:
                bad = bad.any(axis=1)
            if bad.any():
                self._raise(side, int(np.flatnonzero(bad)[0]), f"non-finite {key}")
        neg = (np.asarray(self.fields["dimensions"]) < 0).any(axis=1) & ~dontcare
        if neg.any():
            i = int(np.flatnonzero(neg)[0])
            self._raise(side, i, f"negative dimensions {self.fields['dimensions'][i].tolist()} (l, h, w) "
                        f"for a {self.raw_name[i]!r} object")

    def _raise(self, side: str, i: int, what: str) -> None:
        f = int(self.frame[i])
        row = i - int(self.start[f])
        raise KittiEvalInputError(f"{side} frame {f} row {row}: {what}", side, f, row)

    def __len__(self) -> int:
        return len(self.frame)


def _pairs(dt: _Boxes, gt_rows: np.ndarray, gt_frame: np.ndarray, n_frames: int) -> tuple[np.ndarray, np.ndarray]:
    """All (dt row, gt row) pairs of the same frame for the gt rows ``gt_rows`` (sorted by frame)."""
    nd = np.diff(dt.start)
    ng = np.bincount(gt_frame, minlength=n_frames)
    gstart = np.concatenate([[0], np.cumsum(ng)])
    npairs = nd * ng
    total = int(npairs.sum())
    frame = np.repeat(np.arange(n_frames), npairs)
    within = np.arange(total) - np.repeat(np.concatenate([[0], np.cumsum(npairs)[:-1]]), npairs)
    per = ng[frame]
    d = dt.start[frame] + within // np.maximum(per, 1)
    g = gt_rows[gstart[frame] + within % np.maximum(per, 1)]
    return d, g


# ----- per-combination statistics ----------------------------------------------------------------
@dataclass
class ComboStats:
    """What AP needs for one (class, difficulty, metric, min_overlap), split per frame.

    ``tp_frame``/``tp_score``: true positives of the threshold-collection pass; ``n_valid_gt`` (F,);
    increments ``inc_*`` sorted by ``inc_cutoff`` descending: adding the detections of score >=
    cutoff of frame ``inc_frame`` changes TP/FP/FN/similarity by ``inc_tp`` ... (all frames start
    with FN = n_valid_gt and nothing else).
    """

    tp_frame: np.ndarray
    tp_score: np.ndarray
    n_valid_gt: np.ndarray
    inc_frame: np.ndarray
    inc_cutoff: np.ndarray
    inc_tp: np.ndarray
    inc_fp: np.ndarray
    inc_fn: np.ndarray
    inc_sim: np.ndarray
    neg_cutoff: np.ndarray = field(init=False)

    def __post_init__(self):
        order = np.argsort(-self.inc_cutoff, kind="stable")
        for name in ("inc_frame", "inc_cutoff", "inc_tp", "inc_fp", "inc_fn", "inc_sim"):
            setattr(self, name, getattr(self, name)[order])
        self.neg_cutoff = -self.inc_cutoff
        order = np.argsort(-self.tp_score, kind="stable")  # descending, as get_thresholds walks them
        self.tp_frame, self.tp_score = self.tp_frame[order], self.tp_score[order]

    def curves(self, weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Interpolated (precision, recall, aos) ``(41,)`` each; ``weights`` (F,) integer frame
        multiplicities (a bootstrap resample), None for every frame once."""
        if weights is None:
            scores, num_gt = self.tp_score, int(self.n_valid_gt.sum())
            w_inc = None
        else:
            scores = np.repeat(self.tp_score, weights[self.tp_frame].astype(np.int64))
            num_gt = int(np.dot(weights, self.n_valid_gt))
            w_inc = weights[self.inc_frame]
        thresholds = _thresholds_sorted(scores, num_gt)
        precision, recall, aos = (np.zeros(N_SAMPLE_PTS) for _ in range(3))
        if len(thresholds):
            n = np.searchsorted(self.neg_cutoff, -thresholds, side="right")
            totals = []
            for inc in (self.inc_tp, self.inc_fp, self.inc_fn, self.inc_sim):
                vals = inc if w_inc is None else inc * w_inc
                cum = np.concatenate([[0.0], np.cumsum(vals, dtype=np.float64)])
                totals.append(cum[n])
            tp, fp, fn, sim = totals
            fn = fn + num_gt
            k = len(thresholds)
            with np.errstate(divide="ignore", invalid="ignore"):
                recall[:k] = tp / (tp + fn)
                precision[:k] = tp / (tp + fp)
                aos[:k] = sim / (tp + fp)
        envelope = [np.maximum.accumulate(a[::-1])[::-1] for a in (precision, recall, aos)]
        return envelope[0], envelope[1], envelope[2]


def get_thresholds(scores: np.ndarray, num_gt: int, num_sample_pts: int = N_SAMPLE_PTS) -> np.ndarray:
    """Score thresholds at recall ~ k/40 (OpenPCDet ``eval.py`` ``get_thresholds``).

    Walking the scores in descending order, score i is skipped while ``r - current < current - l``
    with ``l = (i+1)/num_gt``, ``r = (i+2)/num_gt`` (the last score is always kept); each kept score
    advances ``current`` by ``1 / (num_sample_pts - 1)``.
    """
    return _thresholds_sorted(np.sort(np.asarray(scores, dtype=np.float64))[::-1], num_gt, num_sample_pts)


def _thresholds_sorted(s: np.ndarray, num_gt: int, num_sample_pts: int = N_SAMPLE_PTS) -> np.ndarray:
    """``get_thresholds`` on scores already sorted descending. The keep test is monotone in i
    (``r - current`` grows, ``current - l`` shrinks), so each next kept index is a bisection with
    the same float64 expressions as the reference loop."""
    n = len(s)
    out, current, p, step = [], 0.0, 0, 1 / (num_sample_pts - 1.0)
    while p < n:
        lo, hi = p, n - 1  # the last score is always kept
        while lo < hi:
            mid = (lo + hi) // 2
            if ((mid + 2) / num_gt - current) >= (current - (mid + 1) / num_gt):
                hi = mid
            else:
                lo = mid + 1
        out.append(s[lo])
        current += step
        p = lo + 1
    return np.array(out, dtype=np.float64)


def ap11(precision: np.ndarray) -> float:
    """11-point AP: precision at indices 0, 4, ..., 40 summed in order, / 11 * 100 (``get_mAP``)."""
    total = 0.0
    for i in range(0, len(precision), 4):
        total = total + precision[i]
    return float(total / 11 * 100)


def ap_r40(precision: np.ndarray) -> float:
    """AP_R40: precision at indices 1..40 summed in order, / 40 * 100 (``get_mAP_R40``)."""
    total = 0.0
    for i in range(1, len(precision)):
        total = total + precision[i]
    return float(total / 40 * 100)


def _greedy(rank, inst, det, state, kept, ov, score, det_ign, n_state, by_overlap) -> np.ndarray:
    """Greedy assignment of ``compute_statistics_jit`` for many independent instances at once.

    Items are candidate (gt, det) pairs of an instance (a frame at one score level). Ground truths
    are visited in ``rank`` order (file order within the frame); each takes, among its items whose
    det is kept and not yet assigned in that instance, the highest score (``by_overlap=False``,
    threshold-collection pass) or the highest overlap among non-ignored dets, else the first
    ignored det (FP pass); ties keep the first det. Returns the boolean mask of chosen items.
    """
    chosen = np.zeros(len(rank), dtype=bool)
    if not len(rank):
        return chosen
    assigned = np.zeros(n_state, dtype=bool)
    order = np.lexsort((det, inst, rank))
    bounds = np.concatenate([[0], np.flatnonzero(np.diff(rank[order])) + 1, [len(order)]])
    for s, e in zip(bounds[:-1], bounds[1:]):
        idx = order[s:e]
        avail = kept[idx] & ~assigned[state[idx]]
        ins = inst[idx]
        starts = np.flatnonzero(np.concatenate([[True], ins[1:] != ins[:-1]]))
        mark = np.zeros(len(idx), dtype=np.int64)
        mark[starts] = 1
        group = np.cumsum(mark) - 1
        if by_overlap:
            val = np.where(avail & (det_ign[idx] == 0), ov[idx], -np.inf)
        else:
            val = np.where(avail & (score[idx] > _NO_DETECTION), score[idx], -np.inf)
        gmax = np.maximum.reduceat(val, starts)
        pos = np.arange(len(idx))
        pick = np.minimum.reduceat(np.where((val == gmax[group]) & (val > -np.inf), pos, _BIG), starts)
        if by_overlap:
            fallback = np.minimum.reduceat(np.where(avail & (det_ign[idx] == 1), pos, _BIG), starts)
            pick = np.where(pick < _BIG, pick, fallback)
        sel = idx[pick[pick < _BIG]]
        chosen[sel] = True
        assigned[state[sel]] = True
    return chosen


# ----- the evaluator ------------------------------------------------------------------------------
@dataclass
class KittiResult:
    """AP arrays [class, difficulty, overlap set] per metric ("bbox", "bev", "3d", "aos") for AP11
    and AP_R40, the classes evaluated, whether AOS was computed and the ground-truth counts."""

    classes: tuple[int, ...]
    ap11: dict[str, np.ndarray]
    ap_r40: dict[str, np.ndarray]
    compute_aos: bool
    #: valid (not ignored) ground truths [class, difficulty]
    n_gt: np.ndarray | None = None

    def ceiling_notes(self) -> list[str]:
        """``ceiling_notes`` for every evaluated class and difficulty (empty when none is capped)."""
        if self.n_gt is None:
            return []
        return ceiling_notes({f"{CLASS_NAMES[c]} {diff}": int(self.n_gt[j, d])
                              for j, c in enumerate(self.classes) for d, diff in enumerate(DIFFICULTIES)})

    def ret_dict(self) -> dict[str, float]:
        """OpenPCDet's ``ret_dict``: ``{Cls}_{3d,bev,image,aos}/{easy,moderate,hard}_R40`` (strict set)."""
        out = {}
        for j, c in enumerate(self.classes):
            for metric in ("3d", "bev", "bbox") + (("aos",) if self.compute_aos else ()):
                for d, diff in enumerate(DIFFICULTIES):
                    out[f"{CLASS_NAMES[c]}_{KEY_METRICS[metric]}/{diff}_R40"] = float(self.ap_r40[metric][j, d, 0])
        return out

    def table(self) -> str:
        """The KITTI-format result text OpenPCDet's ``get_official_eval_result`` prints."""
        lines = []
        for j, c in enumerate(self.classes):
            for k in range(MIN_OVERLAPS.shape[0]):
                thr = ", ".join(f"{v:.2f}" for v in MIN_OVERLAPS[k, :, c])
                for label, aps in (("AP", self.ap11), ("AP_R40", self.ap_r40)):
                    lines.append(f"{CLASS_NAMES[c]} {label}@{thr}:")
                    for metric, name in (("bbox", "bbox"), ("bev", "bev "), ("3d", "3d  ")):
                        lines.append(f"{name} AP:" + ", ".join(f"{aps[metric][j, d, k]:.4f}" for d in range(3)))
                    if self.compute_aos:
                        lines.append("aos  AP:" + ", ".join(f"{aps['aos'][j, d, k]:.2f}" for d in range(3)))
        return "\n".join(lines) + "\n"


class KittiEvaluator:
    """Overlaps and matching statistics of one detection set against its ground truth.

    ``gt_annos`` / ``dt_annos``: equal-length lists of annos dicts (``bfr.data.kitti.read_label``
    layout: dimensions l, h, w; location bottom centre in rectified camera coordinates).
    Statistics per (class, difficulty, metric, overlap) are computed on first use and cached.
    """

    def __init__(self, gt_annos: Sequence[Mapping[str, np.ndarray]], dt_annos: Sequence[Mapping[str, np.ndarray]],
                 classes: Sequence[str | int] = ("Car",)):
        if len(gt_annos) != len(dt_annos):
            raise KittiEvalInputError(
                f"ground truth has {len(gt_annos)} frames but detections have {len(dt_annos)}; "
                "they must list the same frames in the same order")
        self.classes = tuple(class_index(c) for c in classes)
        self.n_frames = len(gt_annos)
        self.gt = _Boxes.stack(gt_annos, "gt", with_score=False)
        self.dt = _Boxes.stack(dt_annos, "dt", with_score=True)
        self.compute_aos = False  # OpenPCDet: decided by the first non-empty detection anno
        for a in dt_annos:
            if len(a["alpha"]):
                self.compute_aos = bool(np.asarray(a["alpha"])[0] != -10)
                break
        self._cache: dict[tuple, ComboStats] = {}
        self._ignored_cache: dict[tuple, tuple] = {}
        self._overlaps()

    # overlaps, computed once for every metric
    def _overlaps(self) -> None:
        gt, dt, F = self.gt, self.dt, self.n_frames
        relevant = {CLASS_NAMES[c].lower() for c in self.classes}
        relevant |= {NEIGHBOUR_CLASS[n] for n in relevant if n in NEIGHBOUR_CLASS}
        rows = np.flatnonzero(np.isin(gt.name, sorted(relevant)))
        d, g = _pairs(dt, rows, gt.frame[rows], F)
        gf, df = gt.fields, dt.fields
        bbox = image_box_overlap(df["bbox"][d], gf["bbox"][g]).astype(df["bbox"].dtype).astype(np.float64)
        dt_bev = np.concatenate([df["location"][:, [0, 2]], df["dimensions"][:, [0, 2]], df["rotation_y"][:, None]], 1)
        gt_bev = np.concatenate([gf["location"][:, [0, 2]], gf["dimensions"][:, [0, 2]], gf["rotation_y"][:, None]], 1)
        near = np.flatnonzero(bev_candidates(gt_bev[g], dt_bev[d]))
        inter = rotated_intersection(gt_bev[g[near]], dt_bev[d[near]])
        bev = np.zeros(len(d))
        bev[near] = rotated_iou(gt_bev[g[near]], dt_bev[d[near]], inter)
        dt_3d = np.concatenate([df["location"], df["dimensions"], df["rotation_y"][:, None]], 1)
        gt_3d = np.concatenate([gf["location"], gf["dimensions"], gf["rotation_y"][:, None]], 1)
        d3 = np.zeros(len(d))
        d3[near] = box3d_iou(dt_3d[d[near]], gt_3d[g[near]], inter.astype(np.float32))
        self._pair_ov = {}
        for m, ov in zip(METRICS, (bbox, bev, d3)):
            keep = np.flatnonzero(ov > 0)
            self._pair_ov[m] = (d[keep], g[keep], ov[keep])
        # DontCare regions: largest intersection / detection-area per detection (metric 0 only)
        dc = np.flatnonzero(gt.raw_name == "DontCare")
        dd, dg = _pairs(dt, dc, gt.frame[dc], F)
        cover = image_box_overlap(df["bbox"][dd], gf["bbox"][dg].astype(np.float64), criterion=0)
        self._dc_cover = np.zeros(len(dt))
        np.maximum.at(self._dc_cover, dd, cover.astype(df["bbox"].dtype).astype(np.float64))
        log.debug("overlaps: %d pairs, %d rotated, %d DontCare pairs", len(d), len(near), len(dd))

    def _ignored(self, c: int, difficulty: int) -> tuple[np.ndarray, np.ndarray]:
        """OpenPCDet ``clean_data``: ignored_gt (G,) and ignored_det (D,) in {-1, 0, 1}."""
        if (c, difficulty) not in self._ignored_cache:
            self._ignored_cache[c, difficulty] = self._clean(c, difficulty)
        return self._ignored_cache[c, difficulty]

    def _clean(self, c: int, difficulty: int) -> tuple[np.ndarray, np.ndarray]:
        gt, dt = self.gt, self.dt
        cls = CLASS_NAMES[c].lower()
        valid = np.where(gt.name == cls, 1, np.where(gt.name == NEIGHBOUR_CLASS.get(cls, "\0"), 0, -1))
        bbox = gt.fields["bbox"]
        height = bbox[:, 3] - bbox[:, 1]
        ignore = ((np.asarray(gt.fields["occluded"], dtype=np.float64) > MAX_OCCLUSION[difficulty])
                  | (np.asarray(gt.fields["truncated"], dtype=np.float64) > MAX_TRUNCATION[difficulty])
                  | (height <= MIN_HEIGHT[difficulty]))
        ignored_gt = np.where((valid == 1) & ~ignore, 0, np.where((valid == 0) | ((valid == 1) & ignore), 1, -1))
        dbox = dt.fields["bbox"]
        dheight = np.abs(dbox[:, 3] - dbox[:, 1])
        ignored_dt = np.where(dheight < MIN_HEIGHT[difficulty], 1, np.where(dt.name == cls, 0, -1))
        return ignored_gt, ignored_dt

    def stats(self, c: int, difficulty: int, metric: str, min_overlap: float) -> ComboStats:
        """Per-frame matching statistics for one class id, difficulty index, metric, overlap."""
        key = (c, difficulty, metric, float(min_overlap))
        if key not in self._cache:
            self._cache[key] = self._compute_stats(*key)
        return self._cache[key]

    def _compute_stats(self, c: int, difficulty: int, metric: str, min_overlap: float) -> ComboStats:
        F, gt, dt = self.n_frames, self.gt, self.dt
        ign_gt, ign_dt = self._ignored(c, difficulty)
        n_valid_gt = np.bincount(gt.frame[ign_gt == 0], minlength=F)
        pd, pg, pov = self._pair_ov[metric]
        e = np.flatnonzero((pov > min_overlap) & (ign_gt[pg] != -1) & (ign_dt[pd] != -1))
        order = np.lexsort((pd[e], pg[e]))
        ed, eg, eov = pd[e][order], pg[e][order], pov[e][order]
        ef = gt.frame[eg]
        score = np.asarray(dt.fields["score"], dtype=np.float64)
        # rank of each edge's gt among the frame's gts that have edges (file order)
        ugt, g_of_e = np.unique(eg, return_inverse=True)
        ugt_frame = gt.frame[ugt]
        first = np.searchsorted(ugt_frame, ugt_frame, side="left")
        rank = (np.arange(len(ugt)) - first)[g_of_e]
        # the frame's detections that have edges: state slots, levels = their distinct scores
        udt, d_of_e = np.unique(ed, return_inverse=True)
        udt_frame = dt.frame[udt]
        u_local = (np.arange(len(udt)) - np.searchsorted(udt_frame, udt_frame, side="left"))[d_of_e]
        n_u = np.bincount(udt_frame, minlength=F)
        det_ign, gt_ign = ign_dt[ed], ign_gt[eg]
        valid_edge_gt = np.bincount(ugt_frame[ign_gt[ugt] == 0], minlength=F)

        # threshold-collection pass: one instance per frame, every detection kept
        chosen = _greedy(rank, ef, ed, udt.searchsorted(ed), np.ones(len(ed), bool), eov, score[ed],
                         det_ign, len(udt), by_overlap=False)
        tp = chosen & (gt_ign == 0) & (det_ign == 0)
        tp_frame, tp_score = ef[tp], score[ed[tp]]

        # FP pass at every score level of every frame
        lv_frame, lv_cut = np.unique(np.stack([udt_frame, -score[udt]]), axis=1) if len(udt) else (
            np.zeros((2, 0)))
        lv_frame = lv_frame.astype(np.int64)
        lv_cut = -lv_cut
        n_lv = np.bincount(lv_frame, minlength=F)
        lv_start = np.concatenate([[0], np.cumsum(n_lv)])
        reps = n_lv[ef]
        item_e = np.repeat(np.arange(len(ed)), reps)
        local_lv = np.arange(len(item_e)) - np.repeat(np.cumsum(reps) - reps, reps)
        item_inst = lv_start[ef][item_e] + local_lv
        state_base = np.concatenate([[0], np.cumsum(n_lv * n_u)])
        item_state = state_base[ef][item_e] + local_lv * n_u[ef][item_e] + u_local[item_e]
        item_kept = score[ed][item_e] >= lv_cut[item_inst]
        chosen = _greedy(rank[item_e], item_inst, ed[item_e], item_state, item_kept, eov[item_e],
                         score[ed][item_e], det_ign[item_e], int(state_base[-1]), by_overlap=True)
        ce = item_e[chosen]
        ci = item_inst[chosen]
        is_tp = (gt_ign[ce] == 0) & (det_ign[ce] == 0)
        n_inst = len(lv_frame)
        lv_tp = np.bincount(ci[is_tp], minlength=n_inst).astype(np.float64)
        lv_fn = valid_edge_gt[lv_frame] - np.bincount(ci[gt_ign[ce] == 0], minlength=n_inst)
        covered = self._dc_cover > min_overlap if metric == "bbox" else np.zeros(len(dt), bool)
        lv_assigned = np.bincount(ci[(det_ign[ce] == 0) & ~covered[ed[ce]]], minlength=n_inst)
        alpha_gt = gt.fields["alpha"][eg[ce]]
        alpha_dt = dt.fields["alpha"][ed[ce]]
        delta = np.asarray(alpha_gt - alpha_dt, dtype=np.float64)
        lv_sim = np.bincount(ci[is_tp], weights=(1.0 + np.cos(delta[is_tp])) / 2.0, minlength=n_inst)
        first_lv = np.isin(np.arange(n_inst), lv_start[:-1])

        def step(v, start):  # increment of a per-level quantity over the previous level of the frame
            prev = np.concatenate([[0], v[:-1]]).astype(np.float64)
            prev[first_lv] = start[first_lv] if np.ndim(start) else start
            return v - prev

        fp_dets = np.flatnonzero((ign_dt == 0) & ~covered)
        zeros_fp = np.zeros(len(fp_dets))
        return ComboStats(
            tp_frame=tp_frame, tp_score=tp_score, n_valid_gt=n_valid_gt,
            inc_frame=np.concatenate([lv_frame, dt.frame[fp_dets]]),
            inc_cutoff=np.concatenate([lv_cut, score[fp_dets]]),
            inc_tp=np.concatenate([step(lv_tp, 0.0), zeros_fp]),
            inc_fp=np.concatenate([-step(lv_assigned, 0.0), np.ones(len(fp_dets))]),
            inc_fn=np.concatenate([step(lv_fn, valid_edge_gt[lv_frame].astype(np.float64)), zeros_fp]),
            inc_sim=np.concatenate([step(lv_sim, 0.0), zeros_fp]),
        )

    def ap(self, c: int, difficulty: int, metric: str, overlap_set: int = 0,
           weights: np.ndarray | None = None) -> tuple[float, float]:
        """(AP11, AP_R40) of one class id / difficulty / metric ("bbox", "bev", "3d", "aos")."""
        base = "bbox" if metric == "aos" else metric
        o = MIN_OVERLAPS[overlap_set, METRICS.index(base), c]
        precision, _, aos = self.stats(c, difficulty, base, o).curves(weights)
        curve = aos if metric == "aos" else precision
        return ap11(curve), ap_r40(curve)

    def metric(self, key: str, weights: np.ndarray | None = None) -> float:
        """One number by metric key (``parse_metric``: ``"Car_3d/moderate_R40"``,
        ``"Car_3d@0.5/moderate_R40"``, ...); ``weights`` (F,) as in ``ComboStats.curves``."""
        k = parse_metric(key)
        return self.ap(k.class_id, k.difficulty, k.metric, k.overlap_set, weights)[0 if k.kind == "AP11" else 1]

    def n_gt(self, c: int, difficulty: int) -> int:
        """Valid (not ignored) ground truths of class id ``c`` at a difficulty index."""
        return int((self._ignored(c, difficulty)[0] == 0).sum())

    def result(self) -> KittiResult:
        """Every AP of ``get_official_eval_result`` for the evaluator's classes."""
        metrics = METRICS + (("aos",) if self.compute_aos else ())
        shape = (len(self.classes), 3, MIN_OVERLAPS.shape[0])
        a11 = {m: np.zeros(shape) for m in metrics}
        a40 = {m: np.zeros(shape) for m in metrics}
        for j, c in enumerate(self.classes):
            for d in range(3):
                for k in range(shape[2]):
                    for m in metrics:
                        a11[m][j, d, k], a40[m][j, d, k] = self.ap(c, d, m, k)
        n_gt = np.array([[self.n_gt(c, d) for d in range(3)] for c in self.classes], dtype=np.int64)
        return KittiResult(self.classes, a11, a40, self.compute_aos, n_gt.reshape(len(self.classes), 3))


def evaluate(gt_annos: Sequence[Mapping[str, np.ndarray]], dt_annos: Sequence[Mapping[str, np.ndarray]],
             classes: Sequence[str | int] = ("Car",)) -> dict[str, float]:
    """OpenPCDet's ``ret_dict`` (``"Car_3d/moderate_R40"``, ...; AP_R40, strict overlaps) for the
    frames ``gt_annos[i]`` / ``dt_annos[i]``. ``evaluate_full`` also gives AP11, the loose set, the table."""
    return evaluate_full(gt_annos, dt_annos, classes).ret_dict()


def evaluate_full(gt_annos: Sequence[Mapping[str, np.ndarray]], dt_annos: Sequence[Mapping[str, np.ndarray]],
                  classes: Sequence[str | int] = ("Car",)) -> KittiResult:
    """All APs (``KittiResult``: AP11 and AP_R40 arrays, ``.ret_dict()``, ``.table()``)."""
    res = KittiEvaluator(gt_annos, dt_annos, classes).result()
    log.debug("KITTI evaluation of %d frames, classes %s", len(gt_annos),
              ", ".join(CLASS_NAMES[c] for c in res.classes))
    return res


def eval_table(gt_annos, dt_annos, classes: Sequence[str | int] = ("Car",)) -> str:
    """The KITTI-format printed table (``get_official_eval_result``'s result string)."""
    return evaluate_full(gt_annos, dt_annos, classes).table()


class MetricKey(NamedTuple):
    """A parsed metric key: class id, difficulty index, metric (bbox, bev, 3d, aos), "R40" or "AP11",
    and the overlap set (0 strict, 1 loose; ``MIN_OVERLAPS``)."""

    class_id: int
    difficulty: int
    metric: str
    kind: str
    overlap_set: int


def parse_metric(key: str) -> MetricKey:
    """``"Car_3d/moderate_R40"`` (strict overlaps, OpenPCDet's ``ret_dict`` keys) or, naming the IoU
    threshold, ``"Car_3d@0.5/moderate_R40"`` (the loose set's 0.5 for Car) -> ``MetricKey``.
    Metric part image/bbox, bev, 3d or aos; AP suffix ``_R40`` or ``_AP11``; the threshold must be one
    of the class's two overlap sets."""
    try:
        head, tail = key.split("/")
        head, at, threshold = head.partition("@")
        cls, metric = head.rsplit("_", 1)
        diff, kind = tail.rsplit("_", 1)
        metric = {"image": "bbox"}.get(metric, metric)
        if metric not in METRICS + ("aos",) or diff not in DIFFICULTIES or kind not in ("R40", "AP11"):
            raise ValueError
        c = class_index(cls)
        overlap_set = 0
        if at:
            sets = MIN_OVERLAPS[:, METRICS.index("bbox" if metric == "aos" else metric), c]
            matches = np.flatnonzero(np.isclose(sets, float(threshold)))
            if not len(matches):
                raise ValueError
            overlap_set = int(matches[0])
        return MetricKey(c, DIFFICULTIES.index(diff), metric, kind, overlap_set)
    except ValueError:
        raise ValueError(f"bad KITTI metric key {key!r}; expected e.g. 'Car_3d/moderate_R40' or "
                         "'Car_3d@0.5/moderate_R40' (metric image|bev|3d|aos, optional @IoU threshold of the "
                         "class's strict or loose overlap set, difficulty easy|moderate|hard, suffix "
                         "R40|AP11)") from None


def parse_key(key: str) -> tuple[int, int, str, str]:
    """``"Car_3d/moderate_R40"`` -> (class id, difficulty index, metric, "R40"): ``parse_metric``
    without the overlap set, for strict-set keys."""
    return tuple(parse_metric(key))[:4]


def metric_label(key: str) -> str:
    """Display name of a metric key: ``"Car_3d@0.5/moderate_R40"`` -> ``"Car 3D@0.5 AP_R40 (moderate)"``."""
    k = parse_metric(key)
    base = "bbox" if k.metric == "aos" else k.metric
    threshold = MIN_OVERLAPS[k.overlap_set, METRICS.index(base), k.class_id]
    name = {"bbox": "2D", "bev": "BEV", "3d": "3D", "aos": "AOS"}[k.metric]
    kind = "AP_R40" if k.kind == "R40" else "AP11"
    return f"{CLASS_NAMES[k.class_id]} {name}@{threshold:g} {kind} ({DIFFICULTIES[k.difficulty]})"


def ap_r40_ceiling(n_gt: int) -> float:
    """The highest AP_R40 (in %) the official evaluation can give with ``n_gt`` valid ground truths.

    ``get_thresholds`` keeps score i unless ``(i+2)/n - c < c - (i+1)/n``, where ``c`` grows by 1/40
    per kept score. With ``n < 41`` every step 1/n of the recall exceeds the step 1/40 of ``c``, so
    ``c <= i/40 < (i+1)/n`` and the right side is negative: every true positive becomes a threshold
    and there are at most ``n`` thresholds (one per true positive). Precision is filled at indices
    ``0 .. n_thresholds-1`` only and AP_R40 sums indices 1..40 over 40, so
    ``AP_R40 <= (n - 1) / 40 * 100``, reached by ``n`` perfect detections. From 41 on the cap is 100.
    """
    return float(min(max(n_gt - 1, 0), N_SAMPLE_PTS - 1) / (N_SAMPLE_PTS - 1) * 100)


def ceiling_notes(n_gt: Mapping[str, int]) -> list[str]:
    """One sentence per ``{"Car moderate": n_gt}`` entry whose AP_R40 is capped below 100
    (``ap_r40_ceiling``); empty when every count reaches 41."""
    return [f"{what}: only {n} ground truths (< {N_SAMPLE_PTS}), so AP_R40 cannot exceed "
            f"{ap_r40_ceiling(n):.2f} with the official threshold sampling; score more frames"
            for what, n in n_gt.items() if n < N_SAMPLE_PTS]

