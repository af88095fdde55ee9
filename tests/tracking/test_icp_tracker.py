"""The ICP tracker (tasks.tracking.icp_tracker) on exact renders of the box room of tests/scenes.py.

Images are 320x240 (the default pyramid on them: 160x120 and 80x60 for every frame, 40x30 until the
velocity is measured (skip_coarsest_level), 320x240
for the refinement of keyframes), so the module runs in a few seconds once numba's cache is warm
(a cold compile adds ~10-20 s).
"""

import inspect
import re

import numpy as np
import pytest

from tasks.tracking import icp_kernels as K, icp_photometric as P
from tasks.tracking.icp_params import ICPParams
from tasks.tracking.icp_registration import se3_exp
from tasks.tracking.icp_tracker import ICPTracker, track_icp
from tests.scenes import (CAM, N, box_room_scene, look_at, relative_errors, render_blocks, render_depth, render_rgbd,
                          trajectory)


@pytest.fixture(scope="module")
def scene():
    return box_room_scene()


@pytest.fixture(scope="module")
def sequence(scene):
    gt = trajectory()
    frames = [render_rgbd(scene, T) for T in gt]
    return gt, frames


def run(frames, params=ICPParams(), valid=None, on_frame=None):
    valid = [True] * len(frames) if valid is None else valid
    gen = ((ok, c, d) for ok, (c, d) in zip(valid, frames))  # plain tuples: no ground truth in reach
    return track_icp(gen, len(frames), CAM, params, on_frame=on_frame)


def test_recovers_known_trajectory(sequence):
    gt, frames = sequence
    res = run(frames)
    assert not res.lost.any(), res.notes
    np.testing.assert_allclose(res.poses[0], np.eye(4), atol=1e-12)  # the first camera is the world
    err = relative_errors(res.poses, gt)
    assert err[:, 0].max() < 0.005, err[:, 0].max()
    assert err[:, 1].max() < 0.5, err[:, 1].max()
    assert np.all(res.fitness[1:] > 0.5)
    assert np.all(res.seconds > 0)


def test_tracker_is_given_colour_and_depth_only():
    # The interface has no way to receive poses: frames are (valid, colour, depth) and the
    # stateful tracker's step takes colour and depth.
    assert list(inspect.signature(ICPTracker.track).parameters) == ["self", "color", "depth"]
    assert list(inspect.signature(track_icp).parameters) == ["frames", "num_frames", "camera", "params", "progress",
                                                                "prefetch", "on_frame"]  # on_frame: poses go out only


def test_invalid_frames_get_nan_poses(sequence):
    gt, frames = sequence
    valid = [True] * N
    valid[6] = valid[7] = False
    res = run(frames, valid=valid)
    assert np.all(np.isnan(res.poses[[6, 7]]))
    assert not res.lost.any(), res.notes
    ok = np.array(valid)
    err = relative_errors(res.poses[ok], gt[ok])
    assert err[:, 0].max() < 0.005 and err[:, 1].max() < 0.5


def test_blank_frame_is_flagged_lost_and_tracking_recovers(sequence):
    gt, frames = sequence
    frames = list(frames)
    frames[9] = (frames[9][0], np.zeros_like(frames[9][1]))
    res = run(frames)
    assert res.lost[9] and np.all(np.isfinite(res.poses[9]))
    assert any("frame 9 lost" in n for n in res.notes)
    assert not np.delete(res.lost, 9).any(), res.notes
    err = relative_errors(np.delete(res.poses, 9, 0), np.delete(gt, 9, 0))
    assert err[:, 0].max() < 0.005 and err[:, 1].max() < 0.5


def test_big_jump_is_flagged_lost_not_silently_wrong(scene, sequence):
    gt, frames = sequence
    frames = list(frames)
    far = look_at([1.2, -0.6, 0.6], [-1.5, 0.5, -0.5])  # another corner, looking the other way
    frames[10] = render_rgbd(scene, far)
    res = run(frames)
    assert res.lost[10], res.notes
    # Every frame not flagged lost is right, in the world frame of the first camera.
    gt_jump = gt.copy()
    gt_jump[10] = far
    err = relative_errors(res.poses, gt_jump)
    good = ~res.lost
    assert err[good, 0].max() < 0.005 and err[good, 1].max() < 0.5, (err[good], res.notes)
    assert good[12:].all(), res.notes  # tracking resumes


def wall_sequence(scene, n=6):
    """Camera 0.5 m in front of the x = 2 wall, sliding along it: only the wall is in view."""
    return [look_at([1.5, -0.2 + 0.01 * k, 0.1], [2.0, -0.2 + 0.01 * k, 0.1]) for k in range(n)]


