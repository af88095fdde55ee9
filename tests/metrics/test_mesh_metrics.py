"""Reconstruction metrics on hand-made meshes with hand-computed answers."""

from __future__ import annotations

import numpy as np
import pytest

from tasks.geometry.camera import PinholeCamera
from tasks.metrics.mesh import (
    observed_mask,
    point_to_mesh_distance,
    reconstruction_metrics,
    sample_surface,
    triangle_areas,
)


def grid_plane(n: int, size: float = 1.0, z: float = 0.0, skip=lambda i, j: False):
    """A size x size square at height z (centred at the origin) as an n x n grid of cells (2
    triangles each); cells where ``skip(i, j)`` are left out."""
    xs = np.linspace(-size / 2, size / 2, n + 1)
    X, Y = np.meshgrid(xs, xs, indexing="ij")
    verts = np.stack([X.ravel(), Y.ravel(), np.full(X.size, z)], axis=1)
    idx = lambda i, j: i * (n + 1) + j  # noqa: E731
    faces = []
    for i in range(n):
        for j in range(n):
            if skip(i, j):
                continue
            faces += [(idx(i, j), idx(i + 1, j), idx(i + 1, j + 1)), (idx(i, j), idx(i + 1, j + 1), idx(i, j + 1))]
    return verts, np.array(faces, dtype=np.int64)


def cube(side: float = 1.0):
    """An axis-aligned cube centred at the origin: 8 vertices, 12 triangles."""
    h = side / 2
    v = np.array([[x, y, z] for x in (-h, h) for y in (-h, h) for z in (-h, h)], dtype=np.float64)
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    f = [t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))]
    return v, np.array(f, dtype=np.int64)


