"""Keyframe selection (tasks/tracking/keyframes.py)."""

import numpy as np
import pytest

from tasks.tracking.keyframes import select_keyframes


def _walk(n, step_m):
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 0, 3] = np.arange(n) * step_m
    return poses


def test_every_n_takes_every_nth_tracked_frame():
    poses = _walk(25, 0.01)
    poses[3] = np.nan  # untracked frames are never keyframes
    assert select_keyframes(poses, "every_n", every_n=10).tolist() == [0, 11, 21]


def test_motion_mode_adds_a_keyframe_after_the_translation_threshold():
    keys = select_keyframes(_walk(31, 0.051), "motion", min_translation_m=0.3, min_rotation_deg=90)
    assert keys.tolist() == [0, 6, 12, 18, 24, 30]


def test_motion_mode_adds_a_keyframe_after_the_rotation_threshold():
    n = 10
    poses = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        a = np.radians(4.0 * i)
        poses[i, :2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    assert select_keyframes(poses, "motion", min_translation_m=1, min_rotation_deg=15).tolist() == [0, 4, 8]


def test_unknown_mode_is_an_error():
    with pytest.raises(ValueError, match="keyframes.mode"):
        select_keyframes(_walk(3, 0.1), "random")
