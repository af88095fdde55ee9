"""The sparse semantic object map and label propagation (tasks/segmentation/semantic_map.py)."""

import dataclasses

import numpy as np
import pytest

from tasks.geometry.camera import PinholeCamera
from tasks.segmentation.geometric_segmentation import GeometricSegParams, segment_depth
from tasks.segmentation.labels import NYU40_ID as L
from tasks.segmentation.segmenter_interface import SegmentationResult, from_ground_truth
from tasks.segmentation.segmenter_sim import SimulatedParams, SimulatedSegmenter
from tasks.segmentation.segmenters import filter_segmentation
from tasks.segmentation.semantic_map import SemanticObjectMap, propagate
from tasks.segmentation.semantic_objects import PropagationParams, pack_keys, pixel_voxel_keys, unpack_keys
from tasks.synthetic import SyntheticConfig, open_synthetic_sequence

CAM = PinholeCamera(160, 120, 131.25, 131.25, 79.5, 59.5)
DEPTH = np.full((120, 160), 2.0, np.float32)  # a wall 2 m in front of every camera below


def _pose(tx=0.0):
    T = np.eye(4)
    T[0, 3] = tx
    return T


def _seg(boxes):
    """A segmentation of boxes [(v0, v1, u0, u1, class, probability)], detection ids 1..K."""
    inst = np.zeros((120, 160), np.int32)
    classes, scores = [0], [0.0]
    for k, (v0, v1, u0, u1, c, p) in enumerate(boxes, start=1):
        inst[v0:v1, u0:u1] = k
        classes.append(c)
        scores.append(p)
    scores = np.asarray(scores, np.float32)
    return SegmentationResult(inst, np.asarray(classes, np.uint16), scores, scores[inst])


# The object: a 40 x 40 px patch of the wall (0.61 m wide). Shifting the camera by 1.22 m to the
# right moves it 80 px to the left: only its right half is seen, cut by the image border.
FULL = (40, 80, 60, 100)
PARTIAL = (40, 80, 0, 20)
SHIFT = 80 * 2.0 / CAM.fx


@pytest.mark.parametrize("params", [PropagationParams.paper(), PropagationParams()], ids=["paper", "default"])
def test_a_partial_views_wrong_low_probability_class_is_corrected_from_a_confident_object(params):
    m = SemanticObjectMap(params)
    first = m.update(_seg([FULL + (L["sofa"], 0.95)]), DEPTH, _pose(), CAM)
    assert len(m.objects) == 1 and first.stats["created"] == 1
    (obj,) = m.objects.values()
    assert obj.label == L["sofa"] and obj.keys.size > 0
    out = m.update(_seg([PARTIAL + (L["chair"], 0.8)]), DEPTH, _pose(SHIFT), CAM)
    v0, v1, u0, u1 = PARTIAL
    assert np.all(out.labels[v0:v1, u0:u1] == L["sofa"]) and out.stats["corrected"] == 1
    assert np.all(out.instances[v0:v1, u0:u1] == obj.id)
    assert np.all(out.labels[:, 30:] == 0)  # nothing is labelled where no segment is


def test_a_more_confident_segment_is_not_overruled():
    m = SemanticObjectMap(PropagationParams.paper())
    m.update(_seg([FULL + (L["sofa"], 0.92)]), DEPTH, _pose(), CAM)
    out = m.update(_seg([FULL + (L["chair"], 0.85)]), DEPTH, _pose(), CAM)
    assert out.labels[60, 80] == L["sofa"]
    out = SemanticObjectMap(PropagationParams.paper()).update(_seg([FULL + (L["chair"], 0.85)]), DEPTH, _pose(), CAM)
    assert out.labels[60, 80] == L["chair"] and out.instances[60, 80] == 0  # below t_p1: not in the map


def test_confident_conflicts_lower_the_weight_and_remove_the_object_below_t_p2():
    P = PropagationParams.paper()
    m = SemanticObjectMap(P)
    m.update(_seg([FULL + (L["sofa"], 0.95)]), DEPTH, _pose(), CAM)
    (sofa_id,) = m.objects
    weights = []
    for _ in range(4):
        m.update(_seg([FULL + (L["chair"], 0.97)]), DEPTH, _pose(), CAM)  # > t_p1, another class
        weights.append(m.objects[sofa_id].weight if sofa_id in m.objects else None)
    # 1.0 -> 0.9 -> 0.8 -> 0.7 (not below t_p2 = 0.7) -> 0.6: removed at the 4th conflict
    assert weights[:3] == pytest.approx([0.9, 0.8, 0.7]) and weights[3] is None
    assert [o.label for o in m.objects.values()] == [L["chair"]]


