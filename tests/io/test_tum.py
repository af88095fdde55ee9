"""TUM RGB-D and ICL-NUIM readers: associate.py pairing, depth factor 5000, default cameras, poses;
and the reader registry (``open_sequence`` / ``list_scenes`` / ``READERS``)."""

import numpy as np
import pytest

from tasks.geometry.camera import matrix_to_quaternion, project, transform
from tasks.io import READERS, list_scenes, open_sequence
from tasks.io.tum import associate, open_icl_nuim, open_tum, tum_intrinsics_for

K_SMALL = {"fx": 7.0, "fy": 7.0, "cx": 3.5, "cy": 2.5}


def _tum_line(t, T):
    q = matrix_to_quaternion(T[:3, :3])
    return f"{t:.4f} {T[0, 3]:.6f} {T[1, 3]:.6f} {T[2, 3]:.6f} {q[0]:.8f} {q[1]:.8f} {q[2]:.8f} {q[3]:.8f}"


def _tum_sequence(root, write, name="rgbd_dataset_freiburg1_xyz", w=8, h=6):
    d = root / name
    rgb_t = [1305031102.175304, 1305031102.211214, 1305031102.243211]
    depth_t = [1305031102.160407, 1305031102.226738, 1305031102.262886]
    for i, t in enumerate(rgb_t):
        write.png(d / "rgb" / f"{t:.6f}.png", write.solid((10 * i, 100, 200), w, h))
    for i, t in enumerate(depth_t):
        write.png(d / "depth" / f"{t:.6f}.png", write.ramp(5000 + 500 * i, w, h))
    head = "# color images\n# file: 'rgbd_dataset_freiburg1_xyz.bag'\n# timestamp filename\n"
    (d / "rgb.txt").write_text(head + "".join(f"{t:.6f} rgb/{t:.6f}.png\n" for t in rgb_t))
    (d / "depth.txt").write_text(head.replace("color", "depth") + "".join(f"{t:.6f} depth/{t:.6f}.png\n" for t in depth_t))
    gt = [(1305031102.1758, write.pose(1.0, 0, 0)), (1305031102.2112, write.pose(1.1, 0.1, 0, yaw_deg=10))]
    (d / "groundtruth.txt").write_text("# ground truth trajectory\n# timestamp tx ty tz qx qy qz qw\n"
                                       + "\n".join(_tum_line(t, T) for t, T in gt) + "\n")  # fmt: skip
    return d


def _reference_associate(first, second, max_difference):
    """TUM's associate.py, verbatim in logic (O(N*M) candidate list)."""
    first_keys, second_keys = list(first), list(second)
    matches = sorted((abs(a - b), a, b) for a in first_keys for b in second_keys if abs(a - b) < max_difference)
    out = []
    for _, a, b in matches:
        if a in first_keys and b in second_keys:
            first_keys.remove(a)
            second_keys.remove(b)
            out.append((a, b))
    return sorted(out)


def test_associate_matches_tum_associate_py_greedy_smallest_difference_first():
    rng = np.random.default_rng(0)
    a = np.round(np.sort(rng.uniform(0, 3, 90)), 4)
    b = np.round(np.sort(rng.uniform(0, 3, 80)), 4)
    got = [(a[i], b[j]) for i, j in associate(a, b, 0.02)]
    assert got == _reference_associate(a, b, 0.02) and len(got) > 20


def test_tum_pairs_colour_and_depth_by_timestamp_and_scales_depth_by_5000(tmp_path, write):
    _tum_sequence(tmp_path, write)
    seq = open_tum(tmp_path, "rgbd_dataset_freiburg1_xyz", intrinsics=K_SMALL)
    # rgb .2112 pairs with depth .2267 (0.0155 s); rgb .2432 with .2629 (0.0197 < 0.02); rgb .1753
    # with .1604 (0.0149). All three frames survive.
    assert len(seq) == 3
    np.testing.assert_allclose(seq.timestamps, [1305031102.175304, 1305031102.211214, 1305031102.243211])
    f = seq[1]
    np.testing.assert_array_equal(f.depth, (write.ramp(5500) / 5000.0).astype(np.float32))
    assert f.color[0, 0].tolist() == [10, 100, 200] and "1305031102.211214.png" in f.source


