"""The semantic half on frames without 2D labels, as real RGB-D sequences are: with the ``model``
segmenter every semantic and network step runs through ``decode``; the steps that need ground
truth are not run, and the run says which and why, one line each."""

import os

import cv2
import numpy as np
import pytest

from flows.reconstruct import reconstruct, summary_lines
from tasks.io.trajectory import write_redwood_log
from tasks.synthetic import SyntheticConfig, open_synthetic_sequence
from tests.segmentation.test_segmenter_model import _tiny_yolo_seg

SHARED_LIVINGROOM = os.path.join(os.path.dirname(__file__), "..", "..", "..", "shared", "data", "augmented_icl_livingroom1",
                                 "clean_211frames")  # fmt: skip
RUN_STEPS = ("frames", "poses", "tsdf", "score", "segment", "masks", "labels", "mask_agreement",
             "net_inputs", "pyramid", "projection", "dot", "decode")  # fmt: skip
OUTPUTS = ("mesh.ply", "semantic_mesh.ply", "labels.txt", "semantic_mesh_labelfusion.ply", "labels_labelfusion.txt",
           "instances.json", "metrics.json", "report.html")  # fmt: skip


def write_redwood_folder(root, num_frames=10):
    """A synthetic room written in the Redwood layout: colour, millimetre depth and a trajectory,
    and nothing else (no labels, no mesh), as a real capture gives."""
    seq = open_synthetic_sequence(SyntheticConfig(seed=1, num_frames=num_frames, width=160, height=120))
    (root / "image").mkdir(parents=True)
    (root / "depth").mkdir()
    for i, f in enumerate(seq):
        cv2.imwrite(str(root / "image" / f"{i:05d}.jpg"), cv2.cvtColor(f.color, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(root / "depth" / f"{i:05d}.png"), np.round(np.nan_to_num(f.depth) * 1000).astype(np.uint16))
    write_redwood_log(root / "trajectory.log", np.stack([f.pose for f in seq]))
    c = seq.depth_camera
    return root, f"{{fx:{c.fx},fy:{c.fy},cx:{c.cx},cy:{c.cy}}}"


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    return _tiny_yolo_seg(tmp_path_factory.mktemp("model") / "tiny-seg.onnx")


def _model_run(small_cfg, tmp_path, tiny_model, *overrides):
    cfg = small_cfg("segmenter=model", f"segmenter.path={tiny_model}", "segmenter.input_size=160", "runner.orchestrator=none",
                    "network.checkpoint=${semrecon_root:}/checkpoints/synthetic_small.pt", *overrides)  # fmt: skip
    return reconstruct(cfg, str(tmp_path / "out"))


def test_the_model_segmenter_runs_every_semantic_step_on_a_sequence_without_2d_labels(small_cfg, tmp_path, tiny_model):
    root, intrinsics = write_redwood_folder(tmp_path / "capture")
    res = _model_run(small_cfg, tmp_path, tiny_model, "dataset=redwood", f"dataset.root={root}",
                     f"+dataset.intrinsics={intrinsics}", "tracker=groundtruth", "tsdf.voxel_size=0.05")  # fmt: skip
    m = res.metrics
    assert list(m["steps"]) == list(RUN_STEPS)
    for name in OUTPUTS:
        assert os.path.getsize(tmp_path / "out" / name) > 0, name
    assert set(m["skipped_steps"]) == {"mask_score", "net_score"}
    assert "no 2D labels" in m["skipped_steps"]["mask_score"] and "ground-truth mesh" in m["skipped_steps"]["net_score"]
    lines = summary_lines(m, str(tmp_path / "out"))
    assert sum(line.startswith("not run: ") for line in lines) == 2
    assert m["network"] == "small-fine-pts" and 0.0 <= m["network_labelled_vertex_share"] <= 1.0
    for source in ("raw", "filtered", "consistent"):  # the ground-truth-free consistency is reported
        assert f"mask_agreement_{source}" in m and f"mask_agreement_coverage_{source}" in m
    assert "miou" not in m and "mask_miou_raw" not in m  # nothing to score against


def test_a_segmenter_built_from_labels_says_why_it_cannot_run_without_them(small_cfg, tmp_path):
    root, intrinsics = write_redwood_folder(tmp_path / "capture", num_frames=6)
    cfg = small_cfg("dataset=redwood", f"dataset.root={root}", f"+dataset.intrinsics={intrinsics}", "tracker=groundtruth",
                    "tsdf.voxel_size=0.05", "segmenter=simulated", "runner.orchestrator=none")  # fmt: skip
    m = reconstruct(cfg, str(tmp_path / "out")).metrics
    assert list(m["steps"]) == ["frames", "poses", "tsdf", "score"]
    why = m["skipped_steps"]["segment, masks, labels, mask_agreement"]
    assert "segmenter=simulated" in why and "segmenter=model" in why


@pytest.mark.skipif(not os.path.isdir(SHARED_LIVINGROOM), reason="../shared/data (livingroom1) is not present")
def test_the_semantic_steps_run_on_the_real_livingroom1_frames(small_cfg, tmp_path, tiny_model):
    res = _model_run(small_cfg, tmp_path, tiny_model, "dataset=redwood", f"dataset.root={SHARED_LIVINGROOM}",
                     "dataset.stride=10", "dataset.max_frames=12")  # fmt: skip
    m = res.metrics
    assert list(m["steps"]) == list(RUN_STEPS) and set(m["skipped_steps"]) == {"mask_score", "net_score"}
    for name in OUTPUTS:
        assert os.path.getsize(tmp_path / "out" / name) > 0, name
