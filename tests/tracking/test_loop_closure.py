"""Loop closure over keyframes (tasks.tracking.loop_closure): ICP-verified loops and Open3D's pose graph.

The keyframes are exact 320x240 renders of the box room of tests/scenes.py along a circle walked
1.25 times, so the last keyframes see what the first ones saw. Drift is injected into the
odometry (the tracked keyframe poses): each relative motion is perturbed by ~1 cm and ~0.5 deg.
"""

import numpy as np
import pytest

from tasks.tracking.icp_params import ICPParams
from tasks.tracking.icp_registration import se3_exp
from tasks.tracking.icp_tracker import ICPTracker, track_icp
from tasks.tracking.loop_closure import (
    LoopClosureParams, close_loops, correct_poses, information_matrix, optimise_pose_graph, verify_loop,
)  # fmt: skip
from tasks.metrics.trajectory import absolute_trajectory_error
from tests.scenes import box_room_scene, look_at
from tests.scenes import CAM, render_rgbd

ON = LoopClosureParams(enabled=True)


def circle(n, turns=1.25):
    """Camera on a 25 cm circle in the room, looking outwards and slightly down."""
    out = []
    for k in range(n):
        a = 2 * np.pi * turns * k / n
        eye = np.array([-0.8 + 0.25 * np.cos(a), 0.0, 0.25 * np.sin(a)])
        out.append(look_at(eye, eye + np.array([np.cos(a), 0.15, np.sin(a)])))
    return np.stack(out)


def drifted(gt, seed=0, trans_m=0.01, rot_deg=0.5):
    rng = np.random.default_rng(seed)
    out = [gt[0]]
    for k in range(1, len(gt)):
        noise = se3_exp(np.r_[rng.normal(0, trans_m, 3), np.radians(rng.normal(0, rot_deg, 3))])
        out.append(out[-1] @ np.linalg.inv(gt[k - 1]) @ gt[k] @ noise)
    return np.stack(out)


@pytest.fixture(scope="module")
def keyframes():
    gt = circle(20)
    tracker = ICPTracker(CAM)
    pyramids = [tracker.prepare(*render_rgbd(box_room_scene(), T)).with_finest_normals() for T in gt]
    return gt, pyramids, tracker


def test_loop_closure_lowers_the_drift(keyframes):
    gt, pyramids, tracker = keyframes
    odometry = drifted(gt)
    res = close_loops(odometry, pyramids, [-1] + list(range(len(gt) - 1)), tracker.register, ON)
    assert len(res.kept) >= 3, (res.verified, res.rejected)
    assert all(j - i >= ON.min_keyframe_gap for i, j in res.kept)
    before = absolute_trajectory_error(odometry, gt).rmse
    after = absolute_trajectory_error(res.keyframe_poses, gt).rmse
    assert after < 0.6 * before, (before, after)
    np.testing.assert_allclose(res.keyframe_poses[0], odometry[0], atol=1e-9)  # the world frame stays


def test_a_wrong_loop_candidate_fails_icp_verification(keyframes):
    gt, pyramids, tracker = keyframes
    # Keyframe 8 looks the other way from keyframe 0; a drifted pose that put them together would
    # make them a candidate: ICP from that guess must not confirm it.
    T, why = verify_loop(pyramids[8], pyramids[0], np.eye(4), tracker.register, ON)
    assert T is None and why
    # The true relative pose of a real loop is confirmed, to the millimetre.
    T_true = np.linalg.inv(gt[0]) @ gt[16]
    T_guess = T_true @ se3_exp(np.array([0.02, -0.01, 0.01, 0.01, 0.0, -0.01]))
    T, why = verify_loop(pyramids[16], pyramids[0], T_guess, tracker.register, ON)
    assert why == "" and np.linalg.norm(T[:3, 3] - T_true[:3, 3]) < 0.002


def test_pose_graph_prunes_a_false_loop_edge(keyframes):
    gt, pyramids, _ = keyframes
    odometry = drifted(gt)
    edges = []
    for k in range(1, len(gt)):
        T = np.linalg.inv(odometry[k - 1]) @ odometry[k]
        edges.append((k, k - 1, T, information_matrix(pyramids[k].levels[1], pyramids[k - 1].levels[1], T, 0.03), False))
    # A "loop" that claims keyframe 10 (facing the other way) is where keyframe 0 is.
    info = information_matrix(pyramids[10].levels[1], pyramids[10].levels[1], np.eye(4), 0.03)
    edges.append((10, 0, np.eye(4), info, True))
    poses, kept = optimise_pose_graph(odometry, edges, ON)
    assert kept == []
    np.testing.assert_allclose(poses[:, :3, 3], odometry[:, :3, 3], atol=1e-4)


def test_frames_move_with_their_keyframe():
    rng = np.random.default_rng(1)
    old = np.stack([se3_exp(rng.normal(0, 0.3, 6)) for _ in range(3)])
    new = np.stack([se3_exp(rng.normal(0, 0.3, 6)) for _ in range(3)])
    frames = np.stack([old[1] @ se3_exp(rng.normal(0, 0.05, 6)), np.full((4, 4), np.nan), old[2]])
    out = correct_poses(frames, np.array([1, -1, 2]), old, new)
    # The pose relative to the keyframe is kept; a frame without keyframe keeps its pose.
    np.testing.assert_allclose(np.linalg.inv(new[1]) @ out[0], np.linalg.inv(old[1]) @ frames[0], atol=1e-12)
    assert np.isnan(out[1]).all()
    np.testing.assert_allclose(out[2], new[2], atol=1e-12)


def orbit(n, turns=1.1):
    """Around the sphere, looking at it, ~4 cm and 3.3 deg per frame for n = 120."""
    a = 2 * np.pi * turns * np.arange(n) / n
    return np.stack([look_at([0.5 + 0.9 * np.cos(t), 0.0, 0.2 + 0.8 * np.sin(t)], [0.5, 0.3, 0.2]) for t in a])


@pytest.mark.slow
def test_tracker_with_loop_closure_on_a_closed_path():
    gt = orbit(120)
    frames = [render_rgbd(box_room_scene(), T) for T in gt]

    def run(params):
        return track_icp(((True, c, d) for c, d in frames), len(frames), CAM, params)

    off = run(ICPParams())
    on = run(ICPParams(loop_closure={"enabled": True}))
    assert on.loops and all(b > a for a, b in on.loops), on.notes  # frame pairs, earlier first
    assert not on.lost.any(), on.notes
    ate_off = absolute_trajectory_error(off.poses, gt).rmse
    ate_on = absolute_trajectory_error(on.poses, gt).rmse
    assert ate_on < 0.6 * ate_off, (ate_off, ate_on)  # measured: 19.2 mm -> 6.8 mm
    assert ICPParams(loop_closure=True).loop_closure.enabled  # the short form of the switch
