"""Redwood / Open3D folder reader, on tiny written folders and on the real Augmented ICL-NUIM
living room in ``../shared/data`` (skipped when that folder is absent)."""

import json

import numpy as np
import pytest

from tasks.geometry.camera import backproject, project, transform
from tasks.io import list_scenes, open_sequence
from tasks.io.redwood import open_redwood
from tasks.io.trajectory import write_redwood_log


def _folder(root, write, n=3, color_dir="image", match=False, log=True, camera=True):
    d = root / "scene"
    for i in range(n):
        write.jpg(d / color_dir / f"{i:05d}.jpg", write.solid((40 * i, 50, 60)))
        write.png(d / "depth" / f"{i:05d}.png", write.ramp(800 + i))
    if log:
        write_redwood_log(d / "trajectory.log", np.stack([write.pose(0.1 * i, 0, 1, yaw_deg=5 * i) for i in range(n)]))
    if camera:  # Open3D writes intrinsic_matrix column-major
        K = [6.0, 0, 0, 0, 6.5, 0, 3.5, 2.5, 1]
        (d / "camera_primesense.json").write_text(json.dumps({"width": 8, "height": 6, "intrinsic_matrix": K}))
    if match:  # depth first, as Open3D's test data writes it; pairs in reverse order on purpose
        (d / "rgbd.match").write_text("".join(f"depth/{i:05d}.png {color_dir}/{n - 1 - i:05d}.jpg\n" for i in range(n)))
    return d


def test_folder_pairs_sorted_files_with_millimetre_depth_log_poses_and_open3d_camera(tmp_path, write):
    _folder(tmp_path, write)
    seq = open_redwood(tmp_path, "scene")
    assert len(seq) == 3 and seq.has_poses and seq.depth_to_color is None
    assert seq.depth_camera.to_dict() == dict(width=8, height=6, fx=6.0, fy=6.5, cx=3.5, cy=2.5)
    assert seq.color_camera == seq.depth_camera
    np.testing.assert_allclose(seq.timestamps, [0, 1 / 30, 2 / 30])
    f = seq[2]
    np.testing.assert_array_equal(f.depth, (write.ramp(802) / 1000.0).astype(np.float32))
    np.testing.assert_allclose(f.pose, write.pose(0.2, 0, 1, yaw_deg=10), atol=1e-7)
    assert abs(int(f.color[0, 0, 0]) - 80) <= 3


def test_rgbd_match_decides_the_pairing_when_present(tmp_path, write):
    _folder(tmp_path, write, color_dir="color", match=True, log=False)
    seq = open_redwood(tmp_path / "scene")
    assert not seq.has_poses and seq[0].pose is None
    assert abs(int(seq[0].color[0, 0, 0]) - 80) <= 3  # depth 0 is paired with colour 2
    np.testing.assert_array_equal(seq[0].depth, (write.ramp(800) / 1000.0).astype(np.float32))


def test_without_a_camera_json_the_primesense_default_is_used(tmp_path, write):
    _folder(tmp_path, write, camera=False)
    with pytest.raises(ValueError, match=r"principal point \(cx=319.5, cy=239.5\).*8x6"):
        open_redwood(tmp_path / "scene")  # 525/319.5/239.5 does not fit 8x6 images
    cam = open_redwood(tmp_path / "scene", intrinsics={"cx": 3.5, "cy": 2.5}).depth_camera
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == (525.0, 525.0, 3.5, 2.5)


def test_trajectory_with_a_pose_count_other_than_the_frame_count_is_rejected(tmp_path, write):
    d = _folder(tmp_path, write)
    write_redwood_log(d / "trajectory.log", np.stack([np.eye(4)] * 2))
    with pytest.raises(ValueError, match=r"trajectory\.log: 2 poses for 3 frames"):
        open_redwood(d)


def test_unequal_image_counts_without_rgbd_match_are_an_error(tmp_path, write):
    d = _folder(tmp_path, write)
    (d / "depth" / "00002.png").unlink()
    with pytest.raises(ValueError, match="3 images but .*depth has 2"):
        open_redwood(d)


def test_camera_json_of_another_image_size_is_rejected(tmp_path, write):
    d = _folder(tmp_path, write)
    (d / "camera_primesense.json").write_text(json.dumps({"width": 640, "height": 480, "intrinsic_matrix": [525, 0, 0, 0, 525, 0, 319.5, 239.5, 1]}))
    with pytest.raises(ValueError, match="image is 8x6 but the camera is 640x480"):
        open_redwood(d)


def test_corrupt_colour_frame_names_its_file_when_loaded(tmp_path, write):
    d = _folder(tmp_path, write)
    (d / "image" / "00001.jpg").write_bytes(b"not a jpeg")
    seq = open_redwood(d)
    with pytest.raises(ValueError, match=r"frame 1.*00001\.jpg.*cannot decode"):
        seq[1]


@pytest.fixture
def living_room(real_data):
    d = real_data / "augmented_icl_livingroom1"
    if not d.is_dir():
        pytest.skip(f"real data {d} is absent (a fresh clone has no ../shared/data)")
    return d


def test_real_noisy_5frames_reads_ground_truth_log_and_primesense_json(living_room):
    seq = open_sequence("redwood", str(living_room), "noisy_5frames")
    assert len(seq) == 5 and seq.has_poses
    assert seq.depth_camera.to_dict() == dict(width=640, height=480, fx=525.0, fy=525.0, cx=319.5, cy=239.5)
    f = seq[0]
    assert f.color.shape == (480, 640, 3) and f.depth.shape == (480, 640) and f.depth.dtype == np.float32
    assert 0.5 < np.median(f.depth[f.depth > 0]) < 5.0  # metres, not millimetres
    np.testing.assert_allclose(f.pose[:3, 3], [-0.31057997014702826, 0.5730122438481298, 2.1264800183565487])


def test_real_clean_211frames_has_no_ground_truth_and_ignores_the_estimated_log(living_room):
    seq = open_sequence("redwood", str(living_room), "clean_211frames", stride=50)
    assert len(seq) == 5 and not seq.has_poses and seq[4].pose is None  # frames 0, 50, ..., 200
    assert seq[4].source.endswith("00200.jpg + depth/00200.png")
    assert list_scenes("redwood", str(living_room)) == ["clean_211frames", "noisy_5frames"]


def test_real_frames_reproject_onto_each_other_through_the_camera_to_world_poses(living_room):
    # Clean depth of frames 4 and 0 (same images as noisy_5frames) with the ground-truth poses:
    # frame 4's points, moved to the world and into frame 0, land on frame 0's depth (< 1 cm).
    gt = open_sequence("redwood", str(living_room), "noisy_5frames")
    clean = open_sequence("redwood", str(living_room), "clean_211frames", max_frames=5)
    a, b, cam = clean[0], clean[4], clean.depth_camera
    pts = backproject(b.depth, cam).reshape(-1, 3)
    pts = transform(np.linalg.inv(gt[0].pose) @ gt[4].pose, pts[pts[:, 2] > 0])
    uv, z = project(pts, cam)
    u, v = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
    inside = (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height) & (z > 0)
    d = a.depth[v[inside], u[inside]]
    err = np.abs(d - z[inside])[d > 0]
    assert np.median(err) < 0.002 and np.mean(err < 0.01) > 0.95
