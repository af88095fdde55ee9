"""Geometric depth segmentation R_d and R* = R_rgb . R_d (tasks/segmentation/geometric_segmentation.py)."""

import numpy as np
import pytest

from tasks.geometry.camera import PinholeCamera
from tasks.segmentation.geometric_segmentation import (GeometricSegParams, filter_instances, geometric_mask,
                                          normals_from_depth, segment_depth)
from tests.scenes import look_at, render_depth

CAM = PinholeCamera(320, 240, 262.5, 262.5, 159.5, 119.5)
SMALL = PinholeCamera(160, 120, 131.25, 131.25, 79.5, 59.5)
# The scenes here are noise-free: their normals need no smoothing, so the edge rules are seen
# sharp (the default, 3 px, is for Kinect-like noisy depth).
SHARP = GeometricSegParams(normal_smoothing_px=0)


def _rays(cam):
    v, u = np.mgrid[0 : cam.height, 0 : cam.width]
    return (u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy


def _quad(o3d, corners):
    m = o3d.geometry.TriangleMesh()
    m.vertices = o3d.utility.Vector3dVector(np.asarray(corners, float))
    m.triangles = o3d.utility.Vector3iVector(np.array([[0, 1, 2], [0, 2, 3]]))
    return o3d.t.geometry.TriangleMesh.from_legacy(m)


@pytest.fixture(scope="module")
def box_on_floor():
    """A 0.6 x 0.5 x 0.6 m box on a floor in front of a wall (world up = -y, as look_at has it).

    Returns the depth, the surface of every pixel (0 floor, 1 wall, 2 box, -1 none) and the box
    face of every box pixel (the world axis of its normal: 0 side x, 1 top, 2 side z).
    """
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(_quad(o3d, [(-5, 0, -2), (5, 0, -2), (5, 0, 3), (-5, 0, 3)]))  # floor y = 0
    scene.add_triangles(_quad(o3d, [(-5, 0, 3), (5, 0, 3), (5, -3, 3), (-5, -3, 3)]))  # wall z = 3
    box = o3d.geometry.TriangleMesh.create_box(0.6, 0.5, 0.6).translate((-0.3, -0.5, 1.6))
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(box))
    pose = look_at((1.0, -1.3, 0.1), (0.0, -0.3, 1.9))
    depth = render_depth(scene, CAM, pose)
    # The ground truth from the same rays, through the scenes helper's pixel centres.
    rx, ry = _rays(CAM)
    d = np.stack([rx, ry, np.ones_like(rx)], -1).reshape(-1, 3) @ pose[:3, :3].T
    rays = np.concatenate([np.repeat(pose[None, :3, 3], len(d), 0), d], 1).astype(np.float32)
    hit = scene.cast_rays(o3d.core.Tensor(rays))
    gid = hit["geometry_ids"].numpy().astype(np.int64).reshape(depth.shape)
    surface = np.where(depth > 0, gid, -1)
    face = np.abs(hit["primitive_normals"].numpy()).argmax(1).reshape(depth.shape)
    return depth, surface, np.where(surface == 2, face, -1)


def _majority(seg, where):
    ids, counts = np.unique(seg[where], return_counts=True)
    return int(ids[counts.argmax()]), counts.max() / where.sum()


def test_floor_wall_and_box_become_separate_segments_and_the_convex_box_stays_one(box_on_floor):
    depth, surface, face = box_on_floor
    assert {0, 1, 2} <= set(np.unique(surface))
    seg = segment_depth(depth, CAM, SHARP)
    owner = {}
    for s, name in ((0, "floor"), (1, "wall"), (2, "box")):
        owner[name], share = _majority(seg, surface == s)
        assert owner[name] > 0 and share > 0.85, (name, share)
        # the segment does not leak onto another surface (concave edges and occlusions split)
        assert (surface[seg == owner[name]] == s).mean() > 0.995, name
    assert len(set(owner.values())) == 3, owner
    # The box shows its top and two sides; its edges between them are convex: one segment.
    faces = [f for f in range(3) if (face == f).sum() > 200]
    assert len(faces) == 3
    for f in faces:
        fid, share = _majority(seg, face == f)
        assert fid == owner["box"] and share > 0.8, (f, fid, share)
    # Only edge bands and invalid depth are left uncovered.
    assert geometric_mask(seg).mean() > 0.85
    assert np.array_equal(np.unique(seg)[1:], np.arange(1, seg.max() + 1))  # ids 1..N