def test_flat_wall_is_flagged_degenerate(scene):
    poses = wall_sequence(scene)
    frames = [render_rgbd(scene, T) for T in poses]
    res = run(frames)
    assert res.lost[1:].all(), res.notes
    assert all("degenerate" in n for n in res.notes[:-1])


def test_photometric_term_tracks_along_a_textured_wall(scene):
    poses = np.stack(wall_sequence(scene))
    frames = [render_rgbd(scene, T) for T in poses]
    res = run(frames, ICPParams(photometric_weight=3e-3))
    assert not res.lost.any(), res.notes
    err = relative_errors(res.poses, poses)
    assert err[:, 0].max() < 0.005 and err[:, 1].max() < 0.5, err


@pytest.mark.parametrize("photometric", [False, True])
def test_normal_equations_are_the_gradient(sequence, photometric):
    """g of the kernels equals the finite-difference gradient of 1/2 sum w r^2 under the left
    update T <- exp(xi) T (Huber off, so the weights do not depend on xi)."""
    _, frames = sequence
    tr = ICPTracker(CAM, ICPParams(photometric_weight=1.0))
    src, ref = tr.prepare(*frames[3]), tr.prepare(*frames[0]).with_finest_normals()
    s, r = src.levels[0], ref.levels[0]
    rows = np.empty((s.V.shape[0], K.NSUM))
    T0 = np.linalg.inv(trajectory()[0]) @ trajectory()[3]
    T0 = se3_exp(np.array([0.003, -0.002, 0.001, 0.002, 0.001, -0.003])) @ T0

    def normal_equations(T):
        if photometric:
            P.photometric_normal_equations(
                s.V, s.I, r.V, r.I, r.Gx, r.Gy, r.fx, r.fy, r.cx, r.cy, T, 0.05, 1e9, 0.0, 1, rows
            )
        else:
            K.icp_normal_equations(
                s.V, src.levels[1].N, 1, r.V, r.N, r.fx, r.fy, r.cx, r.cy, T, 0.05, 0.8, 1e9, 2.0, 1, rows
            )
        return K.unpack_normal_equations(rows)

    H, g, stats = normal_equations(T0)
    assert stats[1] > 1000
    eps = 1e-6
    fd = np.empty(6)
    for k in range(6):
        e = np.zeros(6)
        e[k] = eps
        ep = normal_equations(se3_exp(e) @ T0)[2][0]
        em = normal_equations(se3_exp(-e) @ T0)[2][0]
        fd[k] = (ep - em) / (4 * eps)  # d(1/2 sum w r^2)
    cos = fd @ g / np.linalg.norm(fd) / np.linalg.norm(g)
    assert cos > 0.99, (fd, g)
    # The photometric Jacobian uses central-difference image gradients, which underestimate the
    # derivative of the bilinear image by ~10% at the texture's 10-20 pixel periods here.
    rtol = 0.25 if photometric else 0.02
    np.testing.assert_allclose(fd, g, rtol=rtol, atol=0.02 * np.abs(g).max())
    assert np.all(np.linalg.eigvalsh(H) > 0)


def test_vertex_and_normal_maps_of_a_wall(scene):
    tr = ICPTracker(CAM, ICPParams(finest_downsample=1))  # 320x240 input, a 160x120 finest level
    pose = wall_sequence(scene)[0]
    frame = tr.prepare(None, render_depth(scene, CAM, pose))
    assert frame.levels[0].N is None and frame.levels[0].V is None  # made on demand (refine_keyframes)
    lvl = frame.with_finest_normals().levels[0]  # 160x120
    z = lvl.V[..., 2]
    assert (z > 0).all()
    np.testing.assert_allclose(z, 0.5, atol=1e-4)  # the wall is 0.5 m away, facing the camera
    inner = lvl.N[1:-1, 1:-1].reshape(-1, 3)
    np.testing.assert_allclose(inner, np.tile([0, 0, -1], (len(inner), 1)), atol=1e-3)
    # pixel centres at integer coordinates: the centre of the half-size image is still the axis
    v, u = np.mgrid[0 : z.shape[0], 0 : z.shape[1]]
    np.testing.assert_allclose(lvl.V[..., 0], (u - lvl.cx) / lvl.fx * z, atol=1e-6)
    assert lvl.cx == pytest.approx((CAM.cx + 0.5) / 2 - 0.5)