# ----------------------------------------------------------------------------- sampling
def test_sample_surface_is_area_uniform_and_deterministic():
    v, f = cube(1.0)
    assert triangle_areas(v, f).sum() == pytest.approx(6.0)
    p1, fi1 = sample_surface(v, f, density_per_m2=2000, seed=4)
    p2, fi2 = sample_surface(v, f, density_per_m2=2000, seed=4)
    p3, _ = sample_surface(v, f, density_per_m2=2000, seed=5)
    assert p1.shape == (12000, 3) and np.array_equal(p1, p2) and np.array_equal(fi1, fi2)
    assert not np.array_equal(p1, p3)
    np.testing.assert_allclose(np.abs(p1).max(axis=1), 0.5, atol=1e-12)  # all on the surface
    counts = np.bincount(fi1 // 2, minlength=6)  # per cube face: 2000 expected each
    assert np.all(np.abs(counts - 2000) < 200)
    # uniform inside a face: the x coordinate of samples on the z = -0.5 face has mean 0, var 1/12
    on = np.isclose(p1[:, 2], -0.5)
    assert abs(p1[on, 0].mean()) < 0.02 and p1[on, 0].var() == pytest.approx(1 / 12, rel=0.1)


# ----------------------------------------------------------------------------- accuracy
def test_plane_shifted_one_cm_along_its_normal():
    gt_v, gt_f = grid_plane(4)
    rec_v, rec_f = grid_plane(4, z=0.01)
    gt_pts, _ = sample_surface(gt_v, gt_f, 5000, seed=0)
    m = reconstruction_metrics(rec_v, rec_f, gt_v, gt_f, gt_pts, threshold_m=0.05)
    assert m.accuracy_m == pytest.approx(0.01, abs=1e-6)
    assert m.completeness_m == pytest.approx(0.01, abs=1e-6)
    assert m.precision == 1.0 and m.recall == 1.0 and m.fscore == 1.0
    m2 = reconstruction_metrics(rec_v, rec_f, gt_v, gt_f, gt_pts, threshold_m=0.005)
    assert m2.precision == 0.0 and m2.recall == 0.0 and m2.fscore == 0.0
    assert m.rec_sampling == "area" and m.num_rec_samples == 10_000  # 1 m^2 at 1 sample / cm^2


def test_cube_offset_one_cm_along_each_face_normal():
    """The reconstruction is the unit cube grown by 1 cm along every face normal (side 1.02).
    Completeness: each GT point projects inside the bigger face 1 cm away -> exactly 1 cm.
    Accuracy: 1 cm over the part of each face above the GT face, sqrt(1 cm^2 + overhang^2) on the
    1 cm rim: the hand integral below."""
    gt_v, gt_f = cube(1.0)
    rec_v, rec_f = cube(1.02)
    gt_pts, _ = sample_surface(gt_v, gt_f, 3000, seed=1)
    m = reconstruction_metrics(rec_v, rec_f, gt_v, gt_f, gt_pts, threshold_m=0.05)
    assert m.completeness_m == pytest.approx(0.01, abs=1e-6)
    # mean over a 1.02 x 1.02 face of sqrt(h^2 + dx^2 + dy^2), dx = max(|x| - 0.5, 0), h = 1 cm
    g = (np.arange(2040) + 0.5) / 2000 - 0.51
    dx = np.maximum(np.abs(g) - 0.5, 0)
    expected = np.sqrt(0.01**2 + dx[:, None] ** 2 + dx[None, :] ** 2).mean()  # ~1.016 cm
    assert m.accuracy_m == pytest.approx(expected, abs=2e-5)
    assert m.precision == 1.0 and m.recall == 1.0


# ----------------------------------------------------------------------------- completeness
def test_a_hole_lowers_completeness_and_recall_by_the_expected_amount():
    """GT: 1 x 1 m plane; reconstruction: the same plane without a central 0.2 x 0.2 m square.
    A GT point in the hole is at Chebyshev distance a - max(|x|, |y|) (a = 0.1) from the rim, so
    completeness = (1/A) * int_hole (a - r) = 4 a^3 / 3 = 1.333 mm and recall at 5 cm = 1 - (2a - 0.1)^2
    = 0.99 (the hole's inner 0.1 x 0.1 m is farther than 5 cm from the reconstruction)."""
    n = 20  # 5 cm cells: cells 8..11 span [-0.1, 0.1]
    gt_v, gt_f = grid_plane(n)
    rec_v, rec_f = grid_plane(n, skip=lambda i, j: 8 <= i < 12 and 8 <= j < 12)
    assert triangle_areas(rec_v, rec_f).sum() == pytest.approx(0.96)
    gt_pts, _ = sample_surface(gt_v, gt_f, 100_000, seed=2)
    m = reconstruction_metrics(rec_v, rec_f, gt_v, gt_f, gt_pts, threshold_m=0.05)
    # exactly the hand formula at these samples ...
    r = np.abs(gt_pts[:, :2]).max(axis=1)
    hand = np.where(r < 0.1, 0.1 - r, 0.0)
    assert m.completeness_m == pytest.approx(hand.mean(), abs=1e-7)
    assert m.recall == np.mean(hand < 0.05)
    # ... and the analytic values up to sampling noise (about 3e-5 m and 6e-4 for 1e5 samples)
    assert m.completeness_m == pytest.approx(4 * 0.1**3 / 3, abs=1.2e-4)
    assert m.recall == pytest.approx(0.99, abs=0.0025)
    assert m.accuracy_m == pytest.approx(0.0, abs=1e-6) and m.precision == 1.0
    assert m.fscore == pytest.approx(2 * m.recall / (1 + m.recall))
    # at a 1 cm threshold the hole minus a 1 cm rim is missed: 1 - 0.18^2
    m1 = reconstruction_metrics(rec_v, rec_f, gt_v, gt_f, gt_pts, threshold_m=0.01)
    assert m1.recall == np.mean(hand < 0.01)
    assert m1.recall == pytest.approx(1 - 0.18**2, abs=0.0025)


# ----------------------------------------------------------------------------- P / R / F by hand
def test_precision_recall_fscore_hand_computed_on_a_point_cloud():
    gt_v, gt_f = grid_plane(1, size=10.0)  # z = 0, two big triangles
    heights = np.array([0.01, 0.02, 0.04, 0.06, 0.10])
    xs = np.arange(5, dtype=np.float64) - 2.0
    rec = np.stack([xs, np.zeros(5), heights], axis=1)  # a point cloud: no faces
    # observed GT points: one under each reconstructed point, and 3 far from all of them
    gt_pts = np.concatenate([np.stack([xs, np.zeros(5), np.zeros(5)], axis=1), [[0, 3, 0], [0, -3, 0], [3, 3, 0]]])
    m = reconstruction_metrics(rec, None, gt_v, gt_f, gt_pts, threshold_m=0.05)
    assert m.rec_sampling == "vertices" and m.num_rec_samples == 5 and m.num_gt_points == 8
    assert m.accuracy_m == pytest.approx(heights.mean())  # 4.6 cm
    assert m.accuracy_median_m == pytest.approx(0.04)
    assert m.precision == pytest.approx(3 / 5)
    assert m.recall == pytest.approx(3 / 8)  # the 3 GT points under the lowest 3
    assert m.fscore == pytest.approx(2 * (3 / 5) * (3 / 8) / (3 / 5 + 3 / 8))
    # nearest reconstructed points: (0, +-3, 0) -> (0, 0, 0.04); (3, 3, 0) -> (2, 0, 0.10)
    far = [np.hypot(3, 0.04), np.hypot(3, 0.04), np.sqrt(1 + 9 + 0.01)]
    assert m.completeness_m == pytest.approx((heights.sum() + sum(far)) / 8)
    m2 = reconstruction_metrics(rec, np.zeros((0, 3), int), gt_v, gt_f, gt_pts, threshold_m=0.03)
    assert m2.precision == pytest.approx(2 / 5) and m2.recall == pytest.approx(2 / 8)


def test_empty_reconstruction_and_bad_inputs_raise():
    gt_v, gt_f = grid_plane(2)
    pts = np.zeros((3, 3))
    with pytest.raises(ValueError, match="empty"):
        reconstruction_metrics(np.zeros((0, 3)), np.zeros((0, 3), int), gt_v, gt_f, pts)
    with pytest.raises(ValueError, match="observed"):
        reconstruction_metrics(gt_v, gt_f, gt_v, gt_f, np.zeros((0, 3)))
    with pytest.raises(ValueError, match="face indices"):
        reconstruction_metrics(gt_v, gt_f + 100, gt_v, gt_f, pts)


def test_point_to_mesh_distance_far_from_the_origin():
    v, f = grid_plane(2)
    offset = np.array([5000.0, -3000.0, 100.0])  # float32 would lose mm here without recentring
    q = np.array([[0.1, 0.2, 0.003], [0.0, 0.0, -0.25]]) + offset
    np.testing.assert_allclose(point_to_mesh_distance(q, v + offset, f), [0.003, 0.25], atol=2e-6)


# ----------------------------------------------------------------------------- observed_mask
CAM = PinholeCamera(64, 48, 40.0, 40.0, 31.5, 23.5)


def test_observed_mask_one_camera_and_a_plane():
    """Camera at the origin looking along +z at a wall z = 2 m filling the image (depth = 2 m),
    except a block of invalid pixels."""
    depth = np.full((48, 64), 2.0, dtype=np.float32)
    depth[:, 50:] = 0.0  # invalid columns 50..63
    pose = np.eye(4)

    def world_at(u, v, z):  # back-project pixel (u, v) to depth z
        return [(u - CAM.cx) / CAM.fx * z, (v - CAM.cy) / CAM.fy * z, z]

    pts = np.array(
        [
            world_at(10, 10, 2.0),  # on the wall, in view: observed
            world_at(10, 10, 2.03),  # 3 cm off the wall: within the 5 cm tolerance
            world_at(20, 30, 3.0),  # behind the wall (occluded): not observed
            world_at(20, 30, 1.0),  # in front of the wall (free space): not observed
            world_at(70, 10, 2.0),  # outside the image: not observed
            world_at(55, 10, 2.0),  # on an invalid depth pixel: not observed
            [0.0, 0.0, -2.0],  # behind the camera: not observed
            world_at(49.49, 5, 2.0),  # rounds to pixel 49 (valid)
            world_at(49.5, 5, 2.0),  # rounds to pixel 50 (invalid): pixel centres at integers
            world_at(-0.49, 0, 2.0),  # still pixel 0
            world_at(-0.51, 0, 2.0),  # left of the image
        ]
    )
    expected = [True, True, False, False, False, False, False, True, False, True, False]
    assert observed_mask(pts, [pose], [depth], CAM).tolist() == expected
    assert observed_mask(pts, [pose], [depth], CAM, tolerance_m=0.02).tolist()[1] is False

    # A second camera, 1 m to the right, sees the point that was outside the first image; frames
    # stream from a generator; a non-finite pose is skipped.
    pose2 = np.eye(4)
    pose2[0, 3] = world_at(70, 10, 2.0)[0] - world_at(10, 10, 2.0)[0]
    frames = (d for d in [depth, depth, depth])
    seen = observed_mask(pts, [pose, np.full((4, 4), np.nan), pose2], frames, CAM)
    assert seen[4] and seen.tolist()[:4] == expected[:4]


def test_observed_mask_checks_lengths_and_sizes():
    pts = np.zeros((2, 3))
    depth = np.ones((48, 64), np.float32)
    with pytest.raises(ValueError):
        observed_mask(pts, [np.eye(4), np.eye(4)], (d for d in [depth]), CAM)
    with pytest.raises(ValueError, match="camera"):
        observed_mask(pts, [np.eye(4)], [np.ones((10, 10), np.float32)], CAM)


def test_surface_samples_do_not_depend_on_the_order_of_vertices_and_faces():
    """Open3D lists the same marching-cubes mesh in another vertex / face order from run to run:
    the samples (and so accuracy) must be a function of the surface alone."""
    v, f = grid_plane(6)
    v = v + np.random.default_rng(1).normal(0, 0.01, v.shape)  # not flat: corners differ in z
    rng = np.random.default_rng(0)
    perm_v = rng.permutation(len(v))
    inverse = np.argsort(perm_v)
    f2 = inverse[f][rng.permutation(len(f))]  # the same triangles, renumbered and reordered
    f2 = np.roll(f2, 1, axis=1)  # and their corners rotated
    p1, i1 = sample_surface(v, f, density_per_m2=2000, seed=3)
    p2, i2 = sample_surface(v[perm_v], f2, density_per_m2=2000, seed=3)
    np.testing.assert_array_equal(p1, p2)
    assert np.array_equal(np.sort(v[f[i1]].reshape(len(i1), -1), axis=1),
                          np.sort(v[perm_v][f2[i2]].reshape(len(i2), -1), axis=1))  # face_index: as given
