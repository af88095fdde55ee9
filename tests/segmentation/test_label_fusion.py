"""Label fusion onto mesh vertices, its writers and the transfer to ground truth (tasks/segmentation/label_fusion.py)."""

import numpy as np
import pytest

from tasks.segmentation import label_fusion as lf
from tasks.geometry.camera import PinholeCamera
from tasks.segmentation.labels import NYU40_ID as L
from tasks.segmentation.labels import NYU40_PALETTE
from tasks.metrics.semantic import confusion_matrix, iou_per_class, miou

CAM = PinholeCamera(160, 120, 131.25, 131.25, 79.5, 59.5)
DEPTH = np.full((120, 160), 2.0, np.float32)


@pytest.fixture
def tiny_mesh():
    """A 1 m x 0.6 m grid of vertices on the plane z = 2 m (2 triangles per cell) and, behind it
    at z = 3 m, one hidden vertex (the last)."""
    xs, ys = np.meshgrid(np.linspace(-0.5, 0.5, 11), np.linspace(-0.3, 0.3, 7))
    v = np.column_stack([xs.ravel(), ys.ravel(), np.full(xs.size, 2.0)])
    faces = []
    for r in range(6):
        for c in range(10):
            a = r * 11 + c
            faces += [(a, a + 1, a + 12), (a, a + 12, a + 11)]
    v = np.vstack([v, [0.0, 0.0, 3.0]])
    return v, np.asarray(faces, np.int32)


def _halves(left, right, p=0.9):
    """Labels: ``left`` on u < 80, ``right`` on u >= 80; probability p."""
    lab = np.full((120, 160), left, np.uint16)
    lab[:, 80:] = right
    return lab, np.full((120, 160), p, np.float32)


def test_vertices_take_the_label_of_the_pixels_that_see_them(tiny_mesh):
    v, _ = tiny_mesh
    lab, prob = _halves(L["chair"], L["table"])
    fused = lf.fuse_labels(v, [(lab, prob, None, DEPTH, np.eye(4))] * 2, CAM)
    left = v[:-1, 0] < -0.02
    right = v[:-1, 0] > 0.02
    assert np.all(fused.labels[:-1][left] == L["chair"]) and np.all(fused.labels[:-1][right] == L["table"])
    assert fused.labels[-1] == 0 and fused.views[-1] == 0  # hidden behind the plane: no vote
    assert np.all(fused.views[:-1] == 2)


def test_count_and_bayes_votes_differ_as_documented(tiny_mesh):
    v, _ = tiny_mesh
    unsure = _halves(L["chair"], L["chair"], 0.55)
    sure = _halves(L["table"], L["table"], 0.99)
    kfs = [(*unsure, None, DEPTH, np.eye(4))] * 2 + [(*sure, None, DEPTH, np.eye(4))]
    count = lf.fuse_labels(v, kfs, CAM, lf.FusionParams(mode="count"))
    bayes = lf.fuse_labels(v, kfs, CAM, lf.FusionParams(mode="bayes"))
    assert count.labels[0] == L["chair"] and count.confidence[0] == pytest.approx(2 / 3)
    # log(0.55 * 19 / 0.45) * 2 = 6.3 < log(0.99 * 19 / 0.01) = 7.5
    assert bayes.labels[0] == L["table"] and 0.5 < bayes.confidence[0] < 1


def test_instances_come_from_the_mask_ids(tiny_mesh):
    v, _ = tiny_mesh
    lab, prob = _halves(L["chair"], L["table"])
    inst = np.where(np.arange(160)[None, :] < 80, 7, 9).repeat(120, 0).astype(np.int32)
    fused = lf.fuse_labels(v, [(lab, prob, inst, DEPTH, np.eye(4))], CAM, lf.FusionParams(min_instance_vertices=5))
    assert set(fused.instance_table) == {7, 9}
    assert fused.instance_table[7][0] == L["chair"] and fused.instance_table[9][0] == L["table"]
    assert np.all(fused.instances[fused.labels == 0] == 0)
    recs = lf.instance_records(fused)
    assert [r["id"] for r in recs] == [7, 9] and all(len(r["vertices"]) >= 5 for r in recs)


def test_labels_txt_is_one_nyu40_id_per_line_per_vertex(tmp_path):
    labels = np.array([0, 5, 40, 7, 1], np.uint16)
    path = tmp_path / "labels.txt"
    lf.write_labels_txt(path, labels)
    text = path.read_text()
    assert text == "0\n5\n40\n7\n1\n"
    assert np.array_equal(lf.read_labels_txt(path), labels)


