"""3RScan reader: sequence folder or zip, _info.txt cameras, stored orientation, labelled mesh."""

import json
import zipfile

import numpy as np
import pytest

from tasks.geometry.camera import backproject, transform
from tasks.io import list_scenes, open_sequence
from tasks.io.rscan import open_rscan, read_rscan_label_map

SCAN = "754e884c-ea24-2175-8b34-cead19d4198d"
CW, CH, DW, DH = 8, 6, 4, 3


def _info(cw=CW, ch=CH, dw=DW, dh=DH):
    return (
        "m_versionNumber = 4\nm_sensorName = Tango\n"
        f"m_colorWidth = {cw}\nm_colorHeight = {ch}\nm_depthWidth = {dw}\nm_depthHeight = {dh}\n"
        "m_depthShift = 1000\n"
        "m_calibrationColorIntrinsic = 7.5 0 3.5 0 0 7.25 2.5 0 0 0 1 0 0 0 0 1\n"
        "m_calibrationColorExtrinsic = 1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1\n"
        "m_calibrationDepthIntrinsic = 3.75 0 1.5 0 0 3.5 1.25 0 0 0 1 0 0 0 0 1\n"
        "m_calibrationDepthExtrinsic = 1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1\n"
        "m_frames.size = 2\n"
    )


def _scan(root, write, zipped=False):
    seq = root / SCAN / "sequence"
    seq.mkdir(parents=True)
    (seq / "_info.txt").write_text(_info())
    for i in range(2):
        write.jpg(seq / f"frame-{i:06d}.color.jpg", write.solid((250, 120, 5), CW, CH))
        write.pgm16(seq / f"frame-{i:06d}.depth.pgm", write.ramp(1500 + 10 * i, DW, DH, step=257))
        write.matrix_txt(seq / f"frame-{i:06d}.pose.txt", write.pose(0.5 * i, 1.0, 0.2, yaw_deg=20 * i))
    if zipped:
        with zipfile.ZipFile(root / SCAN / "sequence.zip", "w") as z:
            for p in sorted(seq.iterdir()):
                z.write(p, f"sequence/{p.name}")
                p.unlink()
        seq.rmdir()
    return root / SCAN


MAPPING = (
    "Global ID,Label,NYU40 Mapping,NYU40 Label,Eigen13 Mapping,Eigen13 Label,RIO27 Mapping,RIO27 Label,RIO7 Mapping,RIO7 Label\n"
    "1,wall,1,wall,12,Wall,1,wall,1,wall\n5,chair,5,chair,4,Chair,4,chair,3,seating\n"
    "188,plant,40,otherprop,7,Objects,-,-,-,-\n300,cable,-,-,-,-,-,-,-,-\n"
)  # fmt: skip


def _mesh(scan_dir, root, write, with_nyu=True, with_global=True):
    xyz = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 1]], np.float32)
    vertex = {"x": ("float", xyz[:, 0]), "y": ("float", xyz[:, 1]), "z": ("float", xyz[:, 2]),
              "red": ("uchar", [1, 2, 3, 4]), "green": ("uchar", [0] * 4), "blue": ("uchar", [9] * 4),
              "objectId": ("ushort", [1, 2, 2, 3])}  # fmt: skip
    if with_global:
        vertex["globalId"] = ("ushort", [1, 5, 5, 300])
    if with_nyu:
        vertex["NYU40"] = ("uchar", [1, 5, 5, 0])
    vertex["Eigen13"], vertex["RIO27"] = ("uchar", [12, 4, 4, 0]), ("uchar", [1, 4, 4, 0])
    write.ply(scan_dir / "labels.instances.annotated.v2.ply", vertex, [[0, 1, 2], [1, 3, 2]], fmt="ascii")
    groups = [{"id": 1, "objectId": 1, "label": "wall", "segments": [1]},
              {"id": 2, "objectId": 2, "label": "chair", "segments": [2]},
              {"id": 3, "objectId": 3, "label": "plant", "segments": [3]}]  # fmt: skip
    (scan_dir / "semseg.v2.json").write_text(json.dumps({"scan_id": SCAN, "segGroups": groups}))
    (root / "3RScan.v2 Semantic Classes - Mapping.csv").write_text(MAPPING)
    return xyz


def test_frames_give_metric_depth_from_16bit_pgm_poses_and_info_cameras(tmp_path, write):
    _scan(tmp_path, write)
    seq = open_rscan(tmp_path, SCAN)
    assert (seq.dataset, len(seq), seq.depth_to_color, seq.has_poses) == ("rscan", 2, None, True)
    assert seq.color_camera.to_dict() == dict(width=CW, height=CH, fx=7.5, fy=7.25, cx=3.5, cy=2.5)
    assert seq.depth_camera.to_dict() == dict(width=DW, height=DH, fx=3.75, fy=3.5, cx=1.5, cy=1.25)
    np.testing.assert_allclose(seq.timestamps, [0, 1 / 30])
    f = seq[1]
    np.testing.assert_array_equal(f.depth, (write.ramp(1510, DW, DH, step=257) / 1000.0).astype(np.float32))
    np.testing.assert_allclose(f.pose, write.pose(0.5, 1.0, 0.2, yaw_deg=20), atol=1e-6)
    assert f.color.shape == (CH, CW, 3) and np.abs(f.color.astype(int) - (250, 120, 5)).max() <= 3