def test_downsampled_segmentation_finds_the_same_three_surfaces(box_on_floor):
    depth, surface, _ = box_on_floor
    seg = segment_depth(depth, CAM, GeometricSegParams(downsample=2, neighbour_px=1, normal_step_px=1, normal_smoothing_px=0))
    assert seg.shape == depth.shape and seg.dtype == np.int32
    owners = {_majority(seg, surface == s)[0] for s in range(3)}
    assert len(owners) == 3 and 0 not in owners


def _fold(cam, slope, convex):
    """Depth of two planes meeting in a vertical line at x = 0, z = 2 m, at +-slope (dz/dx)."""
    rx, _ = _rays(cam)
    # z = 2 + slope |x| (fold nearest: convex ridge) or z = 2 - slope |x| (fold farthest: concave)
    sign = 1.0 if convex else -1.0
    return (2.0 / (1.0 - sign * slope * np.abs(rx))).astype(np.float32)


def test_a_concave_fold_splits_and_a_convex_fold_does_not():
    convex = segment_depth(_fold(SMALL, 1.0, convex=True), SMALL, SHARP)
    assert convex.max() == 1 and geometric_mask(convex).mean() > 0.97
    concave = segment_depth(_fold(SMALL, 1.0, convex=False), SMALL, SHARP)
    assert concave.max() == 2
    left, right = concave[:, :70], concave[:, 90:]
    assert len(np.unique(left[left > 0])) == 1 and len(np.unique(right[right > 0])) == 1
    assert left.max() != right.max()
    # A gentle fold (10 degrees between the normals) is below concave_angle_deg = 20: one segment.
    assert segment_depth(_fold(SMALL, np.tan(np.radians(5)), convex=False), SMALL, SHARP).max() == 1


def _square_in_front_of_wall(cam, half=0.3):
    rx, ry = _rays(cam)
    depth = np.full((cam.height, cam.width), 3.0, np.float32)  # fronto-parallel wall at 3 m
    inside = (np.abs(rx * 1.5) < half) & (np.abs(ry * 1.5) < half)
    depth[inside] = 1.5  # a parallel square at 1.5 m: same normals, only the depth jumps
    return depth, inside


def test_a_depth_discontinuity_separates_an_object_from_the_wall_behind_it():
    depth, inside = _square_in_front_of_wall(SMALL)
    seg = segment_depth(depth, SMALL, SHARP)
    square, share_sq = _majority(seg, inside)
    wall, share_wall = _majority(seg, ~inside)
    assert square > 0 and wall > 0 and square != wall
    assert share_sq > 0.85 and share_wall > 0.85
    assert seg.max() == 2
    # The normals agree, so only the jump test separates them: a 1 cm step, below the threshold
    # (5.9 cm at 3 m), does not.
    depth[inside] = 2.99
    assert segment_depth(depth, SMALL, SHARP).max() == 1
    # Components below min_segment_px are dropped (the square has ~3000 px).
    assert segment_depth(depth, SMALL, GeometricSegParams(min_segment_px=int(inside.sum()) + 1, normal_smoothing_px=0)).max() == 1


