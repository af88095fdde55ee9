"""Semantic segmentation scores under the ScanNet benchmark rules (NYU40 ids, 20 classes).

The rules, as ScanNet's ``BenchmarkScripts/3d_evaluation/evaluate_semantic_label.py`` (and the
2D ``evalPixelLevelSemanticLabeling.py``) apply them:

* a ground-truth label outside the evaluated ids (``SCANNET20_IDS``; 0 = unlabelled included) is
  ignored: that point counts nowhere, whatever was predicted there;
* a prediction outside the evaluated ids (0 = unlabelled, or any other NYU40 id) on a valid
  ground-truth point is counted in an extra "unknown" column (the script maps it to id 41): a
  false negative of the ground-truth class, never a false positive of any class;
* IoU of class c = TP / (TP + FP + FN) with TP = conf[c, c], FN = row sum - TP (unknown column
  included), FP = column c summed over the *valid* ground-truth rows other than c; the IoU is NaN
  when TP + FP + FN = 0, i.e. c is absent from the ground truth and never predicted on a valid
  point. A class absent from the ground truth but predicted gets IoU 0 and counts in the mean.
* the 3D script computes and prints per-class IoUs only, no mean (and its printing indexes
  ``get_iou``'s result as a tuple, so a NaN class makes it raise); the 2D script's
  ``getScoreAverage`` averages the non-NaN class scores. ``miou`` here is that mean over the
  non-NaN IoUs.
* accuracy of class c is not in the ScanNet scripts; for the mAcc of the paper's Table III it is
  the usual per-class recall TP / row sum (unknown column included), NaN for classes absent from
  the ground truth; ``macc`` is the mean over classes present in the ground truth.

Confusion matrices are int64 counts ``(C, C + 1)``: rows = ground-truth class (in ``class_ids``
order), columns = predicted class, last column = unknown. Per-scene matrices add up to the
split's matrix, so split-level scores come from ``sum_confusions`` (scores pool points over the
split, as the benchmark does; they are not means of per-scene scores).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence

import numpy as np

from tasks.segmentation.labels import SCANNET20_IDS, SCANNET20_SHORT

VERSION = "1"

# Column order of the paper's Table II (alphabetical by short name).
TABLE2_COLUMNS = (
    "bath", "bed", "bkshf", "cab", "chair", "cntr", "curt", "desk", "door", "floor", "other", "pic",
    "fridge", "shower", "sink", "sofa", "table", "toilet", "wall", "window",
)  # fmt: skip


def confusion_matrix(
    gt: np.ndarray, pred: np.ndarray, class_ids: Sequence[int] = SCANNET20_IDS
) -> np.ndarray:
    """Counts (C, C + 1) int64 of (ground-truth class, predicted class) over points / pixels.

    ``gt`` and ``pred`` are integer label arrays of the same shape (NYU40 ids). Ground truth not
    in ``class_ids`` is ignored; predictions not in ``class_ids`` go to the last column.
    """
    ids = np.asarray(class_ids, dtype=np.int64)
    if ids.ndim != 1 or ids.size == 0 or np.unique(ids).size != ids.size:
        raise ValueError(f"class_ids must be distinct ids, got {class_ids}")
    gt = _as_labels(gt, "ground truth").ravel()
    pred = _as_labels(pred, "prediction").ravel()
    if gt.shape != pred.shape:
        raise ValueError(f"ground truth has {gt.size} labels but the prediction {pred.size}")
    c = ids.size
    row = _index_of(gt, ids)
    col = _index_of(pred, ids)
    valid = row >= 0
    col = np.where(col >= 0, col, c)
    flat = row[valid] * (c + 1) + col[valid]
    return np.bincount(flat, minlength=c * (c + 1)).reshape(c, c + 1).astype(np.int64)


def sum_confusions(confusions: Iterable[np.ndarray]) -> np.ndarray:
    """Sum of confusion matrices of the same shape (e.g. over the scenes of a split)."""
    total = None
    for k, m in enumerate(confusions):
        m = _check_confusion(m)
        if total is None:
            total = m.copy()
        elif m.shape != total.shape:
            raise ValueError(f"confusion {k} has shape {m.shape}, the first had {total.shape}")
        else:
            total += m
    if total is None:
        raise ValueError("no confusion matrices to sum")
    return total


def iou_per_class(confusion: np.ndarray) -> np.ndarray:
    """IoU (C,) float in [0, 1] per class, NaN where TP + FP + FN = 0 (ScanNet's ``get_iou``)."""
    m = _check_confusion(confusion)
    tp = np.diag(m[:, :-1]).astype(np.float64)
    fn = m.sum(axis=1) - tp
    fp = m[:, :-1].sum(axis=0) - tp
    denom = tp + fp + fn
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(denom > 0, tp / denom, np.nan)


def accuracy_per_class(confusion: np.ndarray) -> np.ndarray:
    """Accuracy (recall) TP / (TP + FN) (C,) per class, NaN for classes absent from the ground truth."""
    m = _check_confusion(confusion)
    tp = np.diag(m[:, :-1]).astype(np.float64)
    n = m.sum(axis=1).astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, tp / n, np.nan)


