"""The network's inputs from arrays (tasks/nn/scene_inputs.py): voxels, targets, views."""

import numpy as np
import pytest
import torch

from tasks.geometry.camera import PinholeCamera
from tasks.segmentation.labels import NYU40_ID, SCANNET20_IDS
from tasks.nn.network_config import network_config
from tasks.nn.scene_inputs import (IGNORE_INDEX, make_views, nyu40_to_train_ids, point_targets,
                                   argmax_over, classes_in_views, coverage_views, select_views, train_ids_to_nyu40, voxel_targets,
                                   voxelize_points)
from tasks.nn.sp_block import voxel_centres


def test_voxels_average_colour_in_minkowski_range_and_map_every_point():
    pts = np.array([[0.01, 0.01, 0.01], [0.04, 0.02, 0.03], [0.26, 0.0, 0.0]])
    cols = np.array([[255, 0, 0], [255, 255, 0], [0, 0, 255]], np.uint8)
    vox = voxelize_points(pts, cols, 0.1)
    assert vox.coords.dtype == np.int64 and vox.coords.shape == (2, 4)
    assert (vox.coords[:, 0] == 0).all()
    assert vox.feats.dtype == np.float32 and vox.feats.shape == (2, 3)
    assert vox.point_to_voxel.tolist() == [0, 0, 1]
    np.testing.assert_allclose(vox.feats[0], [0.5, 0.0, -0.5])  # mean of red and yellow
    np.testing.assert_allclose(vox.feats[1], [-0.5, -0.5, 0.5])
    assert vox.feats.min() >= -0.5 and vox.feats.max() <= 0.5


def test_default_origin_is_the_min_corner_on_the_voxel_grid():
    pts = np.array([[3.27, -1.03, 0.55], [3.9, 0.2, 1.0]])
    vox = voxelize_points(pts, np.zeros((2, 3)), 0.1)
    np.testing.assert_allclose(vox.origin, [3.2, -1.1, 0.5])
    assert vox.coords[:, 1:].min() == 0


def test_each_point_lies_in_its_voxel_as_the_sp_block_sees_it():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-2, 3, size=(500, 3))
    vox = voxelize_points(pts, rng.uniform(0, 1, size=(500, 3)), 0.07)
    centres = voxel_centres(torch.as_tensor(vox.coords), 1, vox.voxel_size, vox.origin).numpy()
    offset = np.abs(pts - centres[vox.point_to_voxel])
    assert offset.max() <= 0.035 + 1e-9
    # the same coordinates as voxelize's floor((p - origin) / voxel_size)
    grid = np.floor((pts - vox.origin) / 0.07).astype(np.int64)
    np.testing.assert_array_equal(vox.coords[vox.point_to_voxel, 1:], grid)


def test_normals_are_appended_as_unit_means():
    pts = np.array([[0.0, 0, 0], [0.01, 0, 0]])
    nrm = np.array([[1.0, 0, 0], [0, 1.0, 0]])
    vox = voxelize_points(pts, np.full((2, 3), 0.5), 0.1, normals=nrm)
    assert vox.feats.shape == (1, 6)
    np.testing.assert_allclose(vox.feats[0, 3:], [2 ** -0.5, 2 ** -0.5, 0], atol=1e-6)


def test_bad_inputs_are_refused():
    with pytest.raises(ValueError, match="colours"):
        voxelize_points(np.zeros((1, 3)), np.full((1, 3), 200.0), 0.1)
    with pytest.raises(ValueError, match="points"):
        voxelize_points(np.zeros((0, 3)), np.zeros((0, 3)), 0.1)


def test_sparse_tensor_of_the_voxels():
    vox = voxelize_points(np.array([[0.0, 0, 0], [1.0, 0, 0]]), np.zeros((2, 3)), 0.1)
    x = vox.sparse_tensor()
    assert x.stride == 1 and x.feats.shape == (2, 3)
    assert torch.equal(x.manager.coords(1), torch.as_tensor(vox.coords))


def test_train_ids_round_trip_and_ignore():
    assert nyu40_to_train_ids(np.array(SCANNET20_IDS)).tolist() == list(range(20))
    unscored = [0, NYU40_ID["ceiling"], NYU40_ID["otherprop"]]
    assert (nyu40_to_train_ids(np.array(unscored)) == IGNORE_INDEX).all()
    assert train_ids_to_nyu40(np.arange(20)).tolist() == list(SCANNET20_IDS)
    assert train_ids_to_nyu40(np.array([IGNORE_INDEX, 20])).tolist() == [0, 0]


def test_point_targets_from_the_nearest_ground_truth_vertex():
    gt_v = np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0]])
    gt_l = np.array([NYU40_ID["wall"], NYU40_ID["ceiling"], NYU40_ID["chair"]])
    pts = np.array([[0.02, 0, 0], [1.0, 0.01, 0], [2.0, 0, 0.5], [1.98, 0, 0]])
    t = point_targets(pts, gt_v, gt_l, max_distance=0.05)
    wall, chair = SCANNET20_IDS.index(NYU40_ID["wall"]), SCANNET20_IDS.index(NYU40_ID["chair"])
    assert t.tolist() == [wall, IGNORE_INDEX, IGNORE_INDEX, chair]  # ceiling unscored, far point


def test_voxel_targets_are_the_majority_of_their_points():
    pts = np.array([[0.01, 0, 0], [0.02, 0, 0], [0.03, 0, 0], [0.5, 0, 0], [0.9, 0, 0]])
    vox = voxelize_points(pts, np.zeros((5, 3)), 0.1)
    t = voxel_targets(vox, np.array([3, 3, 7, IGNORE_INDEX, 5]))
    assert t.tolist() == [3, IGNORE_INDEX, 5]


