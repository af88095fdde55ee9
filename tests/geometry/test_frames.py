"""The frames (ingest) step: validation and registration onto the depth camera (tasks/geometry/frames.py)."""

import numpy as np
import pytest

from tasks.geometry.camera import PinholeCamera
from tasks.geometry.frames import check_frame
from tasks.geometry.sequence import Frame, RGBDSequence

DEPTH_CAM = PinholeCamera(8, 6, 6.0, 6.0, 3.5, 2.5)


def _seq(color_cam=DEPTH_CAM, depth_to_color=None):
    return RGBDSequence("toy", "scene", color_cam, DEPTH_CAM, np.zeros(1), lambda i: None, depth_to_color=depth_to_color)


def _frame(color, depth=None, pose=None, labels=None):
    depth = np.ones((6, 8), np.float32) if depth is None else depth
    return Frame(0, 0.0, color, depth, pose, labels, None, source="color/0.jpg")


def test_same_camera_frames_pass_unchanged():
    color = np.random.default_rng(0).integers(0, 255, (6, 8, 3), dtype=np.uint8)
    c = check_frame(_seq(), _frame(color))
    assert c.problem is None and c.color is color


def test_colour_at_twice_the_resolution_is_resampled_onto_depth_pixels():
    big = DEPTH_CAM.scaled(16, 12)
    labels = np.repeat(np.repeat(np.arange(8, dtype=np.uint16)[None, :], 12, 0), 2, 1)  # column id // 2
    color = np.zeros((12, 16, 3), np.uint8)
    color[:, :, 0] = np.arange(16)[None, :] * 10
    c = check_frame(_seq(big), _frame(color, labels=labels))
    assert c.color.shape == (6, 8, 3) and c.labels.shape == (6, 8)
    np.testing.assert_array_equal(c.labels[0], np.arange(8))
    # depth pixel u covers colour pixels 2u, 2u+1: bilinear sampling lands between them
    np.testing.assert_allclose(c.color[0, 1:-1, 0], (np.arange(1, 7) * 2 + 0.5) * 10, atol=1)


def test_nan_and_negative_depth_become_invalid():
    depth = np.ones((6, 8), np.float32)
    depth[0, 0], depth[0, 1], depth[0, 2] = np.nan, -np.inf, -1
    c = check_frame(_seq(), _frame(np.zeros((6, 8, 3), np.uint8), depth))
    assert (c.depth[0, :3] == 0).all() and (c.depth[1:] == 1).all()


def test_all_zero_depth_is_reported_as_unusable_not_raised():
    c = check_frame(_seq(), _frame(np.zeros((6, 8, 3), np.uint8), np.zeros((6, 8), np.float32)))
    assert c.problem == "depth has no valid pixel (all zero)"


def test_wrong_image_size_names_the_frame_and_file():
    with pytest.raises(ValueError, match=r"toy/scene frame 0 \(color/0.jpg\).*depth.*4x4 but the camera is 8x6"):
        check_frame(_seq(), _frame(np.zeros((6, 8, 3), np.uint8), np.ones((4, 4), np.float32)))


@pytest.mark.parametrize("pose, why", [(np.full((4, 4), -np.inf), "not finite"), (np.diag([2.0, 1, 1, 1]), "not rigid")])
def test_invalid_ground_truth_poses_become_nan_with_a_reason(pose, why):
    c = check_frame(_seq(), _frame(np.zeros((6, 8, 3), np.uint8), pose=pose))
    assert np.isnan(c.gt_pose).all() and why in c.gt_pose_problem
