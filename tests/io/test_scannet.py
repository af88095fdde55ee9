"""ScanNetV2 reader: exported folders, the raw .sens stream, 2D labels, mesh ground truth, splits."""

import json

import numpy as np
import pytest

from tasks.io import list_scenes, open_sequence
from tasks.io.scannet import open_scannet, read_sens_index

SCENE = "scene0000_00"
CW, CH, DW, DH = 16, 12, 8, 6  # colour and depth differ in size, as ScanNet's 1296x968 / 640x480
K_COLOR = np.array([[14.0, 0, 7.5, 0], [0, 14.5, 5.5, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
K_DEPTH = np.array([[7.0, 0, 3.5, 0], [0, 7.25, 2.5, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
TSV = "id\traw_category\tcategory\tcount\tnyu40id\teigen13id\tnyu40class\n" \
      "1\twall\twall\t8277\t1\t12\twall\n2\tchair\tchair\t4646\t5\t4\tchair\n" \
      "22\tbooks\tbook\t1678\t23\t2\tbooks\n40\tcouch\tcouch\t502\t6\t9\tsofa\n"  # fmt: skip


def _frames(write):
    colors = [write.solid(c, CW, CH) for c in ((200, 10, 10), (10, 200, 10), (10, 10, 200))]
    depths = [write.ramp(1000 + 100 * i, DW, DH) for i in range(3)]
    poses = [write.pose(0.1, 0, 0), np.full((4, 4), -np.inf), write.pose(0.3, 0.2, 0.1, yaw_deg=30)]
    return colors, depths, poses


def _exported_scene(root, write, with_labels=True):
    d = root / "scans" / SCENE
    colors, depths, poses = _frames(write)
    for i in range(3):
        write.jpg(d / "color" / f"{i}.jpg", colors[i])
        write.png(d / "depth" / f"{i}.png", depths[i])
        write.matrix_txt(d / "pose" / f"{i}.txt", poses[i])
    write.matrix_txt(d / "intrinsic" / "intrinsic_color.txt", K_COLOR)
    write.matrix_txt(d / "intrinsic" / "intrinsic_depth.txt", K_DEPTH)
    write.matrix_txt(d / "intrinsic" / "extrinsic_color.txt", np.eye(4))
    write.matrix_txt(d / "intrinsic" / "extrinsic_depth.txt", np.eye(4))
    if with_labels:
        (root / "scannetv2-labels.combined.tsv").write_text(TSV)
        for i in range(3):
            raw = np.zeros((CH, CW), np.uint16)
            raw[:, :4], raw[:, 4:8], raw[:, 8:12], raw[0, 0] = 1, 22, 40, 999  # 999: not in the tsv
            write.png(d / "label-filt" / f"{i}.png", raw)
            inst = np.zeros((CH, CW), np.uint8)
            inst[:, 4:8] = 3
            write.png(d / "instance-filt" / f"{i}.png", inst)
    return d


def test_exported_scene_gives_metric_depth_poses_and_both_cameras(tmp_path, write):
    _exported_scene(tmp_path, write)
    seq = open_scannet(tmp_path, SCENE)
    assert (seq.dataset, seq.name, len(seq)) == ("scannet", SCENE, 3)
    assert seq.color_camera.to_dict() == dict(width=CW, height=CH, fx=14.0, fy=14.5, cx=7.5, cy=5.5)
    assert seq.depth_camera.to_dict() == dict(width=DW, height=DH, fx=7.0, fy=7.25, cx=3.5, cy=2.5)
    assert seq.depth_to_color is None and seq.has_poses
    np.testing.assert_allclose(seq.timestamps, [0, 1 / 30, 2 / 30])
    f = seq[2]
    np.testing.assert_array_equal(f.depth, (write.ramp(1200, DW, DH) / 1000.0).astype(np.float32))
    np.testing.assert_allclose(f.pose, write.pose(0.3, 0.2, 0.1, yaw_deg=30), atol=1e-6)
    assert f.color.shape == (CH, CW, 3) and np.abs(f.color.astype(int) - (10, 10, 200)).max() <= 3


def test_poses_scannet_marks_invalid_with_minus_inf_come_back_as_nan(tmp_path, write):
    _exported_scene(tmp_path, write)
    pose = open_scannet(tmp_path, SCENE)[1].pose
    assert pose.shape == (4, 4) and np.all(np.isnan(pose))


def test_label_filt_ids_are_mapped_to_nyu40_through_the_tsv_and_instances_kept(tmp_path, write):
    _exported_scene(tmp_path, write)
    seq = open_scannet(tmp_path, SCENE)
    f = seq[0]
    assert seq.has_labels and f.labels.dtype == np.uint16 and f.instances.dtype == np.int32
    assert f.labels[1, 0] == 1 and f.labels[1, 5] == 23 and f.labels[1, 9] == 6  # wall, books, couch->sofa
    assert f.labels[0, 0] == 0 and f.labels[1, 14] == 0  # unknown raw id 999 and raw 0: unlabelled
    assert set(np.unique(f.instances)) == {0, 3} and f.instances[2, 5] == 3


def test_label_images_at_half_resolution_are_resampled_to_the_colour_camera(tmp_path, write):
    d = _exported_scene(tmp_path, write)
    raw = np.zeros((CH // 2, CW // 2), np.uint16)
    raw[:, 2:4] = 22  # books, colour columns 4..7
    write.png(d / "label-filt" / "0.png", raw)
    lab = open_scannet(tmp_path, SCENE)[0].labels
    assert lab.shape == (CH, CW) and set(np.nonzero(lab[3] == 23)[0]) == {4, 5, 6, 7}
    write.png(d / "label-filt" / "1.png", np.zeros((CH, CH), np.uint16))  # square: another view
    with pytest.raises(ValueError, match=r"label-filt/1\.png: label image is 12x12"):
        open_scannet(tmp_path, SCENE)[1]


def test_labels_are_skipped_without_the_tsv_unless_required(tmp_path, write):
    d = _exported_scene(tmp_path, write)
    (tmp_path / "scannetv2-labels.combined.tsv").unlink()
    assert not open_scannet(tmp_path, SCENE).has_labels
    with pytest.raises(FileNotFoundError, match="scannetv2-labels.combined.tsv"):
        open_scannet(tmp_path, SCENE, labels=True)
    (d.parent / "my.tsv").write_text(TSV)
    assert open_scannet(tmp_path, SCENE, label_map=d.parent / "my.tsv")[0].labels[1, 0] == 1


def test_root_may_be_the_scene_folder_itself(tmp_path, write):
    d = _exported_scene(tmp_path, write)
    seq = open_sequence("scannet", str(d))
    assert seq.name == SCENE and len(seq) == 3 and seq.has_labels  # tsv found two levels up


def test_missing_depth_file_fails_when_that_frame_is_loaded_naming_file_and_frame(tmp_path, write):
    d = _exported_scene(tmp_path, write)
    (d / "depth" / "2.png").unlink()
    seq = open_scannet(tmp_path, SCENE)
    seq[1]
    with pytest.raises(FileNotFoundError, match=r"frame 2.*depth/2\.png"):
        seq[2]


def test_intrinsics_for_another_image_size_are_rejected_at_open(tmp_path, write):
    d = _exported_scene(tmp_path, write)
    K = K_COLOR.copy()
    K[0, 2], K[1, 2] = 648.0, 484.0  # the 1296x968 intrinsics beside resized 16x12 images
    write.matrix_txt(d / "intrinsic" / "intrinsic_color.txt", K)
    with pytest.raises(ValueError, match=r"principal point.*16x12"):
        open_scannet(tmp_path, SCENE)


def test_common_overrides_stride_max_frames_max_depth_and_intrinsics(tmp_path, write):
    _exported_scene(tmp_path, write)
    seq = open_scannet(tmp_path, SCENE, stride=2, max_frames=1, max_depth=1.02, intrinsics={"fx": 9.0})
    assert len(seq) == 1 and seq[0].index == 0
    assert seq.depth_camera.fx == 9.0 and seq.color_camera.fx == 14.0  # sizes differ: depth only
    d = seq[0].depth
    assert d[0, 0] == np.float32(1.0) and d.max() <= 1.02 and d[-1, -1] == 0
    with pytest.raises(ValueError, match="stride"):
        open_scannet(tmp_path, SCENE, stride=0)


def test_extrinsics_other_than_identity_give_depth_to_color_and_the_depth_pose(tmp_path, write):
    d = _exported_scene(tmp_path, write, with_labels=False)
    E_d = write.pose(0.05, 0, 0)
    write.matrix_txt(d / "intrinsic" / "extrinsic_depth.txt", E_d)
    seq = open_scannet(tmp_path, SCENE)
    np.testing.assert_allclose(seq.depth_to_color, E_d)
    np.testing.assert_allclose(seq[0].pose, write.pose(0.1, 0, 0) @ E_d, atol=1e-6)


def _sens_scene(tmp_path, write, **kw):
    colors, depths, poses = _frames(write)
    path = tmp_path / "scans" / SCENE / f"{SCENE}.sens"
    write.sens(path, colors, depths, poses, K_color=K_COLOR, K_depth=K_DEPTH, depth_shift=1000.0,
               timestamps=[1_000_000, 1_033_333, 1_066_667], **kw)  # fmt: skip
    return path


def test_sens_header_is_parsed_and_frames_indexed_without_reading_payloads(tmp_path, write):
    idx = read_sens_index(_sens_scene(tmp_path, write))
    assert (idx.version, idx.sensor_name, idx.color_compression, idx.depth_compression) == (
        4, "StructureSensor", "jpeg", "zlib_ushort")  # fmt: skip
    assert (idx.color_size, idx.depth_size, idx.depth_shift) == ((CW, CH), (DW, DH), 1000.0)
    np.testing.assert_allclose(idx.intrinsic_color, K_COLOR)
    assert len(idx.offsets) == 3 and np.all(np.diff(idx.offsets) > 0)


def test_sens_frames_decode_to_the_same_values_as_the_export(tmp_path, write):
    _sens_scene(tmp_path, write)
    seq = open_scannet(tmp_path, SCENE)  # no color/ folder: the .sens is read directly
    assert seq.source.endswith(".sens") and len(seq) == 3
    assert seq.color_camera.to_dict() == dict(width=CW, height=CH, fx=14.0, fy=14.5, cx=7.5, cy=5.5)
    np.testing.assert_allclose(seq.timestamps, [1.0, 1.033333, 1.066667])
    f = seq[2]
    np.testing.assert_array_equal(f.depth, (write.ramp(1200, DW, DH) / 1000.0).astype(np.float32))
    np.testing.assert_allclose(f.pose, write.pose(0.3, 0.2, 0.1, yaw_deg=30), atol=1e-6)
    assert np.abs(f.color.astype(int) - (10, 10, 200)).max() <= 3
    assert np.all(np.isnan(seq[1].pose))


def test_sens_frame_is_decoded_only_when_asked(tmp_path, write):
    path = _sens_scene(tmp_path, write)
    idx = read_sens_index(path)
    data = bytearray(path.read_bytes())
    start = int(idx.offsets[2] + idx.color_bytes[2])
    data[start : start + 4] = b"XXXX"  # break frame 2's zlib depth only
    path.write_bytes(bytes(data))
    seq = open_scannet(tmp_path, SCENE, source="sens")
    assert seq[1].depth.shape == (DH, DW)
    with pytest.raises(ValueError, match=r"frame 2.*zlib"):
        seq[2]


def test_truncated_sens_names_the_file_and_the_frame_where_it_ends(tmp_path, write):
    full = _sens_scene(tmp_path, write).stat().st_size
    _sens_scene(tmp_path, write, truncate_to=full - 200)
    with pytest.raises(ValueError, match=rf"{SCENE}\.sens: truncated at frame 2 of 3"):
        open_scannet(tmp_path, SCENE)


def _mesh_files(d, write):
    xyz = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0.5], [2, 0, 0]], np.float32)
    faces = [[0, 1, 2], [1, 3, 2], [1, 4, 3]]
    base = {"x": ("float", xyz[:, 0]), "y": ("float", xyz[:, 1]), "z": ("float", xyz[:, 2]),
            "red": ("uchar", [10, 20, 30, 40, 50]), "green": ("uchar", [0] * 5),
            "blue": ("uchar", [1] * 5), "alpha": ("uchar", [255] * 5)}  # fmt: skip
    write.ply(d / f"{SCENE}_vh_clean_2.ply", base, faces)
    write.ply(d / f"{SCENE}_vh_clean_2.labels.ply", {**base, "label": ("ushort", [1, 5, 5, 50, 0])}, faces)
    (d / f"{SCENE}_vh_clean_2.0.010000.segs.json").write_text(json.dumps({"segIndices": [7, 7, 9, 9, 11]}))
    groups = [{"id": 0, "objectId": 0, "segments": [9], "label": "chair"},
              {"id": 1, "objectId": 4, "segments": [11], "label": "books"}]  # fmt: skip
    (d / f"{SCENE}.aggregation.json").write_text(json.dumps({"sceneId": SCENE, "segGroups": groups}))
    return xyz, faces


def test_scene_ground_truth_reads_mesh_nyu40_labels_and_aggregated_instances(tmp_path, write):
    d = _exported_scene(tmp_path, write)
    xyz, faces = _mesh_files(d, write)
    gt = open_scannet(tmp_path, SCENE).ground_truth()
    np.testing.assert_array_equal(gt.vertices, xyz.astype(np.float64))
    np.testing.assert_array_equal(gt.faces, faces)
    np.testing.assert_array_equal(gt.vertex_labels, [1, 5, 5, 0, 0])  # 50 > 40 (ScanNet issue #20): 0
    np.testing.assert_array_equal(gt.vertex_instances, [0, 0, 1, 1, 5])  # objectId + 1
    np.testing.assert_array_equal(gt.vertex_colors[:, 0], [10, 20, 30, 40, 50])
    assert gt.vertex_labels.dtype == np.uint16 and gt.vertex_instances.dtype == np.int32


def test_without_labels_ply_vertex_labels_come_from_the_aggregation_and_tsv(tmp_path, write):
    d = _exported_scene(tmp_path, write)
    _mesh_files(d, write)
    (d / f"{SCENE}_vh_clean_2.labels.ply").unlink()
    gt = open_scannet(tmp_path, SCENE).ground_truth()
    np.testing.assert_array_equal(gt.vertex_labels, [0, 0, 5, 5, 23])  # chair -> 5, books -> 23


def test_list_scenes_reads_split_files_or_lists_scene_folders(tmp_path, write):
    _exported_scene(tmp_path, write, with_labels=False)
    (tmp_path / "scans" / "scene0001_01").mkdir()
    (tmp_path / "scannetv2_val.txt").write_text("scene0001_01\nscene0000_00\n")
    assert list_scenes("scannet", str(tmp_path)) == ["scene0000_00", "scene0001_01"]
    assert list_scenes("scannet", str(tmp_path), "val") == ["scene0001_01", "scene0000_00"]
    with pytest.raises(FileNotFoundError, match="scannetv2_test.txt"):
        list_scenes("scannet", str(tmp_path), "test")


def test_empty_scene_is_an_error_naming_the_folder(tmp_path, write):
    d = _exported_scene(tmp_path, write, with_labels=False)
    for p in (d / "color").iterdir():
        p.unlink()
    with pytest.raises(ValueError, match=rf"no frames found under .*{SCENE}"):
        open_scannet(tmp_path, SCENE)


def test_intrinsics_override_can_set_each_camera_and_rejects_unknown_keys(tmp_path, write):
    _exported_scene(tmp_path, write, with_labels=False)
    seq = open_scannet(tmp_path, SCENE, intrinsics={"color": {"fx": 20.0}, "depth": {"cy": 2.0}})
    assert (seq.color_camera.fx, seq.color_camera.cx, seq.depth_camera.cy) == (20.0, 7.5, 2.0)
    with pytest.raises(TypeError, match="fz"):
        open_scannet(tmp_path, SCENE, intrinsics={"fz": 1.0})
