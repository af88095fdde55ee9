"""Pose estimation (tasks/tracking/poses.py): the RGB-D tracker and trajectory import."""

import numpy as np
import pytest

from tasks.synthetic import SyntheticConfig, open_synthetic_sequence
from tasks.metrics.trajectory import absolute_trajectory_error
from tasks.tracking.poses import OdometryParams, poses_from_trajectory, track_rgbd_odometry

CFG = SyntheticConfig(seed=3, num_frames=12, width=160, height=120)


def _track(seq):
    frames = ((True, f.color, f.depth) for f in seq)
    return track_rgbd_odometry(frames, len(seq), seq.depth_camera, OdometryParams(scale=1.0))


@pytest.fixture(scope="module")
def seq():
    return open_synthetic_sequence(CFG)


def test_the_tracker_follows_a_synthetic_hand_held_path(seq):
    res = _track(seq)
    gt = np.stack([f.pose for f in seq])
    ate = absolute_trajectory_error(res.poses, gt)
    assert not res.lost.any()
    assert ate.rmse < 0.02, ate.rmse
    np.testing.assert_allclose(res.poses[0], np.eye(4))  # the first frame defines the world


def test_the_tracker_sees_the_same_frames_and_tracks_as_well_with_ground_truth_removed(seq):
    """The tracker reads only colour and depth: removing the ground truth leaves those bit for
    bit, and the tracker follows the path as well. Its poses are not compared bit for bit: Open3D's
    odometry differs between two runs on the same frames by up to 9 mm here, even on one OpenMP
    thread (measured: 6 runs, 0 to 8.9 mm apart), so equality would flake on any machine."""
    bare = seq.without_ground_truth()
    gt = np.stack([f.pose for f in seq])
    for i in range(len(seq)):
        a, b = seq[i], bare[i]
        assert b.pose is None and b.labels is None
        np.testing.assert_array_equal(a.color, b.color)
        np.testing.assert_array_equal(a.depth, b.depth)
    for res in (_track(bare), _track(seq)):
        assert not res.lost.any()
        assert absolute_trajectory_error(res.poses, gt).rmse < 0.02


def test_invalid_frames_get_no_pose_and_a_blank_frame_is_flagged_lost(seq):
    frames = [(True, f.color, f.depth) for f in seq]
    frames[4] = (False, frames[4][1], frames[4][2])
    frames[7] = (True, np.zeros_like(frames[7][1]), np.zeros_like(frames[7][2]))  # nothing to register
    res = track_rgbd_odometry(iter(frames), len(frames), seq.depth_camera, OdometryParams(scale=1.0))
    assert np.isnan(res.poses[4]).all()
    assert res.lost[7] and not res.lost[[1, 2, 3, 5, 6, 8, 9, 10, 11]].any()  # recovers after it


def test_an_imported_trajectory_is_associated_by_timestamp():
    stamps = np.arange(5) / 30.0
    poses = np.tile(np.eye(4), (3, 1, 1))
    poses[:, 0, 3] = [0, 1, 2]
    out, missing = poses_from_trajectory(stamps, np.array([0.0, 2 / 30 + 0.005, 4 / 30]), poses)
    assert missing == 2
    assert out[2, 0, 3] == 1 and out[4, 0, 3] == 2 and np.isnan(out[1]).all()


def test_an_index_aligned_trajectory_must_match_the_frame_count():
    with pytest.raises(ValueError, match="3 poses but the sequence has 5 frames"):
        poses_from_trajectory(np.arange(5.0), None, np.tile(np.eye(4), (3, 1, 1)), source="pose/")


def test_prefetch_keeps_order_raises_and_stops_early():
    import threading

    import pytest

    from tasks.geometry.frames import prefetch

    stats: dict = {}
    assert list(prefetch(iter(range(50)), 3, stats)) == list(range(50))
    assert stats["read_s"] >= 0 and stats["wait_s"] >= 0
    assert list(prefetch(range(5), 0)) == list(range(5))  # size 0: in the caller's thread

    def failing():
        yield 1
        raise KeyError("frame 2 is missing")

    it = prefetch(failing(), 2)
    assert next(it) == 1
    with pytest.raises(KeyError, match="frame 2"):
        next(it)

    produced = []

    def endless():
        i = 0
        while True:
            produced.append(i)
            yield i
            i += 1

    before = threading.active_count()
    it = prefetch(endless(), 4)
    assert [next(it) for _ in range(3)] == [0, 1, 2]
    it.close()  # the reader stops: at most size + 2 items were read
    assert threading.active_count() == before
    assert len(produced) <= 3 + 4 + 2
