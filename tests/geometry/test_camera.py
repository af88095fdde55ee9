"""The one camera model and pose convention (tasks/geometry/camera.py)."""

import numpy as np
import pytest

from tasks.geometry.camera import (
    PinholeCamera, backproject, check_pose, is_rigid, matrix_to_quaternion, project, quaternion_to_matrix, transform,
)  # fmt: skip

CAM = PinholeCamera(640, 480, 525.0, 525.0, 319.5, 239.5)


def test_pixel_centres_are_at_integer_coordinates():
    # The principal point of a centred 640x480 camera is pixel (319.5, 239.5): between the two
    # middle pixels, so the ray through pixel (319, 239) points half a pixel off the axis.
    depth = np.ones((480, 640), np.float32)
    p = backproject(depth, CAM)
    np.testing.assert_allclose(p[239, 319], [-0.5 / 525, -0.5 / 525, 1.0])
    uv, z = project(p[100:101, 200], CAM)
    np.testing.assert_allclose(uv, [[200, 100]], atol=1e-9)


def test_scaling_keeps_the_image_edges_fixed():
    half = CAM.scaled(320, 240)
    assert (half.fx, half.cx, half.cy) == (262.5, 159.5, 119.5)
    assert CAM.scaled(640, 480) == CAM


def test_check_image_names_the_mismatch():
    with pytest.raises(ValueError, match="frame 3.*320x240.*640x480"):
        CAM.check_image(np.zeros((240, 320)), "frame 3")


@pytest.mark.parametrize(
    "bad, why",
    [
        (np.full((4, 4), -np.inf), "NaN or inf"),
        (np.diag([1.0, 1.0, 2.0, 1.0]), "not rigid"),
        (np.diag([1.0, 1.0, -1.0, 1.0]), "not rigid"),  # a reflection
        (np.eye(3), "shape"),
    ],
)
def test_invalid_poses_are_rejected_with_the_reason(bad, why):
    assert not is_rigid(bad)
    with pytest.raises(ValueError, match=why):
        check_pose(bad, "pose/7.txt")


def test_quaternion_round_trip_is_hamilton_scalar_last():
    # 90 degrees about z: x -> y.
    R = quaternion_to_matrix(0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4))
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    rng = np.random.default_rng(0)
    for q in rng.normal(size=(20, 4)):
        q /= np.linalg.norm(q)
        R = quaternion_to_matrix(*q)
        np.testing.assert_allclose(quaternion_to_matrix(*matrix_to_quaternion(R)), R, atol=1e-12)


def test_transform_applies_rotation_then_translation():
    T = np.eye(4)
    T[:3, :3] = quaternion_to_matrix(0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4))
    T[:3, 3] = [1, 2, 3]
    np.testing.assert_allclose(transform(T, np.array([[1.0, 0, 0]])), [[1, 3, 3]], atol=1e-12)


def test_a_rotation_rounded_as_real_pose_files_are_is_read_as_the_nearest_rotation():
    from tasks.geometry.camera import POSE_ORTHONORMAL_TOL, nearest_rigid

    a = np.deg2rad(35.0)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R @ np.diag([0.9998, 0.9999, 0.9998]), (1.0, 2.0, 3.0)  # det 0.9995
    T[3] = (0.0, 0.0, 0.0, 1.0 + 1e-7)
    assert not is_rigid(T)  # the strict check real 7-Scenes files failed
    fixed, correction = nearest_rigid(T, "frame-000000.pose.txt")
    np.testing.assert_allclose(fixed[:3, :3], R, atol=1e-12)
    assert fixed[3].tolist() == [0, 0, 0, 1] and fixed[:3, 3].tolist() == [1.0, 2.0, 3.0]
    assert correction == pytest.approx(2e-4 * np.cos(a), rel=1e-3) and is_rigid(fixed)
    np.testing.assert_array_equal(check_pose(T, "x"), fixed)
    worse = T.copy()
    worse[:3, :3] = R * (1 - 2 * POSE_ORTHONORMAL_TOL)
    with pytest.raises(ValueError, match=r"frame-9\.pose\.txt: pose is not rigid .*off by 0\.059"):
        nearest_rigid(worse, "frame-9.pose.txt")