def miou(confusion: np.ndarray) -> float:
    """Mean IoU over classes whose IoU is defined (present in the ground truth or predicted)."""
    return _nanmean(iou_per_class(confusion))


def macc(confusion: np.ndarray) -> float:
    """Mean class accuracy over classes present in the ground truth."""
    return _nanmean(accuracy_per_class(confusion))


def overall_accuracy(confusion: np.ndarray) -> float:
    """Share of valid ground-truth points predicted correctly (NaN if there are none)."""
    m = _check_confusion(confusion)
    n = m.sum()
    return float(np.trace(m[:, :-1]) / n) if n > 0 else float("nan")


def semantic_scores(confusion: np.ndarray, class_names: Sequence[str] = SCANNET20_SHORT) -> dict:
    """Plain-number summary: ``miou``, ``macc``, ``overall_accuracy``, ``num_points`` and
    ``iou/<name>``, ``acc/<name>`` per class (NaN where undefined)."""
    m = _check_confusion(confusion)
    if len(class_names) != m.shape[0]:
        raise ValueError(f"{len(class_names)} class names for {m.shape[0]} classes")
    out = {"miou": miou(m), "macc": macc(m), "overall_accuracy": overall_accuracy(m), "num_points": int(m.sum())}
    for name, v in zip(class_names, iou_per_class(m)):
        out[f"iou/{name}"] = float(v)
    for name, v in zip(class_names, accuracy_per_class(m)):
        out[f"acc/{name}"] = float(v)
    return out


def per_class_table(
    confusions: Mapping[str, np.ndarray] | np.ndarray,
    metric: str = "iou",
    percent: bool = True,
    with_mean: bool = False,
    decimals: int | None = 1,
):
    """A pandas DataFrame laid out as the paper's Table II: one row per method / split (the
    mapping's keys; a single matrix gives one row named "ours"), one column per class in the
    paper's order (``TABLE2_COLUMNS``: bath bed bkshf ... wall window), values = per-class IoU
    (``metric="iou"``) or accuracy (``"acc"``), in percent by default, rounded to ``decimals``.
    ``with_mean`` appends "mIoU" / "mAcc". Matrices must be over ``SCANNET20_IDS``.
    """
    import pandas as pd

    if metric not in ("iou", "acc"):
        raise ValueError(f"metric must be 'iou' or 'acc', got {metric!r}")
    if not isinstance(confusions, Mapping):
        confusions = {"ours": confusions}
    per_class = iou_per_class if metric == "iou" else accuracy_per_class
    col_of = [SCANNET20_SHORT.index(name) for name in TABLE2_COLUMNS]
    rows = {}
    for name, m in confusions.items():
        m = _check_confusion(m)
        if m.shape[0] != len(SCANNET20_IDS):
            raise ValueError(f"{name}: the table needs the 20 ScanNet classes, got {m.shape[0]}")
        vals = per_class(m)[col_of]
        row = dict(zip(TABLE2_COLUMNS, vals))
        if with_mean:
            row["mIoU" if metric == "iou" else "mAcc"] = miou(m) if metric == "iou" else macc(m)
        rows[name] = row
    df = pd.DataFrame.from_dict(rows, orient="index")
    df.index.name = "method"
    if percent:
        df = df * 100.0
    if decimals is not None:
        df = df.round(decimals)
    return df


# --------------------------------------------------------------------------- helpers
def _as_labels(x: np.ndarray, what: str) -> np.ndarray:
    a = np.asarray(x)
    if not np.issubdtype(a.dtype, np.integer):
        if np.issubdtype(a.dtype, np.floating) and np.all(np.isfinite(a)) and np.all(a == np.round(a)):
            return a.astype(np.int64)
        raise ValueError(f"{what}: labels must be integer ids, got dtype {a.dtype}")
    return a.astype(np.int64)


def _index_of(labels: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """Position of each label in ``ids``, -1 where it is not one of them."""
    order = np.argsort(ids)
    sorted_ids = ids[order]
    pos = np.clip(np.searchsorted(sorted_ids, labels), 0, ids.size - 1)
    return np.where(sorted_ids[pos] == labels, order[pos], -1)


def _check_confusion(m: np.ndarray) -> np.ndarray:
    m = np.asarray(m)
    if m.ndim != 2 or m.shape[1] != m.shape[0] + 1:
        raise ValueError(f"a confusion matrix is (C, C + 1) (last column = unknown), got {m.shape}")
    if not np.issubdtype(m.dtype, np.integer) or (m.size and m.min() < 0):
        raise ValueError("a confusion matrix holds non-negative integer counts")
    return m.astype(np.int64)


def _nanmean(x: np.ndarray) -> float:
    ok = ~np.isnan(x)
    return float(x[ok].mean()) if ok.any() else float("nan")
