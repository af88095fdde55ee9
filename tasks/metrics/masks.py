"""Scores of 2D semantic masks and 3D semantic instances against ground truth.

* 2D mIoU / mAcc under the ScanNet rules of ``tasks.metrics.semantic`` (20 classes; ground truth
  outside them ignored; an unlabelled or non-benchmark prediction on a valid pixel is an error),
  pooled over all keyframes of all scenes, with the *coverage* beside it: the share of valid
  ground-truth pixels that the masks label at all (R* and propagated masks trade coverage for
  precision, and the mIoU counts what they leave unlabelled as errors).
* Cross-view consistency: for each ground-truth instance of a benchmark class, its
  *observations* are the keyframes where it covers >= ``min_pixels`` pixels and the masks label
  >= ``min_labelled_share`` of them; an observation's label is the majority predicted label
  over those labelled pixels, the instance's overall label the majority over all its labelled
  pixels of all observations. Consistency of an instance = share of its observations whose label
  is the overall one; ``consistency`` is the mean over instances with >= 2 observations
  (``pooled_consistency`` pools observations). Label switches: changes of the observation
  label between consecutive observations, per instance.
* 3D instance AP (``instance_ap``) following ScanNet's
  ``BenchmarkScripts/3d_evaluation/evaluate_semantic_instance.py``: the 18 classes without wall
  and floor (``INSTANCE_CLASS_IDS``); ground-truth and predicted instances with fewer than
  ``min_region_size`` = 100 vertices ignored; per class and overlap threshold, over all scenes
  pooled: each ground-truth instance takes the first not-yet-used prediction of its class
  with IoU > threshold (in prediction order) as its true positive; further predictions over the
  threshold on the same ground truth are false positives with the lower score; a prediction
  matching nothing is a false positive unless more than the threshold's share of it lies on
  ignored ground truth: void vertices (ground truth not of the 18 classes: wall, floor,
  unannotated, any other id) plus same-class instances below the minimum size; AP is the
  script's precision-recall integration. Reported: AP50, AP25 and AP (mean over 0.5:0.05:0.9),
  each the mean over classes that have ground truth (a class without any is NaN whatever was
  predicted; one with ground truth and no prediction scores 0). No distance thresholds (the script's defaults are
  inf / -inf). The void mask is the current script's ``np.logical_not(np.in1d(gt_ids // 1000,
  VALID_CLASS_IDS))``; an older revision had ``np.in1d(gt_ids, VALID_CLASS_IDS)``, which on ids
  encoded label * 1000 + instance selects no vertex (predictions on walls were false positives).
  ``labelfusion_ap`` scores the label-fusion instances carried onto the ground-truth vertices.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterable, Sequence

import numpy as np

from tasks.segmentation.labels import SCANNET20_IDS
from tasks.metrics.semantic import confusion_matrix, macc, miou, overall_accuracy, sum_confusions

VERSION = "2"  # 2: void ground truth ignored in instance AP, as the current ScanNet script

INSTANCE_CLASS_IDS = (3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 14, 16, 24, 28, 33, 34, 36, 39)
AP_OVERLAPS = tuple(np.round(np.append(np.arange(0.5, 0.95, 0.05), 0.25), 2))


# --------------------------------------------------------------------------- 2D semantic
class MaskScorer:
    """Pools the 2D confusion matrix and coverage of one method over keyframes / scenes."""

    def __init__(self, class_ids: Sequence[int] = SCANNET20_IDS):
        self.class_ids = tuple(class_ids)
        self.confusions: list[np.ndarray] = []
        self.valid_px = 0
        self.labelled_px = 0

    def add(self, gt_labels: np.ndarray, pred_labels: np.ndarray) -> None:
        gt, pred = np.asarray(gt_labels), np.asarray(pred_labels)
        if gt.shape != pred.shape:
            raise ValueError(f"ground truth {gt.shape} and prediction {pred.shape} differ in shape")
        self.confusions.append(confusion_matrix(gt, pred, self.class_ids))
        valid = np.isin(gt, self.class_ids)
        self.valid_px += int(valid.sum())
        self.labelled_px += int((pred[valid] > 0).sum())

    @property
    def confusion(self) -> np.ndarray:
        return sum_confusions(self.confusions)

    def scores(self) -> dict:
        """``miou``, ``macc``, ``overall_accuracy`` (ScanNet rules) and ``coverage``."""
        if not self.confusions:
            return dict(miou=float("nan"), macc=float("nan"), overall_accuracy=float("nan"), coverage=float("nan"))
        m = self.confusion
        cov = self.labelled_px / self.valid_px if self.valid_px else float("nan")
        return dict(miou=miou(m), macc=macc(m), overall_accuracy=overall_accuracy(m), coverage=cov)


def mask_scores(gt_labels: Iterable[np.ndarray], pred_labels: Iterable[np.ndarray]) -> dict:
    """ScanNet-rule scores and coverage of predicted label maps against ground-truth ones."""
    s = MaskScorer()
    for g, p in zip(gt_labels, pred_labels):
        s.add(g, p)
    return s.scores()


# --------------------------------------------------------------------------- consistency
@dataclass(frozen=True)
class ConsistencyParams:
    """``min_pixels`` (200, for 320x240 images) a ground-truth instance must cover in a
    keyframe, ``min_labelled_share`` (0.5) of them the masks must label, for an observation;
    instances of ``class_ids`` (the 20 benchmark classes) are scored."""

    min_pixels: int = 200
    min_labelled_share: float = 0.5
    class_ids: tuple = SCANNET20_IDS


@dataclass
class ConsistencyResult:
    consistency: float  # mean over instances with >= 2 observations
    pooled_consistency: float  # over all their observations
    mean_switches: float  # label switches per instance (>= 2 observations)
    num_instances: int
    per_instance: dict = field(default_factory=dict)  # (scene, gt id) -> (labels per observation, overall)


def _majority(x: np.ndarray) -> int:
    return int(np.bincount(x).argmax())


class ConsistencyTracker:
    """Collects observations keyframe by keyframe; ``scene`` keys instances of several scenes."""

    def __init__(self, params: ConsistencyParams = ConsistencyParams()):
        self.params = params
        self._obs: dict = {}  # key -> list of label arrays (labelled predicted pixels)

    def add(self, gt_labels: np.ndarray, gt_instances: np.ndarray, pred_labels: np.ndarray, scene: object = 0) -> None:
        P = self.params
        gl, gi, pl = np.asarray(gt_labels), np.asarray(gt_instances), np.asarray(pred_labels).astype(np.int64)
        ids, counts = np.unique(gi[gi > 0], return_counts=True)
        for g, n in zip(ids, counts):
            if n < P.min_pixels:
                continue
            m = gi == g
            if _majority(gl[m].astype(np.int64)) not in P.class_ids:
                continue
            lab = pl[m]
            lab = lab[lab > 0]
            if lab.size < P.min_labelled_share * n:
                continue
            self._obs.setdefault((scene, int(g)), []).append(lab)

    def result(self) -> ConsistencyResult:
        per, cons, switches, agree, total = {}, [], [], 0, 0
        for key, obs in self._obs.items():
            labels = np.array([_majority(o) for o in obs])
            overall = _majority(np.concatenate(obs))
            per[key] = (labels.tolist(), overall)
            if len(obs) < 2:
                continue
            cons.append(float(np.mean(labels == overall)))
            switches.append(int(np.sum(labels[1:] != labels[:-1])))
            agree += int(np.sum(labels == overall))
            total += len(labels)
        nan = float("nan")
        return ConsistencyResult(float(np.mean(cons)) if cons else nan, agree / total if total else nan,
                                 float(np.mean(switches)) if switches else nan, len(cons), per)


def cross_view_consistency(gt_labels: Iterable[np.ndarray], gt_instances: Iterable[np.ndarray],
                           pred_labels: Iterable[np.ndarray],
                           params: ConsistencyParams = ConsistencyParams()) -> ConsistencyResult:
    """Consistency of one sequence's predicted label maps (keyframes in order)."""
    t = ConsistencyTracker(params)
    for gl, gi, pl in zip(gt_labels, gt_instances, pred_labels):
        t.add(gl, gi, pl)
    return t.result()


