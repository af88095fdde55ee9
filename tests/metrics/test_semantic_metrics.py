"""Semantic scores under the ScanNet benchmark rules: hand-built cases and the script's own loop."""

from __future__ import annotations

import numpy as np
import pytest

from tasks.segmentation.labels import SCANNET20_IDS, SCANNET20_SHORT
from tasks.metrics.semantic import (
    TABLE2_COLUMNS,
    accuracy_per_class,
    confusion_matrix,
    iou_per_class,
    macc,
    miou,
    overall_accuracy,
    per_class_table,
    semantic_scores,
    sum_confusions,
)

GT = np.array([1, 1, 1, 1, 2, 2, 2, 0, 0, 7])
PRED = np.array([1, 1, 2, 0, 2, 2, 9, 3, 1, 2])


def test_hand_built_case_ignored_gt_unlabelled_and_foreign_predictions():
    """Classes (1, 2, 3). Points with gt 0 or 7 are ignored (their predictions 3, 1, 2 count
    nowhere); the prediction 0 (unlabelled) on a gt-1 point and 9 on a gt-2 point are false
    negatives of 1 and 2, false positives of nothing. Class 3 is absent from the ground truth and
    predicted only on ignored points: NaN, left out of the mean."""
    m = confusion_matrix(GT, PRED, class_ids=(1, 2, 3))
    assert m.tolist() == [[2, 1, 0, 1], [0, 2, 0, 1], [0, 0, 0, 0]]
    iou = iou_per_class(m)
    assert iou[:2].tolist() == [0.5, 0.5]  # 1: 2 / (2 + 0 + 2); 2: 2 / (2 + 1 + 1)
    assert np.isnan(iou[2])
    assert miou(m) == 0.5
    acc = accuracy_per_class(m)
    assert acc[:2].tolist() == pytest.approx([0.5, 2 / 3]) and np.isnan(acc[2])
    assert macc(m) == pytest.approx((0.5 + 2 / 3) / 2)
    assert overall_accuracy(m) == pytest.approx(4 / 7)


def test_a_class_absent_from_gt_but_predicted_scores_zero_and_counts():
    pred = PRED.copy()
    pred[4] = 3  # class 3 predicted on a valid gt-2 point
    m = confusion_matrix(GT, pred, class_ids=(1, 2, 3))
    iou = iou_per_class(m)
    assert iou.tolist() == pytest.approx([0.5, 1 / 4, 0.0])  # 2: 1 / (1 + 1 + 2); 3: 0 / (0 + 1 + 0)
    assert miou(m) == pytest.approx((0.5 + 0.25 + 0.0) / 3)
    assert np.isnan(accuracy_per_class(m)[2])  # no gt of class 3: not in mAcc
    assert macc(m) == pytest.approx((0.5 + 1 / 3) / 2)


def test_nothing_valid_gives_nan_not_a_warning():
    m = confusion_matrix(np.zeros(5, int), np.ones(5, int))
    assert m.sum() == 0 and np.isnan(miou(m)) and np.isnan(macc(m)) and np.isnan(overall_accuracy(m))


def scannet_script_ious(gt: np.ndarray, pred: np.ndarray) -> list[float]:
    """ScanNet's evaluate_semantic_label.py, its loop and get_iou written out plainly: a (42, 42)
    matrix indexed by NYU40 id, predictions outside the valid ids mapped to UNKNOWN_ID = 41."""
    valid = list(SCANNET20_IDS)
    unknown = max(valid) + 1
    conf = np.zeros((unknown + 1, unknown + 1), dtype=np.ulonglong)
    for g, p in zip(gt, pred):
        if g not in valid:
            continue
        if p not in valid:
            p = unknown
        conf[g][p] += 1
    out = []
    for c in valid:
        tp = np.longlong(conf[c, c])
        fn = np.longlong(conf[c, :].sum()) - tp
        fp = np.longlong(conf[[v for v in valid if v != c], c].sum())
        denom = tp + fp + fn
        out.append(float("nan") if denom == 0 else float(tp) / denom)
    return out


def test_iou_equals_the_scannet_script_on_random_labels():
    rng = np.random.default_rng(0)
    gt = rng.integers(0, 41, 3000)
    gt[gt == 36] = 1  # bathtub absent from the ground truth ...
    pred = np.where(rng.random(3000) < 0.5, gt, rng.integers(0, 45, 3000))  # ids up to 44, 0 included
    pred[pred == 28] = 2  # ... and shower curtain never predicted
    ref = scannet_script_ious(gt.tolist(), pred.tolist())
    ours = iou_per_class(confusion_matrix(gt, pred))
    np.testing.assert_allclose(ours, ref, equal_nan=True)
    assert np.isnan(ours).sum() == np.isnan(ref).sum()


def test_summed_scene_matrices_equal_the_matrix_of_the_concatenation():
    rng = np.random.default_rng(1)
    scenes = [(rng.integers(0, 41, n), rng.integers(0, 41, n)) for n in (500, 1200, 80)]
    per_scene = [confusion_matrix(g, p) for g, p in scenes]
    total = sum_confusions(per_scene)
    whole = confusion_matrix(np.concatenate([g for g, _ in scenes]), np.concatenate([p for _, p in scenes]))
    assert total.shape == (20, 21) and total.dtype == np.int64
    np.testing.assert_array_equal(total, whole)
    assert miou(total) == miou(whole)
    with pytest.raises(ValueError, match="shape"):
        sum_confusions([per_scene[0], per_scene[0][:3, :4]])


def test_labels_in_images_and_dtype_checks():
    gt = np.array([[1, 2], [3, 0]], dtype=np.uint8)
    pred = np.array([[1.0, 2.0], [4.0, 1.0]])  # integral floats are accepted
    m = confusion_matrix(gt, pred)
    assert m.sum() == 3 and m[0, 0] == 1 and m[1, 1] == 1 and m[2, 3] == 1
    with pytest.raises(ValueError, match="integer"):
        confusion_matrix(gt, pred + 0.5)
    with pytest.raises(ValueError, match="labels"):
        confusion_matrix(gt, np.array([1, 2, 3]))


def test_table_ii_layout():
    rng = np.random.default_rng(2)
    g = rng.choice(SCANNET20_IDS, 4000)
    p = np.where(rng.random(4000) < 0.7, g, 0)
    m = confusion_matrix(g, p)
    df = per_class_table({"A": m, "B": m}, with_mean=True)
    assert tuple(df.columns[:20]) == TABLE2_COLUMNS and df.columns[-1] == "mIoU"
    paper = "bath bed bkshf cab chair cntr curt desk door floor other pic fridge shower sink sofa table toilet wall window"
    assert TABLE2_COLUMNS == tuple(paper.split())
    assert list(df.index) == ["A", "B"]
    iou = iou_per_class(m)
    assert df.loc["A", "bath"] == round(100 * iou[SCANNET20_IDS.index(36)], 1)
    assert df.loc["A", "other"] == round(100 * iou[SCANNET20_IDS.index(39)], 1)
    assert df.loc["A", "mIoU"] == round(100 * miou(m), 1)
    acc = per_class_table(m, metric="acc", percent=False, decimals=None)
    assert list(acc.index) == ["ours"]
    assert acc.loc["ours", "wall"] == accuracy_per_class(m)[SCANNET20_SHORT.index("wall")]
    s = semantic_scores(m)
    assert s["iou/bath"] == iou[SCANNET20_IDS.index(36)] and s["num_points"] == 4000