def test_tum_poses_are_the_ground_truth_closest_in_time_or_nan(tmp_path, write):
    _tum_sequence(tmp_path, write)
    seq = open_tum(tmp_path, "rgbd_dataset_freiburg1_xyz", intrinsics=K_SMALL)
    assert seq.has_poses
    np.testing.assert_allclose(seq[0].pose, write.pose(1.0, 0, 0), atol=1e-6)
    np.testing.assert_allclose(seq[1].pose, write.pose(1.1, 0.1, 0, yaw_deg=10), atol=1e-6)
    assert np.all(np.isnan(seq[2].pose))  # no ground truth within 0.02 s of .2432


def test_tum_default_intrinsics_follow_the_freiburg_camera_of_the_folder_name(tmp_path, write):
    assert tum_intrinsics_for("rgbd_dataset_freiburg1_xyz") == (517.3, 516.5, 318.6, 255.3)
    assert tum_intrinsics_for("rgbd_dataset_freiburg2_desk") == (520.9, 521.0, 325.1, 249.7)
    assert tum_intrinsics_for("fr3_office") == (535.4, 539.2, 320.1, 247.6)
    assert tum_intrinsics_for("my_kinect") == (525.0, 525.0, 319.5, 239.5)
    _tum_sequence(tmp_path, write, name="rgbd_dataset_freiburg3_long_office", w=640, h=480)
    seq = open_tum(tmp_path / "rgbd_dataset_freiburg3_long_office", max_frames=1)
    assert seq.color_camera == seq.depth_camera
    assert seq.depth_camera.to_dict() == dict(width=640, height=480, fx=535.4, fy=539.2, cx=320.1, cy=247.6)


def test_tum_default_intrinsics_that_do_not_fit_the_images_are_an_error(tmp_path, write):
    _tum_sequence(tmp_path, write)  # 8x6 images, freiburg1 camera (cx = 318.6)
    with pytest.raises(ValueError, match=r"principal point .* 8x6 image"):
        open_tum(tmp_path, "rgbd_dataset_freiburg1_xyz")


def test_tum_missing_depth_image_fails_on_its_frame(tmp_path, write):
    d = _tum_sequence(tmp_path, write)
    (d / "depth" / "1305031102.262886.png").unlink()
    seq = open_tum(d, intrinsics=K_SMALL)
    with pytest.raises(FileNotFoundError, match=r"frame 2.*1305031102\.262886\.png"):
        seq[2]


def _icl_sequence(root, write, poses):
    d = root / "living_room_traj0_frei_png"
    for i in range(3):
        write.png(d / "rgb" / f"{i}.png", write.solid((i, 2, 3)))
        write.png(d / "depth" / f"{i}.png", write.ramp(10000 + i))
    (d / "associations.txt").write_text("".join(f"{i} depth/{i}.png {i} rgb/{i}.png\n" for i in range(3)))
    (d / "livingRoom0.gt.freiburg").write_text("\n".join(_tum_line(i + 1, T) for i, T in enumerate(poses)) + "\n")
    return d


def test_icl_nuim_reads_depth_first_associations_and_frame_numbered_ground_truth(tmp_path, write):
    T1, T2 = write.pose(0, 0, -2.25), write.pose(0.1, 0.2, -2.2, yaw_deg=15)
    _icl_sequence(tmp_path, write, [T1, T2])
    seq = open_icl_nuim(tmp_path, "living_room_traj0_frei_png", intrinsics=K_SMALL, flip_y=False)
    np.testing.assert_allclose(seq.timestamps, [0, 1, 2])
    assert seq[2].color[0, 0].tolist() == [2, 2, 3]
    np.testing.assert_array_equal(seq[2].depth, (write.ramp(10002) / 5000.0).astype(np.float32))
    assert np.all(np.isnan(seq[0].pose))  # the ground truth starts at frame 1
    np.testing.assert_allclose(seq[2].pose, T2, atol=1e-6)