def test_params_are_checked():
    with pytest.raises(ValueError, match="iterations"):
        ICPParams(iterations=(5, 5))
    with pytest.raises(ValueError, match="source_stride"):
        ICPParams(source_stride=(1, 0, 1))
    with pytest.raises(ValueError, match="no valid frame"):
        run([(np.zeros((240, 320, 3), np.uint8), np.zeros((240, 320), np.float32))] * 2)
    with pytest.raises(ValueError, match="camera is"):
        track_icp([(True, None, np.zeros((10, 10), np.float32))], 1, CAM)


def test_manhattan_frame_of_the_box_room(scene, sequence):
    from tasks.tracking.icp_structure import axis_clusters, manhattan_frame

    gt, frames = sequence
    tr = ICPTracker(CAM)
    N0 = tr.prepare(*frames[0]).levels[-1].N.reshape(-1, 3)
    M = manhattan_frame(N0 @ gt[0][:3, :3].T)  # normals in the world: the room is axis-aligned
    assert M is not None
    np.testing.assert_allclose(np.abs(M.T @ M), np.eye(3), atol=1e-9)
    assert np.sort(np.abs(M).max(axis=0)).min() > np.cos(np.radians(2))  # each axis near a world axis
    clusters = axis_clusters(tr.prepare(*frames[5]).levels[-1].N, gt[5][:3, :3], M)
    assert len(clusters) >= 2
    for c in clusters:  # the cluster directions, rotated by the true pose, lie on their axes
        assert gt[5][:3, :3] @ c.direction_cam @ c.axis_world > np.cos(np.radians(2))
    res = run(frames, ICPParams(manhattan_weight=0.01))
    err = relative_errors(res.poses, gt)
    assert not res.lost.any() and err[:, 0].max() < 0.005 and err[:, 1].max() < 0.5


def fast_orbit(n, step_deg=6.6, radius=0.87):
    """~10 cm and 6.6 deg per frame around the sphere, looking at its centre: the sphere slides onto
    itself, only the walls behind it pin the rotation about its centre."""
    c = np.array([0.5, 0.3, 0.2])
    return np.stack([look_at(c + radius * np.array([np.cos(a), 0.15, np.sin(a)]), c)
                     for a in np.radians(step_deg) * np.arange(n)])


def test_fast_orbit_around_the_sphere_is_not_silently_wrong(scene):
    gt = fast_orbit(10)
    frames = [render_blocks(scene, T) for T in gt]  # ORB needs the blocky texture
    # Without the free-space and deviation checks the tracker slid along the sphere from frame 1
    # on (the first step starts from a zero velocity) and no check flagged it.
    off = run(frames, ICPParams(max_free_space_share=1.0, max_deviation_m=1e9, max_deviation_deg=1e9))
    err_off = relative_errors(off.poses, gt)
    assert not off.lost.any() and err_off[:, 0].max() > 0.05, (err_off, off.notes)
    res = run(frames)
    assert res.lost.any() or res.relocalised.any(), res.notes
    assert any("free space" in n for n in res.notes), res.notes
    err = relative_errors(res.poses, gt)
    good = ~res.lost
    assert err[good, 0].max() < 0.01 and err[good, 1].max() < 1.0, (err, res.notes)


def test_refine_keyframes_no_worse_than_coarse(scene):
    # refine_keyframes: ordinary frames are registered down to 160x120 only (the coarse mode's
    # cost), frames that become keyframes are refined at 320x240, so the keyframe chain (where drift
    # accumulates) has the finest level's accuracy. Frequent keyframes and noisy depth make drift.
    from tasks.metrics.trajectory import absolute_trajectory_error

    gt = trajectory(40)
    rng = np.random.default_rng(0)
    frames = []
    for T in gt:
        c, d = render_rgbd(scene, T)
        noisy = d + rng.normal(0.0, 1.0, d.shape).astype(np.float32) * 0.003 * d * d  # ~3 mm at 1 m
        frames.append((c, np.where(d > 0, noisy, 0).astype(np.float32)))
    common = dict(keyframe_translation_m=0.03, keyframe_rotation_deg=2.0)
    coarse = ICPParams(pyramid_levels=3, finest_downsample=1, refine_keyframes=False, iterations=(10, 10, 6),
                       max_dist_m=(0.10, 0.05, 0.025), source_stride=(1, 1, 1), **common)
    refined = ICPParams(pyramid_levels=4, finest_downsample=0, refine_keyframes=True, iterations=(10, 10, 6, 4),
                        max_dist_m=(0.10, 0.05, 0.025, 0.025), source_stride=(1, 1, 1, 1), **common)
    res_c, res_r = run(frames, coarse), run(frames, refined)
    assert not res_c.lost.any() and not res_r.lost.any(), (res_c.notes, res_r.notes)
    assert len(res_r.keyframes) >= 5, res_r.notes
    counts = [int(m.group(1)) for n in res_r.notes for m in [re.search(r"(\d+) keyframes refined", n)] if m]
    assert counts and counts[0] >= 4, res_r.notes
    ate_c = absolute_trajectory_error(res_c.poses, gt).rmse
    ate_r = absolute_trajectory_error(res_r.poses, gt).rmse
    print(f"ATE coarse {ate_c * 1e3:.3f} mm, refined {ate_r * 1e3:.3f} mm; {res_r.notes[-2:]}")
    assert ate_r <= ate_c, (ate_r, ate_c)
    # the lazy finest level: an ordinary frame's 320x240 vertex map is never made
    tr = ICPTracker(CAM, refined)
    assert tr.prepare(*frames[0]).levels[0].V is None
    with pytest.raises(ValueError):
        ICPParams(pyramid_levels=1, iterations=(4,), max_dist_m=(0.02,), source_stride=(1,), refine_keyframes=True)