# --------------------------------------------------------------------------- 3D instance AP
@dataclass
class PredictedInstance:
    """A predicted 3D instance on the ground-truth vertices: ``mask`` (N,) bool, NYU40 ``label``,
    ``score`` (confidence)."""

    mask: np.ndarray
    label: int
    score: float


def _gt_instances(labels: np.ndarray, instances: np.ndarray) -> list[tuple[int, int, np.ndarray]]:
    out = []
    for g in np.unique(instances[instances > 0]):
        m = instances == g
        out.append((int(g), _majority(labels[m].astype(np.int64)), m))
    return out


def _average_precision(y_true: np.ndarray, y_score: np.ndarray, hard_fn: int) -> float:
    """The script's precision-recall integration."""
    order = np.argsort(y_score, kind="stable")
    ys, yt = y_score[order], y_true[order]
    cum = np.cumsum(yt)
    _, uidx = np.unique(ys, return_index=True)
    n = len(uidx) + 1
    prec, rec = np.zeros(n), np.zeros(n)
    n_ex, n_true = len(ys), cum[-1]
    cum = np.append(cum, 0)
    for r, i in enumerate(uidx):
        c = cum[i - 1]
        tp = n_true - c
        fp = n_ex - i - tp
        fn = c + hard_fn
        prec[r] = tp / (tp + fp)
        rec[r] = tp / (tp + fn)
    prec[-1], rec[-1] = 1.0, 0.0
    rc = np.append(np.append(rec[0], rec), 0.0)
    steps = np.convolve(rc, [-0.5, 0, 0.5], "valid")
    return float(np.dot(prec, steps))