def test_icl_nuim_default_camera_is_481_480_319_5_239_5(tmp_path, write):
    _icl_sequence(tmp_path, write, [write.pose()])
    with pytest.raises(ValueError, match="principal point"):  # 8x6 test images, 640x480 camera
        open_icl_nuim(tmp_path / "living_room_traj0_frei_png")
    K = open_icl_nuim(tmp_path / "living_room_traj0_frei_png", intrinsics={"cx": 3.5, "cy": 2.5}).depth_camera
    assert (K.fx, K.fy) == (481.2, 480.0)


def test_icl_nuim_flip_y_turns_the_y_up_ground_truth_into_a_y_down_camera_pose(tmp_path, write):
    # ICL's renderer: camera y up, K with fy = -480. A world point seen by that camera at pixel
    # (u, v) must, after the reader's conversion, back-project through fy = +480 to the same
    # point with y mirrored (S X): the same image explains the mirrored world rigidly.
    T_icl = write.pose(0.3, -0.4, -2.0, yaw_deg=25)
    T_icl[:3, :3] = T_icl[:3, :3] @ np.array([[1, 0, 0], [0, np.cos(0.3), -np.sin(0.3)], [0, np.sin(0.3), np.cos(0.3)]])
    _icl_sequence(tmp_path, write, [T_icl, T_icl])
    seq = open_icl_nuim(tmp_path, "living_room_traj0_frei_png", intrinsics={"cx": 3.5, "cy": 2.5})
    T = seq[1].pose
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0)
    X = np.array([[0.5, 0.2, 1.0], [-0.3, 0.4, 0.5]])
    p_icl = transform(np.linalg.inv(T_icl), X)
    uv_icl = np.stack([481.2 * p_icl[:, 0] / p_icl[:, 2] + 3.5, -480.0 * p_icl[:, 1] / p_icl[:, 2] + 2.5], 1)
    uv_ours, _ = project(transform(np.linalg.inv(T), X * [1, -1, 1]), seq.depth_camera)
    np.testing.assert_allclose(uv_ours, uv_icl, atol=1e-9)


def test_registry_names_every_reader_and_rejects_unknown_options_by_name(tmp_path, write):
    assert set(READERS) == {"scannet", "rscan", "tum", "icl_nuim", "sevenscenes", "redwood", "replica"}
    _tum_sequence(tmp_path, write)
    seq = open_sequence("tum", str(tmp_path), "rgbd_dataset_freiburg1_xyz", intrinsics=K_SMALL, stride=2)
    assert len(seq) == 2 and seq[1].timestamp == pytest.approx(1305031102.243211)
    with pytest.raises(TypeError, match="depth_sclae"):
        open_sequence("tum", str(tmp_path), "rgbd_dataset_freiburg1_xyz", depth_sclae=1000)
    with pytest.raises(ValueError, match="unknown dataset 'kitti'"):
        open_sequence("kitti", str(tmp_path))
    assert list_scenes("tum", str(tmp_path)) == ["rgbd_dataset_freiburg1_xyz"]


def test_empty_tum_sequence_is_an_error(tmp_path):
    (tmp_path / "seq").mkdir()
    (tmp_path / "seq" / "rgb.txt").write_text("# nothing\n")
    (tmp_path / "seq" / "depth.txt").write_text("# nothing\n")
    with pytest.raises(ValueError, match="no frames found"):
        open_tum(tmp_path / "seq")


def test_tum_depth_of_65535_is_invalid_not_13_metres(tmp_path, write):
    d = _tum_sequence(tmp_path, write)
    t = sorted((d / "depth").iterdir())[0]
    raw = write.ramp(5000)
    raw[1, 2] = 65535
    write.png(t, raw)
    seq = open_tum(d, intrinsics=K_SMALL)
    depth = seq[0].depth
    assert depth[1, 2] == 0.0 and depth.max() < 13.0
    assert depth[0, 0] == pytest.approx(1.0)
