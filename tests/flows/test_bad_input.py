"""Bad input reaching the flow: an error naming the file/frame and the problem, or a documented skip
counted in metrics.json; never a half-written artifact taken as done."""

import cv2
import numpy as np
import pytest

from flows.reconstruct import reconstruct
from flows.store import ArtifactStore
from tasks.geometry.camera import PinholeCamera
from tasks.io.trajectory import write_redwood_log
from tests.scenes import box_room_scene, orbit_poses, render_depth

CAM = PinholeCamera(80, 60, 65.625, 65.625, 39.5, 29.5)


@pytest.fixture(scope="module")
def redwood_frames():
    scene = box_room_scene()
    poses = orbit_poses(6)
    return poses, [render_depth(scene, CAM, T) for T in poses]


def write_redwood(root, poses, depths):
    (root / "image").mkdir(parents=True)
    (root / "depth").mkdir()
    for i, d in enumerate(depths):
        color = np.full((CAM.height, CAM.width, 3), 60 + 20 * i, np.uint8)
        cv2.imwrite(str(root / "image" / f"{i:05d}.jpg"), color)
        cv2.imwrite(str(root / "depth" / f"{i:05d}.png"), np.round(d * 1000).astype(np.uint16))
    write_redwood_log(root / "trajectory.log", np.stack(poses))
    return root


def run(small_cfg, root, tmp_path, *extra):
    intr = f"{{fx:{CAM.fx},fy:{CAM.fy},cx:{CAM.cx},cy:{CAM.cy}}}"
    cfg = small_cfg("dataset=redwood", f"dataset.root={root}", f"+dataset.intrinsics={intr}", "tracker=groundtruth",
                    "tsdf.voxel_size=0.05", *extra)  # fmt: skip
    return reconstruct(cfg, str(tmp_path / "out")).metrics, ArtifactStore(cfg.paths.store)


def test_a_clean_folder_runs(small_cfg, redwood_frames, tmp_path):
    m, _ = run(small_cfg, write_redwood(tmp_path / "scene", *redwood_frames), tmp_path)
    assert m["num_frames"] == 6 and m["skipped_frames"] == 0 and m["tsdf_integrated_frames"] == 6


def test_a_corrupt_png_names_the_file_and_leaves_no_frames_artifact(small_cfg, redwood_frames, tmp_path):
    root = write_redwood(tmp_path / "scene", *redwood_frames)
    (root / "depth" / "00002.png").write_bytes(b"\x89PNG\r\n\x1a\n not really a png")
    with pytest.raises(ValueError, match=r"00002\.png"):
        run(small_cfg, root, tmp_path)
    assert ArtifactStore(str(tmp_path / "store")).list() == []


def test_with_on_bad_frame_skip_a_corrupt_frame_is_skipped_and_counted(small_cfg, redwood_frames, tmp_path):
    root = write_redwood(tmp_path / "scene", *redwood_frames)
    (root / "depth" / "00002.png").write_bytes(b"garbage")
    m, _ = run(small_cfg, root, tmp_path, "dataset.on_bad_frame=skip")
    assert m["skipped_frames"] == 1 and "00002.png" in m["skipped_frame_reasons"][0]["reason"]
    assert m["tsdf_integrated_frames"] == 5


def test_a_missing_frame_file_names_the_file(small_cfg, redwood_frames, tmp_path):
    root = write_redwood(tmp_path / "scene", *redwood_frames)
    (root / "rgbd.match").write_text("".join(f"depth/{i:05d}.png image/{i:05d}.jpg\n" for i in range(6)))
    (root / "image" / "00004.jpg").unlink()
    with pytest.raises(FileNotFoundError, match=r"00004\.jpg"):
        run(small_cfg, root, tmp_path)


def test_an_all_zero_depth_frame_is_skipped_with_a_warning_and_counted(small_cfg, redwood_frames, tmp_path):
    poses, depths = redwood_frames
    depths = [d if i != 3 else np.zeros_like(d) for i, d in enumerate(depths)]
    m, _ = run(small_cfg, write_redwood(tmp_path / "scene", poses, depths), tmp_path)
    assert m["skipped_frames"] == 1 and "all zero" in m["skipped_frame_reasons"][0]["reason"]
    assert m["tsdf_integrated_frames"] == 5


def test_a_non_rigid_pose_names_the_trajectory_file_and_block(small_cfg, redwood_frames, tmp_path):
    poses, depths = redwood_frames
    bad = [p.copy() for p in poses]
    bad[1][:3, :3] *= 1.5
    root = write_redwood(tmp_path / "scene", bad, depths)
    with pytest.raises(ValueError, match=r"trajectory\.log.*block 1.*not rigid"):
        run(small_cfg, root, tmp_path)


def test_intrinsics_that_do_not_match_the_images_are_an_error(small_cfg, redwood_frames, tmp_path):
    root = write_redwood(tmp_path / "scene", *redwood_frames)
    (root / "camera.json").write_text('{"width": 640, "height": 480, "intrinsic_matrix": [525,0,0,0,525,0,319.5,239.5,1]}')
    cfg = small_cfg("dataset=redwood", f"dataset.root={root}", "tracker=groundtruth")
    with pytest.raises(ValueError, match=r"640x480"):
        reconstruct(cfg, str(tmp_path / "out"))


def test_an_empty_sequence_is_an_error_naming_the_folder(small_cfg, tmp_path):
    (tmp_path / "scene" / "image").mkdir(parents=True)
    (tmp_path / "scene" / "depth").mkdir()
    cfg = small_cfg("dataset=redwood", f"dataset.root={tmp_path / 'scene'}")
    with pytest.raises(ValueError, match=r"no frames.*scene"):
        reconstruct(cfg, str(tmp_path / "out"))
