"""Mask consistency without ground truth (tasks/metrics/mask_agreement.py): keyframes that see the same
vertex should label it the same; abstaining is a disagreement, not a way to score."""

import numpy as np
import pytest

from tasks.geometry.camera import PinholeCamera
from tasks.metrics.mask_agreement import agreement_scores, vertex_sample

CAM = PinholeCamera(fx=40.0, fy=40.0, cx=15.5, cy=11.5, width=32, height=24)


def _wall(n=8):
    """An n x n grid of vertices on the plane z = 2 m in front of an identity camera, inside the
    image, and the depth of that plane."""
    xs = np.linspace(-0.5, 0.5, n)
    v = np.stack(np.meshgrid(xs, xs * 0.6), -1).reshape(-1, 2)
    return np.c_[v, np.full(len(v), 2.0)], np.full((CAM.height, CAM.width), 2.0, np.float32)


def _views(labels_per_view, depth):
    eye = np.eye(4)
    return [(depth, eye, {"m": np.full((CAM.height, CAM.width), lab, np.uint16)}) for lab in labels_per_view]


def test_views_that_agree_score_one_and_a_class_change_scores_the_share_of_pairs():
    verts, depth = _wall()
    assert agreement_scores(verts, _views([5, 5, 5], depth), CAM)["m"].agreement == 1.0
    s = agreement_scores(verts, _views([5, 5, 7], depth), CAM)["m"]
    assert s.agreement == pytest.approx(1 / 3)  # 3 pairs per vertex, 1 agrees
    assert s.coverage == 1.0 and s.vertices == len(verts) and s.pairs == 3 * len(verts)


def test_an_unlabelled_view_is_a_disagreement_and_two_unlabelled_views_are_not_counted():
    verts, depth = _wall()
    s = agreement_scores(verts, _views([5, 0], depth), CAM)["m"]
    assert s.agreement == 0.0 and s.coverage == 0.5  # abstaining does not help
    s = agreement_scores(verts, _views([5, 5, 0, 0], depth), CAM)["m"]
    # pairs with a label: 6 - 1 (the two unlabelled) = 5 per vertex, 1 agrees
    assert s.agreement == pytest.approx(1 / 5) and s.coverage == 0.5
    assert agreement_scores(verts, _views([0, 0], depth), CAM)["m"].agreement is None


def test_only_vertices_that_pass_the_depth_test_are_read():
    verts, depth = _wall()
    occluded = depth.copy()
    occluded[:, : CAM.width // 2] = 1.0  # a nearer surface hides the left half in this view
    views = [(depth, np.eye(4), {"m": np.full(depth.shape, 5, np.uint16)}),
             (occluded, np.eye(4), {"m": np.full(depth.shape, 7, np.uint16)})]  # fmt: skip
    s = agreement_scores(verts, views, CAM)["m"]
    hidden = verts[:, 0] / 2.0 * CAM.fx + CAM.cx < CAM.width // 2 - 0.5
    assert s.vertices == (~hidden).sum() and s.agreement == 0.0  # the hidden half: seen once, not counted


def test_label_switches_per_object_follow_the_majority_label_along_the_sequence():
    verts, depth = _wall()
    objects = np.where(verts[:, 0] < 0, 1, 2)
    s = agreement_scores(verts, _views([5, 5, 7, 5], depth), CAM, objects=objects)["m"]
    assert s.mean_switches == 2.0 and s.objects == 2  # 5 -> 7 -> 5, for both objects
    s = agreement_scores(verts, _views([5, 5, 5], depth), CAM, objects=objects)["m"]
    assert s.mean_switches == 0.0
    assert agreement_scores(verts, _views([5, 7], depth), CAM)["m"].mean_switches is None  # no objects given


def test_sources_are_scored_apart_and_untracked_keyframes_are_skipped():
    verts, depth = _wall()
    lab = lambda x: np.full(depth.shape, x, np.uint16)  # noqa: E731
    views = [(depth, np.eye(4), {"raw": lab(5), "consistent": lab(5)}),
             (depth, np.full((4, 4), np.nan), {"raw": lab(9), "consistent": lab(9)}),
             (depth, np.eye(4), {"raw": lab(7), "consistent": lab(5)})]  # fmt: skip
    s = agreement_scores(verts, views, CAM)
    assert s["raw"].agreement == 0.0 and s["consistent"].agreement == 1.0


def test_the_vertex_sample_bounds_the_count():
    assert len(vertex_sample(10, 100)) == 10
    assert len(vertex_sample(1000, 300)) <= 300 and vertex_sample(1000, 300)[0] == 0
