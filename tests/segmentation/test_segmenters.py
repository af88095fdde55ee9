"""The learned-segmentation interface, its oracle and simulated backends, and R*
(tasks/segmentation/segmenter_interface.py, segmenters.py, segmenter_sim.py, view_quality.py)."""

import numpy as np
import pytest

from tasks.segmentation.labels import NYU40_ID as L
from tasks.segmentation.segmenter_interface import OracleSegmenter, SegmentationResult, from_ground_truth
from tasks.segmentation.segmenter_sim import (CONFUSIONS, SimulatedParams, SimulatedSegmenter, correlated_uniform, corrupt,
                                             wrong_class)
from tasks.segmentation.segmenters import SEGMENTERS, filter_segmentation, make_segmenter
from tasks.synthetic import SyntheticConfig, open_synthetic_sequence
from tasks.segmentation.view_quality import partial_view_scores


@pytest.fixture(scope="module")
def seq():
    return open_synthetic_sequence(SyntheticConfig(seed=3, num_frames=12, width=160, height=120, fps=6.0))


@pytest.fixture(scope="module")
def frames(seq):
    return [seq[i] for i in (0, 5, 10)]


def _same(a: SegmentationResult, b: SegmentationResult) -> bool:
    return all(np.array_equal(getattr(a, k), getattr(b, k)) for k in
               ("instance_map", "classes", "scores", "probability_map", "source_ids"))


def test_oracle_equals_the_ground_truth(frames):
    for f in frames:
        r = OracleSegmenter()(f)
        labelled = (f.labels > 0) & (f.instances > 0)
        assert np.array_equal(r.label_map(), np.where(labelled, f.labels, 0))
        # one detection per ground-truth instance: the partitions are the same
        pairs = np.unique(np.stack([r.instance_map[labelled], f.instances[labelled]]), axis=1)
        assert len(np.unique(pairs[0])) == len(np.unique(pairs[1])) == pairs.shape[1] == r.num_instances
        assert np.all(r.scores[1:] == 1.0) and np.array_equal(r.probability_map, labelled.astype(np.float32))
        assert np.array_equal(r.source_ids[r.instance_map][labelled], f.instances[labelled])
        area = np.bincount(r.instance_map.ravel())[1:]
        assert np.all(np.diff(area) <= 0)  # numbered by decreasing area, as a detector would


def test_registry_has_the_oracle_simulated_and_model_backends():
    assert sorted(SEGMENTERS) == ["model", "oracle", "simulated"]
    assert isinstance(make_segmenter("simulated", strength=0.2), SimulatedSegmenter)
    with pytest.raises(ValueError, match="nope"):
        make_segmenter("nope")


def test_segmenters_refuse_frames_without_ground_truth(seq):
    f = seq.without_ground_truth()[0]
    for s in (OracleSegmenter(), SimulatedSegmenter()):
        with pytest.raises(ValueError, match="ground-truth"):
            s(f)


def test_simulated_at_strength_zero_is_the_oracle(frames):
    sim = SimulatedSegmenter(SimulatedParams(strength=0.0))
    for f in frames:
        assert _same(sim(f), OracleSegmenter()(f))


def test_simulated_is_deterministic_per_seed_and_frame_and_order_free(frames):
    sim = SimulatedSegmenter(SimulatedParams(seed=7))
    a = [sim(f) for f in frames]
    b = [sim(f) for f in reversed(frames)][::-1]
    assert all(_same(x, y) for x, y in zip(a, b))
    # corrupting an oracle computed beforehand gives the same bytes (no frame needed)
    oracle = from_ground_truth(frames[1].labels, frames[1].instances)
    assert _same(sim.corrupt(oracle, frames[1].depth, frames[1].index), a[1])
    other = SimulatedSegmenter(SimulatedParams(seed=8))(frames[1])
    assert not _same(other, a[1])
    assert not _same(sim(frames[1], frame_index=99), a[1])  # the frame index is a parameter


def _two_chairs(h=120, w=160):
    """A chair cut by the image corner (instance 1) and a whole one (instance 2), on a wall."""
    labels = np.full((h, w), L["wall"], np.uint16)
    inst = np.full((h, w), 3, np.int32)
    labels[0:40, 0:20], inst[0:40, 0:20] = L["chair"], 1
    labels[40:80, 90:130], inst[40:80, 90:130] = L["chair"], 2
    return labels, inst, np.full((h, w), 2.0, np.float32)


def test_partial_view_score_sees_the_border_cut():
    labels, inst, depth = _two_chairs()
    o = from_ground_truth(labels, inst)
    q = partial_view_scores(o.instance_map, depth)
    cut = o.instance_map[10, 5]
    full = o.instance_map[60, 100]
    assert q["q"][cut] > 0.5 and q["q"][full] == 0.0


def test_at_high_strength_partial_views_get_a_confident_wrong_class():
    labels, inst, depth = _two_chairs()
    o = from_ground_truth(labels, inst)
    cut, full = o.instance_map[10, 5], o.instance_map[60, 100]
    p = SimulatedParams(seed=1, strength=1.0)
    wrong_cut, wrong_full, probs, classes = 0, 0, [], set()
    n = 200
    for t in range(n):
        r = corrupt(o, depth, t, p)
        if r.scores[cut] > 0 and r.classes[cut] != L["chair"]:
            wrong_cut += 1
            probs.append(r.scores[cut])
            classes.add(int(r.classes[cut]))
        wrong_full += r.scores[full] > 0 and r.classes[full] != L["chair"]
    assert wrong_cut > 0.6 * n and wrong_full < 0.25 * n  # full views: the 10 % base rate at s = 1
    assert min(probs) >= 0.6 and np.mean(probs) > 0.7  # confidently wrong
    # the same wrong class every time (drawn once per object from the table)
    assert classes == {wrong_class(1, int(o.source_ids[cut]), L["chair"])}
    assert classes <= {c for c, _ in CONFUSIONS[L["chair"]]}


def test_confusions_come_in_runs_not_iid_flicker():
    u = np.array([correlated_uniform(0, 5, t, 10.0, 1) for t in range(400)])
    assert 0.4 < u.mean() < 0.6 and abs(np.corrcoef(u[:-1], u[1:])[0, 1]) > 0.9
    assert np.mean(np.abs(np.diff(u))) < 0.1


def test_filter_drops_pixels_outside_r_d_and_unsupported_detections():
    inst = np.zeros((10, 10), np.int32)
    inst[:, :5], inst[:, 5:] = 1, 2
    seg = SegmentationResult(inst, np.array([0, 5, 7], np.uint16), np.array([0, 0.9, 0.8], np.float32),
                             np.where(inst > 0, 0.9, 0).astype(np.float32))
    depth_segments = np.zeros((10, 10), np.int32)
    depth_segments[:, :4] = 1  # supports detection 1 on 40 of its 50 pixels, detection 2 nowhere
    r = filter_segmentation(seg, depth_segments)
    assert np.array_equal(r.instance_map, np.where(depth_segments > 0, 1, 0))
    assert np.all(r.probability_map[r.instance_map == 0] == 0)
    assert np.array_equal(r.classes, seg.classes)  # ids still index the detector's table
