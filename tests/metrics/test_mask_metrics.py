"""2D mask scores, cross-view consistency and 3D instance AP (tasks/metrics/masks.py)."""

import numpy as np
import pytest

from tasks.segmentation.labels import NYU40_ID as L
from tasks.metrics.masks import (ConsistencyParams, ConsistencyTracker, MaskScorer, PredictedInstance, ap_metrics,
                                cross_view_consistency, instance_ap, mask_scores, transferred_instances)


def test_unlabelled_predictions_are_errors_and_coverage_says_how_many():
    gt = np.full((4, 4), L["chair"], np.uint16)
    gt[0] = L["ceiling"]  # not a benchmark class: ignored
    pred = np.full((4, 4), L["chair"], np.uint16)
    pred[2:] = 0
    s = mask_scores([gt], [pred])
    assert s["coverage"] == pytest.approx(4 / 12)  # 4 of the 12 valid pixels (rows 1-3) labelled
    assert s["miou"] == pytest.approx(4 / 12) and s["overall_accuracy"] == pytest.approx(4 / 12)
    sc = MaskScorer()
    sc.add(gt, pred)
    sc.add(gt, np.full((4, 4), L["chair"], np.uint16))
    assert sc.scores()["coverage"] == pytest.approx(16 / 24) and sc.scores()["miou"] == pytest.approx(16 / 24)


def _frame(label_of_pred, labelled_share=1.0, n=400):
    """GT: instance 1 (a chair) on the left 400 pixels; prediction: ``label_of_pred`` on a share."""
    gl = np.zeros((20, 40), np.uint16)
    gi = np.zeros((20, 40), np.int32)
    gl[:, :20], gi[:, :20] = L["chair"], 1
    pred = np.zeros((20, 40), np.uint16)
    cols = int(round(20 * labelled_share))
    pred[:, :cols] = label_of_pred
    return gl, gi, pred


def test_consistency_and_label_switches_per_instance():
    seq = [_frame(L["chair"]), _frame(L["sofa"]), _frame(L["chair"]), _frame(L["chair"]),
           _frame(L["sofa"], labelled_share=0.3)]  # the last labels too little: not an observation
    r = cross_view_consistency(*zip(*seq), params=ConsistencyParams(min_pixels=100))
    assert r.num_instances == 1
    assert r.consistency == pytest.approx(0.75) and r.pooled_consistency == pytest.approx(0.75)
    assert r.mean_switches == 2  # chair -> sofa -> chair
    (labels, overall), = r.per_instance.values()
    assert labels == [L["chair"], L["sofa"], L["chair"], L["chair"]] and overall == L["chair"]


def test_consistency_skips_small_and_non_benchmark_instances_and_keeps_scenes_apart():
    t = ConsistencyTracker(ConsistencyParams(min_pixels=500))
    for f in (_frame(L["chair"]), _frame(L["sofa"])):
        t.add(*f)  # 400 px < 500: not observed
    assert t.result().num_instances == 0
    t = ConsistencyTracker(ConsistencyParams(min_pixels=100))
    t.add(*_frame(L["chair"]), scene="a")
    t.add(*_frame(L["sofa"]), scene="b")  # same GT id in another scene: another instance
    assert len(t.result().per_instance) == 2 and t.result().num_instances == 0
    gl, gi, pred = _frame(L["chair"])
    gl[gl > 0] = L["ceiling"]
    t = ConsistencyTracker(ConsistencyParams(min_pixels=100))
    t.add(gl, gi, pred)
    assert not t.result().per_instance


def _gt(n=1000):
    """GT vertices: chair instance 1 on 0..299, table instance 2 on 300..599, a small chair
    instance 3 on 600..649 (below 100 vertices), wall (not scored) instance 4 on the rest."""
    labels = np.full(n, L["wall"], np.int64)
    inst = np.full(n, 4, np.int64)
    labels[:300], inst[:300] = L["chair"], 1
    labels[300:600], inst[300:600] = L["table"], 2
    labels[600:650], inst[600:650] = L["chair"], 3
    return labels, inst


def _mask(a, b, n=1000):
    m = np.zeros(n, bool)
    m[a:b] = True
    return m


def test_ap_of_a_perfect_prediction_is_one():
    labels, inst = _gt()
    preds = [PredictedInstance(_mask(0, 300), L["chair"], 0.9), PredictedInstance(_mask(300, 600), L["table"], 0.8)]
    r = instance_ap([(labels, inst, preds)])
    assert r["ap50"] == pytest.approx(1.0) and r["ap25"] == pytest.approx(1.0) and r["ap"] == pytest.approx(1.0)
    assert np.isnan(r["per_class"][L["sofa"]][0.5])  # no ground truth, no prediction


def test_ap_overlap_thresholds_and_a_missing_class():
    labels, inst = _gt()
    # chair: IoU 120 / 300 = 0.4 -> a hit at 0.25 only; table: not predicted -> AP 0
    preds = [PredictedInstance(_mask(0, 120), L["chair"], 0.9)]
    r = instance_ap([(labels, inst, preds)])
    assert r["per_class"][L["chair"]][0.25] == pytest.approx(1.0) and r["per_class"][L["chair"]][0.5] == 0.0
    assert r["per_class"][L["table"]][0.5] == 0.0
    assert r["ap25"] == pytest.approx(0.5) and r["ap50"] == 0.0


