"""7-Scenes reader: frame-NNNNNN files, 65535 = invalid depth, 585/320/240 default camera, splits."""

import numpy as np
import pytest

from tasks.io import list_scenes, open_sequence
from tasks.io.sevenscenes import open_sevenscenes

K_SMALL = {"fx": 5.85, "fy": 5.85, "cx": 3.5, "cy": 2.5}


def _seq(root, write, scene="chess", seq="seq-01", n=3, ext="png"):
    d = root / scene / seq
    for i in range(n):
        (write.png if ext == "png" else write.jpg)(d / f"frame-{i:06d}.color.{ext}", write.solid((i, 9, 99)))
        raw = write.ramp(600 + i)
        raw[0, 0] = 65535  # 7-Scenes' invalid depth
        write.png(d / f"frame-{i:06d}.depth.png", raw)
        write.matrix_txt(d / f"frame-{i:06d}.pose.txt", write.pose(0.01 * i, -0.2, 0.3, yaw_deg=3 * i))
    return d


def test_frames_give_millimetre_depth_with_65535_invalid_and_4x4_poses(tmp_path, write):
    _seq(tmp_path, write)
    seq = open_sevenscenes(tmp_path, "chess/seq-01", intrinsics=K_SMALL)
    assert (seq.dataset, seq.name, len(seq), seq.has_poses) == ("sevenscenes", "chess/seq-01", 3, True)
    f = seq[2]
    expected = (write.ramp(602) / 1000.0).astype(np.float32)
    expected[0, 0] = 0.0
    np.testing.assert_array_equal(f.depth, expected)
    np.testing.assert_allclose(f.pose, write.pose(0.02, -0.2, 0.3, yaw_deg=6), atol=1e-6)
    assert f.color[0, 0].tolist() == [2, 9, 99]
    np.testing.assert_allclose(seq.timestamps, [0, 1 / 30, 2 / 30])


def test_default_camera_is_585_with_principal_point_320_240_for_colour_and_depth(tmp_path, write):
    d = _seq(tmp_path, write)
    with pytest.raises(ValueError, match=r"principal point \(cx=320, cy=240\).*8x6"):
        open_sevenscenes(d)  # the 640x480 default does not fit the 8x6 test images
    seq = open_sevenscenes(d, intrinsics={"cx": 3.5, "cy": 2.5})
    assert (seq.depth_camera.fx, seq.depth_camera.fy) == (585.0, 585.0)
    assert seq.color_camera == seq.depth_camera and seq.depth_to_color is None  # unregistered: see docs


def test_jpeg_colour_frames_are_accepted(tmp_path, write):
    _seq(tmp_path, write, ext="jpg")
    assert open_sevenscenes(tmp_path, "chess/seq-01", intrinsics=K_SMALL)[1].color.shape == (6, 8, 3)


def test_missing_pose_names_its_file_when_the_frame_is_loaded(tmp_path, write):
    d = _seq(tmp_path, write)
    (d / "frame-000001.pose.txt").unlink()
    seq = open_sevenscenes(d, intrinsics=K_SMALL)
    with pytest.raises(FileNotFoundError, match=r"frame 1.*frame-000001\.pose\.txt"):
        seq[1]


def test_a_scene_folder_with_several_sequences_asks_which_one(tmp_path, write):
    _seq(tmp_path, write, seq="seq-01")
    _seq(tmp_path, write, seq="seq-02", n=1)
    with pytest.raises(ValueError, match=r"seq-01.*seq-02.*chess/seq-01"):
        open_sevenscenes(tmp_path / "chess")


def test_list_scenes_reads_train_and_test_split_files(tmp_path, write):
    for s in ("seq-01", "seq-02", "seq-03"):
        _seq(tmp_path, write, seq=s, n=1)
    (tmp_path / "chess" / "TrainSplit.txt").write_text("sequence1\nsequence3\n")
    (tmp_path / "chess" / "TestSplit.txt").write_text("sequence2\n")
    assert list_scenes("sevenscenes", str(tmp_path)) == ["chess/seq-01", "chess/seq-02", "chess/seq-03"]
    assert list_scenes("sevenscenes", str(tmp_path), "train") == ["chess/seq-01", "chess/seq-03"]
    assert list_scenes("sevenscenes", str(tmp_path), "test") == ["chess/seq-02"]