def test_evidence_rule_changes_the_class_when_views_outvote_it():
    m = SemanticObjectMap(PropagationParams(view_discount=0.0))
    m.update(_seg([FULL + (L["sofa"], 0.97)]), DEPTH, _pose(), CAM)
    labels = [m.update(_seg([FULL + (L["chair"], 0.7)]), DEPTH, _pose(), CAM).labels[60, 80] for _ in range(3)]
    # one unsure chair view is corrected (posterior sofa 0.90 > 0.7); two outvote the sofa view
    assert labels == [L["sofa"], L["chair"], L["chair"]] and len(m.objects) == 1


def test_segments_below_t_iou_do_not_match():
    m = SemanticObjectMap(PropagationParams.paper())
    m.update(_seg([FULL + (L["sofa"], 0.95)]), DEPTH, _pose(), CAM)
    # a box overlapping the object by a quarter of its area: IoU 1/7 < 0.4
    out = m.update(_seg([(60, 100, 80, 120, L["chair"], 0.8)]), DEPTH, _pose(), CAM)
    assert out.labels[90, 110] == L["chair"] and out.stats["corrected"] == 0


def test_final_pass_relabels_earlier_keyframes_without_changing_the_map():
    kfs = [(_seg([FULL + (L["chair"], 0.8)]), DEPTH, _pose()),
           (_seg([FULL + (L["sofa"], 0.97)]), DEPTH, _pose()),
           (_seg([FULL + (L["sofa"], 0.97)]), DEPTH, _pose())]
    m = SemanticObjectMap(PropagationParams(view_discount=0.0))
    online = [o.labels[60, 80] for o in propagate(kfs, CAM, PropagationParams(view_discount=0.0))]
    final = [o.labels[60, 80] for o in propagate(kfs, CAM, m.params, semantic_map=m, final_pass=True)]
    assert online[0] == L["chair"] and final == [L["sofa"]] * 3
    before = {k: (o.label, o.keys.copy()) for k, o in m.objects.items()}
    m.relabel(*kfs[0], CAM)
    assert {k: o.label for k, o in m.objects.items()} == {k: v[0] for k, v in before.items()}


def test_voxel_keys_round_trip_and_invalid_depth_has_no_key():
    ijk = np.array([[0, 0, 0], [-5, 7, 1000], [2**20 - 1, -(2**20), 3]])
    assert np.array_equal(unpack_keys(pack_keys(ijk)), ijk)
    d = DEPTH.copy()
    d[:10] = 0
    keys = pixel_voxel_keys(d, _pose(), CAM)
    assert np.all(keys[:10] == -1) and np.all(keys[10:] >= 0)


def test_propagation_gives_the_same_masks_without_ground_truth():
    """The map sees segmentations, depth, poses and the camera only. The simulated segmenter is
    fed from oracles computed BEFORE, on the full sequence; the map then runs on frames of
    ``seq.without_ground_truth()`` (no labels, instances or poses: the poses come from a list,
    as a tracker would give them), with the segmentations stripped of their ground-truth source
    ids -- or with those ids scrambled. All three runs must give the same bytes."""
    seq = open_synthetic_sequence(SyntheticConfig(seed=2, num_frames=30, width=160, height=120, fps=6.0))
    cam, idx = seq.color_camera, range(0, 30, 5)
    gt_frames = [seq[i] for i in idx]
    oracles = [from_ground_truth(f.labels, f.instances) for f in gt_frames]
    poses = [f.pose for f in gt_frames]
    sim = SimulatedSegmenter(SimulatedParams(seed=4))
    geo = GeometricSegParams(normal_smoothing_px=3)

    def run(frames, transform):
        kfs = []
        for f, o, pose in zip(frames, oracles, poses):
            raw = transform(sim.corrupt(o, f.depth, f.index))
            kfs.append((filter_segmentation(raw, segment_depth(f.depth, cam, geo)), f.depth, pose, raw))
        return list(propagate(kfs, cam, PropagationParams(), final_pass=True))

    blind = seq.without_ground_truth()
    blind_frames = [blind[i] for i in idx]
    assert all(f.labels is None and f.instances is None and f.pose is None for f in blind_frames)
    rng = np.random.default_rng(0)
    a = run(gt_frames, lambda r: r)
    b = run(blind_frames, lambda r: r.stripped())
    c = run(blind_frames, lambda r: dataclasses.replace(r, source_ids=rng.integers(0, 99, len(r.classes), dtype=np.int32)))
    assert any(o.stats["matched"] + o.stats["corrected"] for o in a)  # the map did something
    for x, y, z in zip(a, b, c):
        for k in ("labels", "instances", "probability"):
            assert np.array_equal(getattr(x, k), getattr(y, k)) and np.array_equal(getattr(x, k), getattr(z, k))