def test_ap_false_positive_ranked_above_the_true_positive():
    labels, inst = _gt()
    preds = [PredictedInstance(_mask(0, 300), L["chair"], 0.5),  # the true positive
             PredictedInstance(_mask(300, 500), L["chair"], 0.9)]  # a chair on table vertices: a false positive
    r = instance_ap([(labels, inst, preds)])
    # the script's curve: (recall 1, precision 0.5), (0, 0), artificial (0, 1) -> 0.5 * 0.5 = 0.25
    assert r["per_class"][L["chair"]][0.5] == pytest.approx(0.25)
    # a duplicate with a lower score is a false positive that does not cost AP here
    preds = [PredictedInstance(_mask(0, 300), L["chair"], 0.9), PredictedInstance(_mask(0, 290), L["chair"], 0.5)]
    assert instance_ap([(labels, inst, preds)])["per_class"][L["chair"]][0.5] == pytest.approx(1.0)
    # ranked below the true positive, the false positive does not lower AP either
    preds = [PredictedInstance(_mask(0, 300), L["chair"], 0.9), PredictedInstance(_mask(300, 500), L["chair"], 0.5)]
    assert instance_ap([(labels, inst, preds)])["per_class"][L["chair"]][0.5] == pytest.approx(1.0)


def test_ap_ignores_predictions_lying_mostly_on_void_ground_truth():
    labels, inst = _gt()
    labels[900:] = 0  # unannotated vertices: void, like wall (not an instance class)
    for void_part in (_mask(700, 900), _mask(800, 1000)):  # on wall; half wall, half unannotated
        preds = [PredictedInstance(_mask(0, 300), L["chair"], 0.5), PredictedInstance(void_part, L["chair"], 0.9)]
        assert instance_ap([(labels, inst, preds)])["per_class"][L["chair"]][0.5] == pytest.approx(1.0)
    def chair_ap_with(extra):
        preds = [PredictedInstance(_mask(0, 300), L["chair"], 0.5), PredictedInstance(extra, L["chair"], 0.9)]
        return instance_ap([(labels, inst, preds)])["per_class"][L["chair"]][0.5]

    # 120 table vertices (a valid class) + 80 wall: void share 0.4 <= 0.5 -> a false positive
    assert chair_ap_with(_mask(480, 600) | _mask(650, 730)) == pytest.approx(0.25)
    # 120 table + 180 wall: void share 0.6 > 0.5 -> ignored
    assert chair_ap_with(_mask(480, 600) | _mask(650, 830)) == pytest.approx(1.0)


def test_ap_ignores_small_instances_and_predictions_on_them():
    labels, inst = _gt()
    # a prediction on the small chair (50 GT vertices, 600..649) plus 60 table vertices (540..599):
    # 110 >= 100 vertices; its ignored share 50 / 110 = 0.45 <= 0.5 -> a false positive at 0.5 ...
    on_small = _mask(540, 650)
    preds = [PredictedInstance(_mask(0, 300), L["chair"], 0.9), PredictedInstance(on_small, L["chair"], 0.95)]
    r = instance_ap([(labels, inst, preds)])
    assert r["per_class"][L["chair"]][0.5] < 1.0
    # ... but at 0.25 it overlaps the small chair with IoU 50 / 110 > 0.25: neither TP nor FP
    assert r["per_class"][L["chair"]][0.25] == pytest.approx(1.0)
    # predictions below 100 vertices are dropped
    preds = [PredictedInstance(_mask(0, 300), L["chair"], 0.9), PredictedInstance(_mask(300, 390), L["chair"], 0.95)]
    assert instance_ap([(labels, inst, preds)])["per_class"][L["chair"]][0.5] == pytest.approx(1.0)
    # wall is not an instance class
    preds = [PredictedInstance(_mask(650, 1000), L["wall"], 0.9)]
    assert np.isnan(instance_ap([(labels, inst, preds)])["per_class"].get(L["wall"], np.nan))


def test_ap_of_a_class_predicted_but_absent_from_ground_truth_is_nan_and_not_averaged():
    labels, inst = _gt()
    preds = [PredictedInstance(_mask(0, 300), L["chair"], 0.9), PredictedInstance(_mask(300, 600), L["table"], 0.8),
             PredictedInstance(_mask(300, 600), L["sofa"], 0.7)]  # no sofa in the ground truth
    r = instance_ap([(labels, inst, preds)])
    assert np.isnan(r["per_class"][L["sofa"]][0.5]) and r["ap50"] == pytest.approx(1.0)


def test_ap_pools_scenes_and_ranks_their_predictions_together():
    labels, inst = _gt()
    good = [PredictedInstance(_mask(0, 300), L["chair"], 0.9), PredictedInstance(_mask(300, 600), L["table"], 0.9)]
    # scene 2: the chair missed (a hard false negative), the table found
    r = instance_ap([(labels, inst, good), (labels, inst, good[1:])])
    assert r["per_class"][L["chair"]][0.5] == pytest.approx(0.5)  # recall 1/2 at precision 1
    assert r["per_class"][L["table"]][0.5] == pytest.approx(1.0) and r["ap50"] == pytest.approx(0.75)


def test_instances_are_carried_onto_ground_truth_vertices_by_the_label_transfer():
    nearest = np.array([2, 2, 0, -1, 1])  # GT vertex -> reconstructed vertex (-1: none near)
    vertex_instances = np.array([7, 0, 5])
    preds = transferred_instances(nearest, vertex_instances, {5: (L["chair"], 0.8, 2), 7: (L["table"], 0.6, 1)})
    assert [(p.label, p.score, p.mask.tolist()) for p in preds] == [
        (L["chair"], 0.8, [True, True, False, False, False]), (L["table"], 0.6, [False, False, True, False, False])]
    assert ap_metrics({"ap50": 0.5, "ap25": float("nan"), "ap": 0.25}, "x_") == {"x_ap50": 0.5, "x_ap25": None, "x_ap": 0.25}
