"""``semrecon score gt_mesh=``: a ground-truth mesh for the reconstruction scores of any dataset,
here a Redwood folder (which ships none) written from the SMALL synthetic room."""

import json

import cv2
import numpy as np
import pytest

from flows import datasets
from flows.config import compose
from flows.score_external import score_external
from tasks.io.trajectory import write_redwood_log
from tests.flows.conftest import SMALL


def _write_mesh(path, vertices, faces):
    import open3d as o3d

    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(faces))
    assert o3d.io.write_triangle_mesh(str(path), m)
    return path


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    """A Redwood folder (image/, depth/ in mm, trajectory.log, Open3D camera JSON) of the SMALL
    room's frames, and the room's mesh as PLY files: as it is and moved 5 cm along x."""
    tmp = tmp_path_factory.mktemp("redwood")
    seq = datasets.open_dataset_sequence(compose(SMALL).dataset)
    d = tmp / "room"
    (d / "image").mkdir(parents=True)
    (d / "depth").mkdir()
    for f in seq:
        assert cv2.imwrite(str(d / "image" / f"{f.index:06d}.png"), f.color[:, :, ::-1])
        assert cv2.imwrite(str(d / "depth" / f"{f.index:06d}.png"), np.round(f.depth * 1000).astype(np.uint16))
    write_redwood_log(d / "trajectory.log", np.stack([f.pose for f in seq]))
    cam = seq.depth_camera
    (d / "camera.json").write_text(json.dumps({"width": cam.width, "height": cam.height,
                                               "intrinsic_matrix": cam.K.T.ravel().tolist()}))
    gt = seq.ground_truth()
    moved = gt.vertices + [0.05, 0.0, 0.0]
    return tmp, _write_mesh(tmp / "gt.ply", gt.vertices, gt.faces), _write_mesh(tmp / "moved.ply", moved, gt.faces)


def _score(tmp, *overrides):
    cfg = compose(["dataset=redwood", f"dataset.root={tmp / 'room'}", "runner.progress=false",
                   "scoring.gt_density_per_m2=400", "scoring.visibility_frame_stride=4",
                   f"paths.store={tmp / 'store'}", *overrides], config_name="score")
    return score_external(cfg, str(tmp / "scored"))


def test_gt_mesh_gives_a_dataset_without_one_its_reconstruction_scores(room):
    tmp, gt, moved = room
    assert "recon_accuracy_m" not in _score(tmp, f"mesh={gt}")  # redwood has no ground-truth mesh
    same = _score(tmp, f"mesh={gt}", f"gt_mesh={gt}")
    assert same["recon_accuracy_m"] < 2e-3 and same["recon_fscore"] > 0.95
    assert same["gt_mesh"] == str(gt) and json.load(open(tmp / "scored" / "metrics.json"))["gt_mesh"] == str(gt)
    off = _score(tmp, f"mesh={gt}", f"gt_mesh={moved}")  # the scores are against gt_mesh's surface
    assert off["recon_accuracy_m"] > 5 * max(same["recon_accuracy_m"], 1e-3)


def test_gt_mesh_errors_name_the_option(room, tmp_path):
    tmp, gt, _ = room
    with pytest.raises(FileNotFoundError, match=r"gt_mesh=.*nowhere\.ply: no such file"):
        _score(tmp, f"mesh={gt}", f"gt_mesh={tmp_path / 'nowhere.ply'}")
    with pytest.raises(ValueError, match=r"gt_mesh=.*give mesh="):
        _score(tmp, f"gt_mesh={gt}", f"trajectory={tmp / 'room' / 'trajectory.log'}")