def instance_ap(scenes: Sequence[tuple[np.ndarray, np.ndarray, Sequence[PredictedInstance]]],
                min_region_size: int = 100, class_ids: Sequence[int] = INSTANCE_CLASS_IDS,
                overlaps: Sequence[float] = AP_OVERLAPS) -> dict:
    """3D instance AP over ``scenes`` = (gt vertex labels (N,), gt vertex instances (N,),
    predictions on those vertices). Returns ``ap``, ``ap50``, ``ap25`` and ``per_class``
    {class id: {overlap: AP}} (NaN where a class has neither ground truth nor predictions)."""
    prepared = []
    for gl, gi, preds in scenes:
        gl, gi = np.asarray(gl), np.asarray(gi)
        gts = [(g, c, m, int(m.sum())) for g, c, m in _gt_instances(gl, gi) if c in class_ids]
        void = ~np.isin(gl, class_ids)
        ps = [(int(p.label), float(p.score), np.asarray(p.mask, bool)) for p in preds]
        ps = [(c, s, m, int(m.sum()), int(np.count_nonzero(m & void))) for c, s, m in ps
              if c in class_ids and m.sum() >= min_region_size]
        inter = {}  # (gt index, pred index) -> intersection, same class only
        for a, (_, gc, gm, _) in enumerate(gts):
            for b, (pc, _, pm, _, _) in enumerate(ps):
                if pc == gc:
                    k = int(np.count_nonzero(gm & pm))
                    if k:
                        inter[a, b] = k
        prepared.append((gts, ps, inter))
    per_class: dict = {c: {} for c in class_ids}
    for th in overlaps:
        for c in class_ids:
            y_true, y_score, hard_fn, has_gt, has_pred = [], [], 0, False, False
            for gts, ps, inter in prepared:
                visited = set()
                gidx = [a for a, g in enumerate(gts) if g[1] == c and g[3] >= min_region_size]
                pidx = [b for b, p in enumerate(ps) if p[0] == c]
                has_gt |= bool(gidx)
                has_pred |= bool(pidx)
                cur_true, cur_score = [], []
                for a in gidx:
                    matched, score = False, -np.inf
                    for b in pidx:
                        k = inter.get((a, b), 0)
                        if not k or b in visited:
                            continue
                        if k / (gts[a][3] + ps[b][3] - k) > th:
                            if matched:  # the lower-scoring one is a false positive
                                cur_true.append(0)
                                cur_score.append(min(score, ps[b][1]))
                                score = max(score, ps[b][1])
                            else:
                                matched, score = True, ps[b][1]
                                visited.add(b)
                    if matched:
                        cur_true.insert(0, 1)
                        cur_score.insert(0, score)
                    else:
                        hard_fn += 1
                for b in pidx:
                    hits = [(a, k) for (a, bb), k in inter.items() if bb == b]
                    if any(k / (gts[a][3] + ps[b][3] - k) > th for a, k in hits):
                        continue
                    ignore = ps[b][4] + sum(k for a, k in hits if gts[a][3] < min_region_size)
                    if ignore / ps[b][3] <= th:
                        cur_true.append(0)
                        cur_score.append(ps[b][1])
                y_true += cur_true
                y_score += cur_score
            if has_gt and has_pred and y_true:
                ap = _average_precision(np.asarray(y_true, float), np.asarray(y_score, float), hard_fn)
            elif has_gt:
                ap = 0.0
            else:
                ap = float("nan")
            per_class[c][float(th)] = ap

    def mean_at(ths):
        vals = [per_class[c][float(t)] for c in class_ids for t in ths]
        vals = [v for v in vals if not np.isnan(v)]
        return float(np.mean(vals)) if vals else float("nan")

    main = [t for t in overlaps if not np.isclose(t, 0.25)]
    return dict(ap=mean_at(main), ap50=mean_at([0.5]), ap25=mean_at([0.25]), per_class=per_class)


def transferred_instances(nearest: np.ndarray, vertex_instances: np.ndarray, instances: dict) -> list[PredictedInstance]:
    """Predicted instances of a labelled reconstruction carried onto the ground-truth vertices by
    the label transfer: ``nearest`` (per GT vertex, the reconstructed vertex it takes its label
    from, -1 = none), ``vertex_instances`` (per reconstructed vertex, 0 = none), ``instances``
    {id: (NYU40 label, score, ...)} (``FusedLabels.instance_table``)."""
    near = np.asarray(nearest, np.int64)
    vi = np.asarray(vertex_instances)
    on_gt = np.where(near >= 0, vi[np.maximum(near, 0)], 0) if len(vi) else np.zeros(len(near), np.int64)
    return [PredictedInstance(on_gt == iid, int(rec[0]), float(rec[1])) for iid, rec in sorted(instances.items())]


def ap_metrics(result: dict, prefix: str) -> dict:
    """``{prefix}ap50``, ``{prefix}ap25``, ``{prefix}ap`` of an ``instance_ap`` result (None = no
    class with ground truth)."""
    return {f"{prefix}{k}": (None if not np.isfinite(result[k]) else float(result[k])) for k in ("ap50", "ap25", "ap")}