def test_max_depth_invalidates_farther_pixels(tmp_path, write):
    _seq(tmp_path, write, n=1)
    d = open_sequence("sevenscenes", str(tmp_path), "chess/seq-01", intrinsics=K_SMALL, max_depth=0.6015)[0].depth
    assert d[0, 1] == np.float32(0.601) and d[0, 2] == 0 and d.max() == np.float32(0.601)


def test_empty_sequence_is_an_error(tmp_path):
    (tmp_path / "chess" / "seq-01").mkdir(parents=True)
    with pytest.raises(ValueError, match="no frames found"):
        open_sevenscenes(tmp_path, "chess/seq-01")


def _official_like(T: np.ndarray) -> np.ndarray:
    """``T`` as the official pose files store it: the rotation scaled by 0.9998 / 0.9999 / 0.9998
    along its axes (det 0.9995, R R^T off by up to 4e-4, as measured on chess and redkitchen) and
    printed with 7 significant digits."""
    out = T.copy()
    out[:3, :3] = T[:3, :3] @ np.diag([0.9998, 0.9999, 0.9998])
    return np.array([[float(f"{v:.7e}") for v in row] for row in out])


def test_official_pose_files_off_by_4e_4_are_read_as_the_nearest_rotation_and_the_correction_kept(tmp_path, write):
    d = _seq(tmp_path, write)
    truth = [write.pose(0.01 * i, -0.2, 0.3, yaw_deg=3 * i) for i in range(3)]
    for i, T in enumerate(truth):
        rough = _official_like(T)
        assert 4e-4 > np.abs(rough[:3, :3] @ rough[:3, :3].T - np.eye(3)).max() > 1e-4
        assert 0.9995 <= np.linalg.det(rough[:3, :3]) < 0.9996
        (d / f"frame-{i:06d}.pose.txt").write_text(
            "\n".join("\t".join(f"{v:.7e}" for v in row) for row in rough) + "\n")
    seq = open_sevenscenes(tmp_path, "chess/seq-01", intrinsics=K_SMALL)
    for i in range(3):  # frame 0 included: it used to refuse the whole sequence
        R = seq[i].pose[:3, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert abs(np.linalg.det(R) - 1.0) < 1e-12
        np.testing.assert_allclose(seq[i].pose, truth[i], atol=1e-6)  # the rotation the file rounded
    # the nearest rotation of R diag(s) is R: the largest change is the largest 1 - s, 2e-4
    assert seq.attrs["pose_correction_max"] == pytest.approx(2e-4, abs=2e-6)


def test_a_pose_far_from_rigid_fails_only_its_own_frame_frame_0_included(tmp_path, write):
    d = _seq(tmp_path, write)
    write.matrix_txt(d / "frame-000000.pose.txt", np.diag([1.0, 1.0, 1.05, 1.0]))
    seq = open_sevenscenes(d, intrinsics=K_SMALL)  # opens: on_bad_frame=skip can skip frame 0
    with pytest.raises(ValueError, match=r"frame 0.*frame-000000\.pose\.txt: pose is not rigid.*off by 0\.1,"):
        seq[0]
    assert seq[1].pose is not None and seq.attrs["pose_correction_max"] < 1e-5


def test_the_largest_pose_correction_reaches_metrics_json(tmp_path, write):
    from flows.config import compose
    from flows.reconstruct import reconstruct

    d = _seq(tmp_path / "data", write)
    for i in range(3):
        (d / f"frame-{i:06d}.pose.txt").write_text(
            "\n".join("\t".join(f"{v:.7e}" for v in row) for row in _official_like(write.pose(0.01 * i, -0.2, 0.3, yaw_deg=3 * i))))
    intr = "{" + ",".join(f"{k}:{v}" for k, v in K_SMALL.items()) + "}"
    cfg = compose(["dataset=sevenscenes", f"dataset.root={tmp_path / 'data'}", "dataset.scene=chess/seq-01",
                   f"+dataset.intrinsics={intr}", "tracker=groundtruth", "segmenter=none", "network.checkpoint=null",
                   "runner.orchestrator=none", "runner.progress=false", "runner.report=false",
                   f"paths.store={tmp_path / 'store'}", f"paths.outputs={tmp_path / 'out'}"])  # fmt: skip
    m = reconstruct(cfg, str(tmp_path / "out")).metrics
    assert m["gt_pose_correction_max"] == pytest.approx(2e-4, abs=2e-6)
