"""The reconstruct_scene flow: caching across runs, selective recomputation, outputs."""

import json
import os

import numpy as np

from flows.reconstruct import reconstruct, reconstruct_scene_flow
from flows.store import ArtifactStore


def _digests(metrics):
    return {k: v["uri"] for k, v in metrics["steps"].items()}


def test_second_identical_run_computes_nothing_and_reproduces_the_artifacts(prefect_server, small_cfg, tmp_path):
    from omegaconf import OmegaConf

    cfg = small_cfg()
    flow = reconstruct_scene_flow()
    first = flow(OmegaConf.to_container(cfg, resolve=True), str(tmp_path / "run1"))
    second = flow(OmegaConf.to_container(cfg, resolve=True), str(tmp_path / "run2"))
    assert not any(s["cached"] for s in first["steps"].values())
    assert all(s["cached"] for s in second["steps"].values())
    assert _digests(first) == _digests(second)
    for k in ("ate_rmse_m", "recon_accuracy_m", "num_keyframes", "mesh_vertices"):
        assert first[k] == second[k]
    for name in ("mesh.ply", "trajectory.txt", "metrics.json"):
        assert os.path.getsize(tmp_path / "run2" / name) > 0


def test_changing_the_voxel_size_recomputes_tsdf_and_score_but_not_the_poses(small_cfg, tmp_path):
    a = reconstruct(small_cfg(), str(tmp_path / "a")).metrics
    b = reconstruct(small_cfg("tsdf.voxel_size=0.04"), str(tmp_path / "b")).metrics
    assert {k: v["cached"] for k, v in b["steps"].items()} == {
        "frames": True, "poses": True, "tsdf": False, "score": False, "segment": True, "masks": True, "mask_score": True,
        "labels": False, "mask_agreement": False,
    }  # fmt: skip
    assert a["steps"]["poses"]["uri"] == b["steps"]["poses"]["uri"]
    assert a["tracking_compile_seconds"] >= 0  # numba's compile or cache load, apart from the tracking fps
    assert a["steps"]["tsdf"]["uri"] != b["steps"]["tsdf"]["uri"]
    assert b["mesh_vertices"] < a["mesh_vertices"]


def test_metrics_json_holds_the_documented_keys(small_cfg, tmp_path):
    m = reconstruct(small_cfg(), str(tmp_path / "run")).metrics
    on_disk = json.loads((tmp_path / "run" / "metrics.json").read_text())
    for key in ("num_frames", "num_keyframes", "skipped_frames", "tracking_lost_frames", "ate_rmse_m",
                "rpe_trans_rmse_m", "recon_accuracy_m", "recon_completeness_m", "recon_fscore",
                "timings_s", "fps", "provenance"):  # fmt: skip
        assert key in on_disk, key
    assert on_disk["num_frames"] == 16
    assert set(on_disk["fps"]) == {"tracking", "tsdf", "tracking_and_tsdf"}
    assert 0 < on_disk["fps"]["tracking_and_tsdf"] < on_disk["fps"]["tracking"]
    assert on_disk["provenance"]["config"]["tsdf"]["voxel_size"] == 0.02
    assert on_disk["provenance"]["packages"]["open3d-cpu"] == "0.19.0"
    assert m["ate_rmse_m"] < 0.05  # a short, smooth synthetic path


def test_the_labelled_mesh_is_written_in_scannet_formats_and_scored(small_cfg, tmp_path):
    m = reconstruct(small_cfg(), str(tmp_path / "run")).metrics
    labels = (tmp_path / "run" / "labels.txt").read_text().split()
    assert len(labels) == m["mesh_vertices"] and all(0 <= int(x) <= 40 for x in labels)
    assert (tmp_path / "run" / "semantic_mesh.ply").stat().st_size > 0
    assert json.loads((tmp_path / "run" / "instances.json").read_text())["instances"] is not None
    for key in ("labelfusion_miou", "labelfusion_macc", "labelfusion_miou_reconstructed"):
        assert 0 <= m[key] <= 1, key


def test_the_trajectory_is_written_in_tum_format(small_cfg, tmp_path):
    from tasks.io.trajectory import read_tum_trajectory

    reconstruct(small_cfg(), str(tmp_path / "run"))
    stamps, poses = read_tum_trajectory(tmp_path / "run" / "trajectory.txt")
    assert len(stamps) == 16
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-6)  # the tracker's world = first frame


def test_the_store_lists_what_the_run_produced(small_cfg, tmp_path):
    cfg = small_cfg()
    reconstruct(cfg, str(tmp_path / "run"))
    store = ArtifactStore(cfg.paths.store)
    steps = ["frames", "poses", "tsdf", "score", "segment", "masks", "mask_score", "labels", "mask_agreement"]
    assert [r.step for r in store.list(dataset="synthetic", scene="room0000")] == sorted(steps)


def test_a_mask_threshold_sweep_recomputes_only_the_masks_and_their_scores(small_cfg, tmp_path):
    kf = ["keyframes=every_n", "keyframes.every_n=4"]
    a = reconstruct(small_cfg(*kf), str(tmp_path / "a")).metrics
    b = reconstruct(small_cfg(*kf, "masks.t_iou=0.3"), str(tmp_path / "b")).metrics
    computed = {k for k, v in b["steps"].items() if not v["cached"]}
    # mask_score is reused too when the new masks come out byte-identical (content digests)
    assert "masks" in computed and computed <= {"masks", "mask_score", "labels", "mask_agreement"}
    assert b["mask_keyframes"] == 4
    for key in ("mask_miou_raw", "mask_miou_filtered", "mask_miou_consistent", "mask_coverage_consistent"):
        assert 0 <= b[key] <= 1
    assert a["mask_miou_raw"] == b["mask_miou_raw"]


def test_without_2d_labels_or_with_segmenter_none_the_semantic_steps_do_not_run(small_cfg, tmp_path):
    from flows.pipeline import plan

    m = reconstruct(small_cfg("segmenter=none"), str(tmp_path / "a")).metrics
    assert "masks" not in m["steps"]
    assert m["skipped_steps"]["segment, masks, labels, mask_agreement"] == "segmenter=none"

    class UnlabelledFrames(dict):  # a frames artifact without 2D labels or a labelled GT mesh
        attrs = {"has_labels": False}

    cfg = small_cfg()  # segmenter=simulated, built from 2D labels
    assert plan(cfg).names[-1] == "mask_agreement"  # before the frames are read: they may have labels
    unlabelled = plan(cfg, UnlabelledFrames())
    assert unlabelled.names == ("frames", "poses", "tsdf", "score")
    assert "segmenter=simulated is built from 2D labels" in unlabelled.skipped["segment, masks, labels, mask_agreement"]


def test_the_open3d_odometry_tracker_runs_in_the_flow_under_its_own_key(small_cfg, tmp_path):
    m = reconstruct(small_cfg(), str(tmp_path / "run")).metrics
    odo = reconstruct(small_cfg("tracker=rgbd_odometry", "tracker.odometry.scale=1.0"), str(tmp_path / "odo")).metrics
    assert odo["tracked_frames"] == 16 and odo["ate_rmse_m"] < 0.02
    assert m["steps"]["poses"]["key"] != odo["steps"]["poses"]["key"]
