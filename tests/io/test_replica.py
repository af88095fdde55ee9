"""Replica (NICE-SLAM renders) reader: results/ frames, depth scale 6553.5, traj.txt poses,
cam_params.json, and the half-pixel shift to semrecon's integer pixel centres."""

import json

import numpy as np
import pytest

from tasks.io import list_scenes, open_sequence
from tasks.io.replica import NICE_SLAM_CAMERA, open_replica

CAM = {"w": 8, "h": 6, "fx": 6.0, "fy": 6.0, "cx": 4.0, "cy": 3.0, "scale": 6553.5}


def _scene(root, write, n=3, cam=True):
    d = root / "room0"
    for i in range(n):
        write.jpg(d / "results" / f"frame{i:06d}.jpg", write.solid((90, 90, 10 * i)))
        write.png(d / "results" / f"depth{i:06d}.png", write.ramp(6553 + 100 * i))
    poses = [write.pose(0.5, 0.1 * i, -1, yaw_deg=7 * i) for i in range(n)]
    (d / "traj.txt").write_text("".join(" ".join(f"{v:.18e}" for v in T.ravel()) + "\n" for T in poses))
    if cam:
        (root / "cam_params.json").write_text(json.dumps({"camera": CAM}))
    return poses


def test_frames_give_depth_over_6553_5_and_camera_to_world_rows_of_traj_txt(tmp_path, write):
    poses = _scene(tmp_path, write)
    seq = open_replica(tmp_path, "room0")
    assert (seq.dataset, seq.name, len(seq), seq.has_poses) == ("replica", "room0", 3, True)
    f = seq[2]
    np.testing.assert_array_equal(f.depth, (write.ramp(6753).astype(np.float64) / 6553.5).astype(np.float32))
    np.testing.assert_allclose(f.pose, poses[2], atol=1e-12)
    assert abs(int(f.color[0, 0, 2]) - 20) <= 3
    np.testing.assert_allclose(seq.timestamps, [0, 1 / 30, 2 / 30])


def test_principal_point_moves_half_a_pixel_to_integer_pixel_centres_by_default(tmp_path, write):
    _scene(tmp_path, write)
    cam = open_replica(tmp_path, "room0").depth_camera
    assert cam.to_dict() == dict(width=8, height=6, fx=6.0, fy=6.0, cx=3.5, cy=2.5)
    raw = open_replica(tmp_path, "room0", pixel_center_offset=0).depth_camera
    assert (raw.cx, raw.cy) == (4.0, 3.0)
    over = open_sequence("replica", str(tmp_path), "room0", intrinsics={"cx": 3.0}).depth_camera
    assert (over.cx, over.cy) == (3.0, 2.5)  # an override is already in semrecon's convention


def test_without_cam_params_json_the_nice_slam_camera_is_assumed(tmp_path, write):
    _scene(tmp_path, write, cam=False)
    with pytest.raises(ValueError, match=r"image is 8x6 but the camera is 1200x680"):
        open_replica(tmp_path, "room0")  # NICE-SLAM's 1200x680 camera: the 8x6 frames do not fit it
    assert NICE_SLAM_CAMERA == {"w": 1200, "h": 680, "fx": 600.0, "fy": 600.0, "cx": 599.5, "cy": 339.5, "scale": 6553.5}


def test_trajectory_shorter_than_the_frames_is_rejected(tmp_path, write):
    _scene(tmp_path, write)
    lines = (tmp_path / "room0" / "traj.txt").read_text().splitlines()
    (tmp_path / "room0" / "traj.txt").write_text("\n".join(lines[:2]) + "\n")
    with pytest.raises(ValueError, match=r"traj\.txt: 2 poses, but frames go up to 2"):
        open_replica(tmp_path, "room0")


def test_missing_depth_render_names_its_file_when_the_frame_is_loaded(tmp_path, write):
    _scene(tmp_path, write)
    (tmp_path / "room0" / "results" / "depth000001.png").unlink()
    seq = open_replica(tmp_path / "room0")  # root = the scene folder; cam_params.json one up
    with pytest.raises(FileNotFoundError, match=r"frame 1.*depth000001\.png"):
        seq[1]


def test_list_scenes_lists_scene_folders_with_results(tmp_path, write):
    _scene(tmp_path, write, n=1)
    (tmp_path / "office0" / "results").mkdir(parents=True)
    assert list_scenes("replica", str(tmp_path)) == ["office0", "room0"]


def test_the_nice_slam_mesh_beside_the_scene_folder_is_its_ground_truth(tmp_path, write):
    _scene(tmp_path, write)
    assert open_replica(tmp_path, "room0").ground_truth() is None  # no mesh: no reconstruction scores
    verts = {"x": ("float", [0.0, 1.0, 1.0, 0.0, 2.0]), "y": ("float", [0.0, 0.0, 1.0, 1.0, 0.5]),
             "z": ("float", [0.5] * 5), "red": ("uchar", [255] * 5), "green": ("uchar", [0] * 5),
             "blue": ("uchar", [9] * 5)}
    write.ply(tmp_path / "room0_mesh.ply", verts, [[0, 1, 2], [0, 2, 3], [1, 4, 2]])
    gt = open_replica(tmp_path, "room0").ground_truth()
    np.testing.assert_allclose(gt.vertices[:, :2], [[0, 0], [1, 0], [1, 1], [0, 1], [2, 0.5]])
    assert gt.faces.tolist() == [[0, 1, 2], [0, 2, 3], [1, 4, 2]] and gt.vertex_labels is None
    assert gt.vertex_colors[0].tolist() == [255, 0, 9] and gt.source.endswith("room0_mesh.ply")
    seq = open_replica(tmp_path / "room0")  # root = the scene folder: the mesh is one up
    assert seq.ground_truth() is not None and len(seq.ground_truth().faces) == 3