def test_spread_views_are_fixed_and_even():
    assert select_views(10, 5, "spread").tolist() == [1, 3, 5, 7, 9]
    assert select_views(3, 5, "spread").tolist() == [0, 1, 2]  # fewer keyframes than views
    assert select_views(0, 5, "spread").tolist() == []
    assert select_views(100, 4, "spread").tolist() == select_views(100, 4, "spread").tolist()


def test_random_views_are_distinct_sorted_and_seeded():
    a = select_views(50, 5, "random", np.random.default_rng(1))
    b = select_views(50, 5, "random", np.random.default_rng(1))
    assert a.tolist() == b.tolist() and len(set(a.tolist())) == 5 and (np.diff(a) > 0).all()
    c = select_views(50, 5, "random", torch.Generator().manual_seed(0))
    assert len(set(c.tolist())) == 5 and c.max() < 50
    with pytest.raises(ValueError, match="spread"):
        select_views(5, 2, "every")


def test_coverage_views_add_the_most_unseen_voxels_each():
    sees = [np.arange(10), np.arange(9), np.arange(10, 15), np.array([15]), np.arange(12, 16)]
    assert coverage_views(sees, 1, 16).tolist() == [0]
    assert coverage_views(sees, 2, 16).tolist() == [0, 2]  # 5 new voxels, where 1 adds none
    assert coverage_views(sees, 3, 16).tolist() == [0, 2, 3]  # 15 is the one left; 3 and 4 tie: the earlier
    # everything seen: the further picks are the largest views left (second looks), not repeats
    assert coverage_views(sees, 4, 16).tolist() == [0, 1, 2, 3]
    assert coverage_views(sees, 9, 16).tolist() == [0, 1, 2, 3, 4]  # fewer keyframes than views
    assert coverage_views([], 5, 16).tolist() == []


def test_coverage_views_beat_an_even_spread_where_the_camera_lingers():
    # 10 keyframes: the first 8 look at one wall (voxels 0..99), the last 2 at two others
    sees = [np.arange(100)] * 8 + [np.arange(100, 160), np.arange(160, 200)]
    spread, cover = select_views(10, 2, "spread"), coverage_views(sees, 2, 200)
    union = (lambda pick: len(set(np.concatenate([sees[k] for k in pick]).tolist())))  # noqa: E731
    assert union(cover) == 160 > union(spread) == 100


def test_views_are_resized_with_consistent_intrinsics():
    cfg = network_config("tiny")  # 48x64 images
    cam = PinholeCamera(160, 120, 100.0, 100.0, 79.5, 59.5)
    labels = np.zeros((2, 120, 160), np.uint16)
    labels[:, :, 80:] = NYU40_ID["chair"]  # right half
    depth = np.full((2, 120, 160), 2.0, np.float32)
    probs = np.full((2, 120, 160), 0.75, np.float32)
    views = make_views(labels, probs, np.stack([np.eye(4)] * 2), cam, depth, cfg)
    assert views.image_size == (48, 64) and len(views) == 2
    assert views.images.shape[1] == cfg.sp_block.pyramid.in_channels
    assert (views.labels[:, :, 32:] == NYU40_ID["chair"]).all()
    assert (views.labels[:, :, :32] == 0).all()
    np.testing.assert_allclose(views.intrinsics[0].numpy(), cam.scaled(64, 48).K, rtol=1e-6)
    assert torch.allclose(views.depth, torch.tensor(2.0))
    assert torch.allclose(views.images[:, -1], torch.tensor(0.75))  # the probability channel
    # the principal point stays on the image centre (pixel centres at integers)
    assert views.intrinsics[0, 0, 2].item() == pytest.approx(31.5)


def test_views_without_probabilities_or_depth():
    cfg = network_config("tiny")
    cam = PinholeCamera(64, 48, 50.0, 50.0, 31.5, 23.5)
    labels = np.ones((1, 48, 64), np.int64)
    views = make_views(labels, None, np.eye(4)[None], cam, None, cfg)
    assert views.depth is None
    assert torch.allclose(views.images[:, -1], torch.tensor(1.0))  # 1 on labelled pixels
    with pytest.raises(ValueError, match="camera"):
        make_views(labels, None, np.eye(4)[None], PinholeCamera(32, 24, 1, 1, 0, 0), None, cfg)


def test_the_classes_a_view_shows_are_its_scored_labels_and_the_rooms_structure():
    views = np.array([[[0, 4, 4], [4, 13, 4]], [[0, 0, 39], [5, 5, 5]]])  # NYU40; 0 unlabelled, 13 unscored
    # bed, chair, otherfurniture; wall and floor always (a COCO segmenter never shows them)
    assert np.flatnonzero(classes_in_views(views)).tolist() == [0, 1, 3, 4, 19]
    assert np.flatnonzero(classes_in_views(np.zeros((1, 2, 2), int))).tolist() == [0, 1]


def test_argmax_over_the_allowed_classes_only():
    logits = np.array([[3.0, 1.0, 2.0], [0.0, 5.0, 4.0]])
    assert argmax_over(logits, None).tolist() == [0, 1]
    assert argmax_over(logits, np.array([False, True, True])).tolist() == [2, 1]  # the best allowed
    assert argmax_over(logits, np.zeros(3, bool)).tolist() == [0, 1]  # nothing allowed: no restriction