def test_invalid_depth_gives_no_segment():
    depth, _ = _square_in_front_of_wall(SMALL)
    depth[5:20, 5:40] = 0.0
    depth[80:100, 100:150] = np.nan
    depth[30:40, 120:150] = np.inf
    depth[100:110, 5:30] = -1.0
    seg = segment_depth(depth, SMALL, SHARP)
    assert not seg[5:20, 5:40].any() and not seg[80:100, 100:150].any()
    assert not seg[30:40, 120:150].any() and not seg[100:110, 5:30].any()
    assert seg.max() == 2
    assert not segment_depth(np.zeros((120, 160), np.float32), SMALL).any()
    with pytest.raises(ValueError, match="float metres"):
        segment_depth(np.full((120, 160), 1500, np.uint16), SMALL)
    with pytest.raises(ValueError, match="camera"):
        segment_depth(np.ones((100, 160), np.float32), SMALL)
    with pytest.raises(ValueError, match="downsample"):
        GeometricSegParams(downsample=0)


def test_normals_of_a_plane_are_exact_and_point_at_the_camera():
    n_true = np.array([0.3, -0.5, -0.8])
    n_true /= np.linalg.norm(n_true)
    rx, ry = _rays(CAM)
    # plane n . p = -2 m (facing the camera): z = -2 / (n . (rx, ry, 1))
    depth = (-2.0 / (n_true[0] * rx + n_true[1] * ry + n_true[2])).astype(np.float32)
    assert (depth > 0).all()
    n = normals_from_depth(depth, CAM, SHARP)
    assert n.shape == (240, 320, 3) and n.dtype == np.float32
    err = np.linalg.norm(n - n_true, axis=-1)  # ~ the angle in radians
    assert err.max() < 5e-5, err.max()  # float32; every pixel, the image border (one-sided) included
    smoothed = normals_from_depth(depth, CAM, GeometricSegParams(normal_smoothing_px=2))
    assert np.linalg.norm(smoothed - n_true, axis=-1).max() < 5e-5
    # Undefined: invalid depth, and a pixel with no valid neighbour along a row.
    depth[10:20, 10:20] = 0
    depth[50, :] = 0
    depth[50, 100] = 2.0
    depth[49, 100] = depth[51, 100] = 0
    n = normals_from_depth(depth, CAM, SHARP)
    assert np.isnan(n[10:20, 10:20]).all() and np.isnan(n[50, 100]).all()
    assert np.isfinite(n[30:40, 30:40]).all()


def test_normals_next_to_a_depth_jump_belong_to_their_own_surface():
    depth, inside = _square_in_front_of_wall(SMALL)
    n = normals_from_depth(depth, SMALL, SHARP)
    assert np.abs(n - np.array([0, 0, -1], np.float32)).max() < 1e-5  # both planes face the camera


def test_filter_instances_keeps_covered_pixels_and_drops_unsupported_instances():
    rd = np.zeros((40, 40), bool)
    rd[:, :20] = True  # the geometric map covers the left half
    inst = np.zeros((40, 40), np.int32)
    inst[5:15, 10:30] = 1  # half covered
    inst[20:30, 25:35] = 2  # entirely outside R_d: no geometric support
    inst[30:40, 0:20] = 7  # fully covered, id kept
    inst[0:4, 19:39] = 3  # 4 of 80 px covered: 5 % support
    out = filter_instances(inst, rd)
    assert out.dtype == inst.dtype
    assert (out[5:15, 10:20] == 1).all() and not out[5:15, 20:30].any()  # R* = R_rgb . R_d
    assert not (out == 2).any()
    assert (out[30:40, 0:20] == 7).all()
    assert not (out == 3).any()  # below the default 10 % share
    kept = filter_instances(inst, rd, min_support_share=0.0)
    assert (kept == 3).sum() == 4 and not (kept == 2).any()
    assert not out[~rd].any()
    assert np.array_equal(filter_instances(inst, np.ones_like(rd)), inst)
    with pytest.raises(ValueError, match="shape"):
        filter_instances(inst, rd[:10])