def _dropped(seg):
    """R* of ``seg`` with every detection dropped (no geometric support), table kept."""
    return dataclasses.replace(seg, instance_map=np.zeros_like(seg.instance_map),
                               probability_map=np.zeros_like(seg.probability_map))


@pytest.mark.parametrize("unsupported", ["drop", "detection"])
def test_a_detection_without_geometric_support_reaches_the_map_only_through_its_raw_pixels(unsupported):
    """A full confident view makes a sofa object; a later partial view says chair but R* dropped
    it (no R_d support, e.g. a glass pane). ``"drop"`` (the paper) leaves it out of the map with
    its own class; ``"detection"`` associates its R_rgb pixels with valid depth and corrects it."""
    params = dataclasses.replace(PropagationParams(), unsupported=unsupported)
    m = SemanticObjectMap(params)
    m.update(_seg([FULL + (L["sofa"], 0.95)]), DEPTH, _pose(), CAM)
    raw = _seg([PARTIAL + (L["chair"], 0.8)])
    out = m.update(_dropped(raw), DEPTH, _pose(SHIFT), CAM, raw=raw)
    v0, v1, u0, u1 = PARTIAL
    if unsupported == "drop":
        assert np.all(out.labels[v0:v1, u0:u1] == L["chair"]) and out.stats["segments"] == 0
    else:
        assert np.all(out.labels[v0:v1, u0:u1] == L["sofa"]) and out.stats["corrected"] == 1
    # without depth under it, the raw mask gives the map nothing either way
    d = DEPTH.copy()
    d[v0:v1, u0:u1] = 0
    out = m.update(_dropped(raw), d, _pose(SHIFT), CAM, raw=raw)
    assert np.all(out.labels[v0:v1, u0:u1] == L["chair"]) and out.stats["segments"] == 0


def test_an_object_seen_only_in_partial_views_starts_from_a_detection_without_geometric_support():
    """Nothing in the map: a dropped detection with p~ > t_create starts an object (default
    rules) that a later R*-supported view of another class with lower probability is corrected by."""
    m = SemanticObjectMap(PropagationParams(view_discount=0.0))
    raw = _seg([FULL + (L["window"], 0.75)])
    first = m.update(_dropped(raw), DEPTH, _pose(), CAM, raw=raw)
    assert first.stats["created"] == 1 and next(iter(m.objects.values())).label == L["window"]
    assert SemanticObjectMap(PropagationParams.paper()).update(_dropped(raw), DEPTH, _pose(), CAM, raw=raw).stats["created"] == 0


def test_paper_rules_stay_the_papers():
    P = PropagationParams.paper()
    assert (P.t_iou, P.t_p1, P.t_p2, P.rule, P.unsupported, P.support, P.view_discount) == (
        0.4, 0.9, 0.7, "paper", "drop", "filtered", 0.0)
    d = PropagationParams()
    assert (d.t_iou, d.t_p1, d.t_p2, d.unsupported, d.t_create) == (0.4, 0.9, 0.7, "detection", 0.2)


def test_an_object_the_detector_missed_is_filled_from_the_map_inside_the_segments_it_covers():
    """fill_from_map: a view where the detector found nothing still labels the confident object's
    re-projection, but only inside R_d segments the re-projection mostly covers: its 5 cm voxels
    also hold a rim of the surface around it, which belongs to another, larger segment."""
    m = SemanticObjectMap(PropagationParams())
    m.update(_seg([FULL + (L["sofa"], 0.97)]), DEPTH, _pose(), CAM)
    (obj,) = m.objects.values()
    assert obj.probability > PropagationParams().t_p1
    v0, v1, u0, u1 = FULL
    segments = np.full((120, 160), 2, np.int32)  # the wall around the object: one large segment
    segments[v0 + 2:v1 - 2, u0 + 2:u1 - 2] = 1  # the object's own segment (R_d: a rim of edge pixels)
    segments[v0:v0 + 2, u0:u1] = 0
    missed = _seg([])  # the detector found nothing in this view
    filled = m.update(missed, DEPTH, _pose(), CAM, segments=segments)
    assert np.all(filled.labels[segments == 1] == L["sofa"]) and np.all(filled.instances[segments == 1] == obj.id)
    assert not filled.labels[segments == 2].any() and not filled.labels[segments == 0].any()
    # without the segments the whole re-projection is painted, the wall's rim included
    loose = m.update(missed, DEPTH, _pose(), CAM)
    assert (loose.labels[segments != 1] == L["sofa"]).sum() > 0
    off = SemanticObjectMap(PropagationParams(fill_from_map=False))
    off.update(_seg([FULL + (L["sofa"], 0.97)]), DEPTH, _pose(), CAM)
    assert not off.update(missed, DEPTH, _pose(), CAM, segments=segments).labels.any()
