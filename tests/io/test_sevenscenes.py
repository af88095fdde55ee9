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