def test_pyramid_ignores_non_finite_depth(sequence):
    """NaN and inf depth read as invalid in the first (non-fastmath) halving: the same pyramid as
    for the depth with them set to 0 beforehand."""
    _, frames = sequence
    depth = frames[0][1].copy()
    depth[::7, ::5] = np.nan
    depth[3::11, ::3] = np.inf
    clean = np.where(np.isfinite(depth), depth, 0).astype(np.float32)
    tr = ICPTracker(CAM)
    a, b = tr.prepare(None, depth).with_finest_normals(), tr.prepare(None, clean).with_finest_normals()
    assert a.valid_share == b.valid_share < 1.0
    for la, lb in zip(a.levels, b.levels):
        np.testing.assert_array_equal(la.V, lb.V)
        np.testing.assert_array_equal(la.N, lb.N)


def test_frames_with_a_measured_velocity_skip_the_coarsest_level(sequence, monkeypatch):
    """skip_coarsest_level: after two tracked frames the 40x30 level is not run (the deviation
    check bounds the result to 3 cm / 3 deg of the prediction anyway); same accuracy."""
    gt, frames = sequence
    widths = []
    gauss_newton = K.icp_gauss_newton

    def counted(*args):
        widths.append(args[0].shape[1])
        return gauss_newton(*args)

    monkeypatch.setattr(K, "icp_gauss_newton", counted)
    for skip in (True, False):
        widths.clear()
        res = run(frames, ICPParams(skip_coarsest_level=skip))
        assert not res.lost.any(), res.notes
        err = relative_errors(res.poses, gt)
        assert err[:, 0].max() < 0.003 and err[:, 1].max() < 0.3, err
        coarsest = widths.count(CAM.width // 8)  # 320x240 input: levels 320, 160, 80 and 40 pixels wide
        if skip:
            assert 1 <= coarsest <= 3, widths  # frames 1 and 2 (no measured velocity yet)
        else:
            assert coarsest == len(frames) - 1, widths
    assert ICPTracker(CAM, ICPParams(pyramid_levels=2, iterations=(4, 4), max_dist_m=(0.05, 0.025),
                                     source_stride=(1, 1)))._start_tight is None  # one level left


def test_on_frame_gets_each_tracked_frame_with_the_pose_returned_for_it(sequence):
    gt, frames = sequence
    valid = [True] * N
    valid[4] = False
    seen = {}
    res = run(frames, valid=valid, on_frame=lambda i, pose, color, depth: seen.setdefault(i, (pose.copy(), depth)))
    assert sorted(seen) == [i for i in range(N) if valid[i]]
    for i, (pose, depth) in seen.items():
        np.testing.assert_array_equal(pose, res.poses[i])
        assert depth is frames[i][1]  # the frame as read, for the fusion beside the tracker


def test_depth_in_the_wrong_unit_is_named_with_its_range_and_the_option_to_fix(sequence):
    """Millimetre depth read as metres (dataset.depth_scale=1.0 on a millimetre dataset): no frame
    can start tracking, and the error says where the depths lie and which option sets the unit."""
    _, frames = sequence
    in_mm = [(c, d * 1000.0) for c, d in frames[:3]]
    with pytest.raises(ValueError, match=r"depths it read lie in \[\d.*\] m.*dataset\.depth_scale"):
        run(in_mm)
