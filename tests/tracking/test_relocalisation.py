"""Relocalisation of lost frames (tasks.tracking.relocalisation, used by tasks.tracking.icp_tracker).

Exact 320x240 renders of the box room of tests/scenes.py, painted with 7 cm blocks of random grey
so that ORB finds corners (the smooth texture of test_icp_tracker has none).
"""

import numpy as np
import pytest

from tasks.tracking import relocalisation as R
from tasks.tracking.icp_params import ICPParams
from tasks.tracking.icp_tracker import ICPTracker, track_icp
from tasks.metrics.trajectory import absolute_trajectory_error
from tests.scenes import CAM, box_room_scene, look_at, relative_errors, render_blocks


@pytest.fixture(scope="module")
def scene():
    return box_room_scene()


def path(n=45):
    """~2 cm per frame across the room, looking at the sphere."""
    a = np.arange(n) / n
    return np.stack([look_at([-1.0 + 0.8 * t, 0.1 * np.sin(3 * t), -0.5 + 0.3 * t],
                             [0.5 + 0.5 * np.sin(2 * t), 0.3, 0.2 + 0.4 * t]) for t in a])


def run(frames, **relocalisation):
    params = ICPParams(relocalisation=relocalisation) if relocalisation else ICPParams()
    return track_icp(((True, c, d) for c, d in frames), len(frames), CAM, params)


def test_pnp_recovers_the_pose_between_two_views(scene):
    gt = path()
    (c0, d0), (c1, _) = render_blocks(scene, gt[0]), render_blocks(scene, gt[12])
    kf = R.keyframe_features(c0, d0, CAM)
    assert len(kf.points) > 100
    # 3D points are in the keyframe's camera and project back onto their keypoints
    uv = kf.points[:, :2] / kf.points[:, 2:] * [CAM.fx, CAM.fy] + [CAM.cx, CAM.cy]
    np.testing.assert_allclose(uv, kf.uv, atol=0.51)
    query = R.frame_features(c1)
    (k, matches), *_ = R.rank_keyframes(query, [kf], R.RelocalisationParams())
    T, inliers, why = R.absolute_pose(query, kf, matches, CAM, R.RelocalisationParams())
    assert why == "" and inliers >= 20
    T_true = np.linalg.inv(gt[12]) @ gt[0]  # keyframe camera -> query camera
    assert np.linalg.norm(T[:3, 3] - T_true[:3, 3]) < 0.02


def test_dropped_frames_are_relocalised_not_guessed(scene):
    gt = path()
    keep = np.r_[0:15, 30:45]  # 15 frames (30 cm) dropped: frame 15 is where frame 30 was
    frames = [render_blocks(scene, T) for T in gt[keep]]
    without = run(frames, enabled=False)
    assert without.lost[15], without.notes  # ICP from the constant-velocity guess cannot bridge it
    res = run(frames)  # relocalisation is on by default
    assert res.relocalised[15] and not res.lost.any(), res.notes
    assert any("frame 15 relocalised" in n for n in res.notes)
    err = relative_errors(res.poses, gt[keep])
    assert err[:, 0].max() < 0.005 and err[:, 1].max() < 0.5, err.max(0)
    assert absolute_trajectory_error(res.poses, gt[keep]).rmse < 0.002
    assert 15 in res.keyframes  # tracking re-anchors on the relocalised frame


def test_a_view_no_keyframe_saw_stays_lost(scene):
    gt = path(24)
    frames = [render_blocks(scene, T) for T in gt]
    far = look_at([1.2, -0.6, 0.6], [-1.5, 0.5, -0.5])  # another corner, looking the other way
    frames[10] = render_blocks(scene, far)
    res = run(frames)
    assert res.lost[10] and not res.relocalised[10], res.notes
    gt_jump = gt.copy()
    gt_jump[10] = far
    err = relative_errors(res.poses, gt_jump)
    good = ~res.lost
    assert err[good, 0].max() < 0.005 and err[good, 1].max() < 0.5, (err[good], res.notes)


def test_old_keyframes_keep_compact_pyramids_and_still_relocalise(scene):
    gt = path()
    keep = np.r_[0:15, 2:10]  # back to the start: frame 15 is where frame 2 was, near the first keyframe
    frames = [render_blocks(scene, T) for T in gt[keep]]
    params = ICPParams(relocalisation={"full_keyframes": 0})
    tracker = ICPTracker(CAM, params)
    out = [tracker.track(c, d) for c, d in frames]
    assert out[15][3].startswith("relocalised") and "coarse levels" in out[15][3], out[15][3]
    assert not any(lost for _, lost, _, _ in out)
    for k, kf in enumerate(tracker.keyframes):
        if k != tracker.anchor:  # only the current keyframe keeps its finest level
            assert kf.pyramid is None or kf.pyramid.levels[0] is None
    poses = np.stack([pose for pose, *_ in out])
    err = relative_errors(poses, gt[keep])
    assert err[:, 0].max() < 0.005 and err[:, 1].max() < 0.5, err.max(0)


def test_keyframe_cap(scene):
    gt = path()
    frames = [render_blocks(scene, T) for T in gt]
    tracker = ICPTracker(CAM, ICPParams(relocalisation={"max_keyframes": 2}))
    for c, d in frames:
        tracker.track(c, d)
    assert len(tracker.keyframes) > 2
    assert sum(kf.target for kf in tracker.keyframes) == 2
    assert tracker.keyframes[tracker.anchor].target  # the current one stays


def test_keyframe_features_are_made_only_when_a_relocalisation_needs_them(scene):
    gt = path()
    keep = np.r_[0:15, 30:45]
    frames = [render_blocks(scene, T) for T in gt[keep]]
    tracker = ICPTracker(CAM, ICPParams())
    for c, d in frames[:15]:
        tracker.track(c, d)
    assert len(tracker.keyframes) >= 2
    assert all(kf.features is None and kf.image is not None for kf in tracker.keyframes)  # no ORB yet
    pose, lost, _, why = tracker.track(*frames[15])  # 30 cm jump: relocalised
    assert why.startswith("relocalised") and not lost
    made = [kf for kf in tracker.keyframes[:-1] if kf.features is not None]
    assert made and all(kf.image is None for kf in made)  # made once, the image let go
    # the same relocalisation as with features made at each keyframe (0.5 mm depth rounding aside)
    eager = ICPTracker(CAM, ICPParams(relocalisation={"lazy_features": False}))
    for c, d in frames[:15]:
        eager.track(c, d)
    assert all(kf.features is not None for kf in eager.keyframes)
    pose_eager, lost_eager, _, why_eager = eager.track(*frames[15])
    assert why_eager.startswith("relocalised") and not lost_eager
    assert np.linalg.norm(pose[:3, 3] - pose_eager[:3, 3]) < 1e-3