def test_released_sequence_zip_is_read_without_unpacking(tmp_path, write):
    _scan(tmp_path, write, zipped=True)
    seq = open_sequence("rscan", str(tmp_path), SCAN)
    np.testing.assert_array_equal(seq[0].depth, (write.ramp(1500, DW, DH, step=257) / 1000.0).astype(np.float32))
    np.testing.assert_allclose(seq[1].pose, write.pose(0.5, 1.0, 0.2, yaw_deg=20), atol=1e-6)
    assert "sequence.zip" in seq[0].source


def test_frames_are_returned_as_stored_unless_rotate_upright_which_keeps_the_geometry(tmp_path, write):
    _scan(tmp_path, write)
    stored, upright = open_rscan(tmp_path, SCAN)[1], open_rscan(tmp_path, SCAN, rotate_upright=True)
    f = upright[1]
    assert f.depth.shape == (DW, DH) and f.color.shape == (CW, CH, 3)  # 90 degrees: w and h swap
    cam = upright.depth_camera
    assert cam.to_dict() == dict(width=DH, height=DW, fx=3.5, fy=3.75, cx=DH - 1 - 1.25, cy=1.5)
    # Every depth pixel lands on the same world point through the stored and the upright camera.
    p_stored = transform(stored.pose, backproject(stored.depth, open_rscan(tmp_path, SCAN).depth_camera).reshape(-1, 3))
    p_upright = transform(f.pose, backproject(f.depth, cam).reshape(-1, 3)).reshape(DW, DH, 3)
    np.testing.assert_allclose(np.rot90(p_upright, 1).reshape(-1, 3), p_stored, atol=1e-5)
    np.testing.assert_allclose(f.depth[0, -1], stored.depth[0, 0])  # clockwise: top-left -> top-right


def test_ground_truth_mesh_has_nyu40_labels_and_object_ids(tmp_path, write):
    scan_dir = _scan(tmp_path, write)
    xyz = _mesh(scan_dir, tmp_path, write)
    gt = open_rscan(tmp_path, SCAN).ground_truth()
    np.testing.assert_array_equal(gt.vertices, xyz.astype(np.float64))
    np.testing.assert_array_equal(gt.faces, [[0, 1, 2], [1, 3, 2]])
    np.testing.assert_array_equal(gt.vertex_labels, [1, 5, 5, 0])
    np.testing.assert_array_equal(gt.vertex_instances, [1, 2, 2, 3])
    np.testing.assert_array_equal(gt.vertex_colors[:, 2], [9, 9, 9, 9])


def test_without_a_nyu40_property_global_ids_map_through_the_mapping_csv(tmp_path, write):
    scan_dir = _scan(tmp_path, write)
    _mesh(scan_dir, tmp_path, write, with_nyu=False)
    gt = open_rscan(tmp_path, SCAN).ground_truth()
    np.testing.assert_array_equal(gt.vertex_labels, [1, 5, 5, 0])  # cable has no NYU40 class ('-')


def test_without_global_ids_the_semseg_labels_map_through_the_mapping_csv(tmp_path, write):
    scan_dir = _scan(tmp_path, write)
    _mesh(scan_dir, tmp_path, write, with_nyu=False, with_global=False)
    gt = open_rscan(tmp_path, SCAN).ground_truth()
    np.testing.assert_array_equal(gt.vertex_labels, [1, 5, 5, 40])  # plant -> otherprop


def test_mapping_csv_is_read_by_position_skipping_its_header(tmp_path):
    (tmp_path / "m.csv").write_text(MAPPING)
    m = read_rscan_label_map(tmp_path / "m.csv")
    assert m.by_global_id == {1: 1, 5: 5, 188: 40, 300: 0} and m.by_name["plant"] == 40


def test_missing_depth_frame_names_the_file_and_frame_when_loaded(tmp_path, write):
    scan_dir = _scan(tmp_path, write)
    (scan_dir / "sequence" / "frame-000001.depth.pgm").unlink()
    seq = open_rscan(tmp_path, SCAN)
    with pytest.raises(FileNotFoundError, match=r"frame 1.*frame-000001\.depth\.pgm"):
        seq[1]


def test_info_sizes_that_do_not_match_the_images_are_rejected_at_open(tmp_path, write):
    scan_dir = _scan(tmp_path, write)
    (scan_dir / "sequence" / "_info.txt").write_text(_info(cw=960, ch=540).replace("3.5 0 0 7.25 2.5", "479.5 0 0 7.25 269.5"))
    with pytest.raises(ValueError, match=r"colour: image is 8x6 but the camera is 960x540"):
        open_rscan(tmp_path, SCAN)


def test_list_scenes_reads_split_files_or_scan_folders(tmp_path, write):
    _scan(tmp_path, write)
    assert list_scenes("rscan", str(tmp_path)) == [SCAN]
    (tmp_path / "validation_scans.txt").write_text(f"{SCAN}\nother\n")
    assert list_scenes("rscan", str(tmp_path), "val") == [SCAN, "other"]