def test_semantic_mesh_ply_has_palette_colours(tmp_path, tiny_mesh):
    import open3d as o3d

    v, f = tiny_mesh
    labels = np.where(v[:, 0] < 0, L["chair"], L["table"]).astype(np.uint16)
    path = tmp_path / "semantic_mesh.ply"
    lf.write_semantic_mesh_ply(path, v, f, labels)
    m = o3d.io.read_triangle_mesh(str(path))
    assert len(m.vertices) == len(v) and len(m.triangles) == len(f)
    got = np.rint(np.asarray(m.vertex_colors) * 255).astype(np.uint8)
    assert np.array_equal(got, NYU40_PALETTE[labels])


def test_instance_map_json_and_scannet_layout(tmp_path):
    recs = [dict(id=3, label=5, score=0.8, vertices=[0, 2]), dict(id=4, label=7, score=0.6, vertices=[1])]
    lf.write_instances_json(tmp_path / "instances.json", recs)
    assert lf.read_instances_json(tmp_path / "instances.json") == recs
    top = lf.write_scannet_instances(tmp_path / "pred", "scene0000_00", recs, num_vertices=4)
    lines = top.read_text().splitlines()
    assert lines[0].split()[1:] == ["5", "0.800000"]
    assert np.array_equal(lf.read_labels_txt(tmp_path / "pred" / lines[0].split()[0]), [1, 0, 1, 0])


def test_transfer_counts_ground_truth_vertices_far_from_the_reconstruction_as_unlabelled():
    gt_v = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]], float)
    gt_labels = np.array([L["chair"], L["chair"], L["table"], L["table"]])
    rec_v = np.array([[0.01, 0, 0], [2.02, 0, 0]])  # near GT vertices 0 and 2 only
    on_gt = lf.transfer_to_vertices(rec_v, np.array([L["chair"], L["table"]], np.uint16), gt_v, max_distance_m=0.05)
    assert on_gt.tolist() == [L["chair"], 0, L["table"], 0]
    m = confusion_matrix(gt_labels, on_gt)
    ious = iou_per_class(m)
    assert miou(m) == pytest.approx(0.5) and np.nanmax(ious) == pytest.approx(0.5)
    # a larger radius reaches them all
    assert lf.transfer_to_vertices(rec_v, np.array([5, 7]), gt_v, max_distance_m=1.5).tolist() == [5, 5, 7, 7]


def test_the_headline_score_counts_the_observed_ground_truth_vertices_and_the_others_stay_under_their_names():
    """ScanNet's ground truth covers only what its sensor saw: a GT vertex no frame observed is not
    held against the method in ``miou``; ``miou_all`` still counts it, as an error."""
    gt_v = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]], float)
    gt_labels = np.array([L["chair"], L["chair"], L["table"], L["table"]])
    rec_v, rec_labels = np.array([[0.01, 0, 0], [2.02, 0, 0]]), np.array([L["chair"], L["table"]], np.uint16)
    poses = np.tile(np.eye(4), (3, 1, 1))
    observed = np.array([True, False, True, False])  # vertices 1 and 3: no frame saw them
    s = lf.score_on_ground_truth(rec_v, rec_labels, poses, poses, gt_v, gt_labels, 0.05, observed)
    m = s.metrics("")
    assert m["miou"] == pytest.approx(1.0) and m["miou_all"] == pytest.approx(0.5)
    assert m["miou_reconstructed"] == pytest.approx(1.0) and s.observed_share == 0.5
    # an observed vertex the reconstruction missed is an error in the headline too
    s = lf.score_on_ground_truth(rec_v, rec_labels, poses, poses, gt_v, gt_labels, 0.05, np.array([True, True, True, False]))
    assert s.metrics("")["miou"] == pytest.approx(0.75)  # chair 1/2, table 1/1
    everything = lf.score_on_ground_truth(rec_v, rec_labels, poses, poses, gt_v, gt_labels, 0.05)
    assert everything.metrics("")["miou"] == everything.metrics("")["miou_all"] == pytest.approx(0.5)
    with pytest.raises(ValueError, match="observed has 2 entries for 4"):
        lf.score_on_ground_truth(rec_v, rec_labels, poses, poses, gt_v, gt_labels, 0.05, np.array([True, False]))
