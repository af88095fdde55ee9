"""Every option checked before the first step (flows/validation.py, flows/config_checks.py): an
unknown key is refused with its closest known keys, a value out of range or a missing file is
refused naming the option, and ``semrecon`` exits non-zero with a short message before any work."""

import os
import subprocess
import sys

import cv2
import numpy as np
import pytest

from flows.config import CONF_DIR, ROOT, compose
from flows.validation import ConfigError, config_problems, validate
from tasks.geometry.camera import PinholeCamera
from tests.scenes import box_room_scene, orbit_poses, render_depth


def problems(*overrides, config_name="config"):
    return config_problems(compose(list(overrides), config_name=config_name), config_name, overrides)


def _options(group):
    return sorted(f[:-5] for f in os.listdir(os.path.join(CONF_DIR, group)) if f.endswith(".yaml"))


@pytest.fixture(scope="module")
def a_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("files") / "model.onnx"
    path.write_bytes(b"not read by the checks")
    return str(path)


# -- what ships is accepted -------------------------------------------------------------------------
@pytest.mark.parametrize("group", ["tracker", "segmenter", "masks", "keyframes", "experiment"])
def test_every_shipped_option_of_a_group_validates(group, a_file):
    needs = {"tracker=file": [f"tracker.path={a_file}"], "segmenter=model": [f"segmenter.path={a_file}"]}
    for option in _options(group):
        choice = f"{group}={option}"
        assert problems(choice, *needs.get(choice, [])) == [], choice


@pytest.mark.parametrize("config_name", ["config", "score", "train", "batch"])
def test_every_command_s_default_config_validates(config_name):
    assert problems(config_name=config_name) == []


def test_the_real_datasets_validate_with_a_root(tmp_path):
    for option in [o for o in _options("dataset") if o != "synthetic"]:
        assert problems(f"dataset={option}", f"dataset.root={tmp_path}") == [], option


def test_a_dataclass_field_the_yaml_does_not_list_is_accepted():
    # tracker.icp knows every field of ICPParams (one source of truth: the dataclass)
    assert problems("+tracker.icp.min_normal_cos=0.7", "+dataset.scene=kitchen") == []


# -- unknown keys ----------------------------------------------------------------------------------
def test_an_unknown_key_is_refused_with_the_closest_known_key():
    assert problems("+tsdf.voxelsize=0.05") == ["tsdf.voxelsize: unknown option; did you mean tsdf.voxel_size?"]
    assert problems("+scoring.treshold_m=0.1", config_name="score") == [
        "scoring.treshold_m: unknown option; did you mean scoring.threshold_m?"]
    [nested] = problems("+tracker.icp.huber=0.02")
    assert nested.startswith("tracker.icp.huber: unknown option") and "tracker.icp.huber_m" in nested


def test_a_key_in_the_wrong_group_points_to_the_right_one():
    [p] = problems("+tsdf.t_iou=0.3")
    assert "masks.t_iou" in p


def test_a_key_of_another_tracker_is_unknown_to_this_one():
    [p] = problems("tracker=rgbd_odometry", "+tracker.odometry.huber_m=0.01")
    assert p.startswith("tracker.odometry.huber_m: unknown option")


# -- ranges, required values, files ----------------------------------------------------------------
def test_values_out_of_range_name_the_option():
    assert problems("masks.t_iou=2") == ["masks.t_iou=2: must be in [0, 1)"]
    assert problems("tsdf.voxel_size=-0.02") == ["tsdf.voxel_size=-0.02: must be a positive number"]
    assert problems("keyframes.mode=sometimes") == ["keyframes.mode='sometimes': must be one of motion, every_n"]
    assert problems("network.view_selection=best") == [
        "network.view_selection='best': must be one of spread, coverage"]
    assert problems("network.classes=some") == ["network.classes='some': must be one of all, views"]
    assert problems("tsdf.voxel_size=abc")[0].startswith("tsdf.voxel_size='abc'")
    assert problems("tracker=rgbd_odometry", "tracker.odometry.num_threads=-1")[0].startswith("tracker.odometry.num_threads=-1")


def test_the_dataclasses_own_checks_run_up_front_and_name_the_group():
    [p] = problems("tracker.icp.pyramid_levels=3")  # iterations etc. still list 4 levels
    assert p.startswith("tracker:") and "tracker.icp.iterations" in p


def test_a_model_segmenter_needs_an_existing_file():
    [missing] = problems("segmenter=model")
    assert missing.startswith("segmenter.path is required")
    assert problems("segmenter=model", "segmenter.path=/no/such/model.onnx") == [
        "segmenter.path=/no/such/model.onnx: no such file"]


def test_every_problem_is_listed_at_once():
    with pytest.raises(ConfigError) as e:
        validate(compose(["+tsdf.voxelsize=0.05", "masks.t_iou=2"]), "config", ["+tsdf.voxelsize=0.05", "masks.t_iou=2"])
    assert len(e.value.problems) == 2
    assert e.value.report("run").startswith("semrecon run: 2 options to fix")


def test_a_scene_override_of_a_batch_is_checked_too():
    o = ['+batch.scene_overrides.room0001=["tsdf.voxelsiz=0.1"]']
    with pytest.raises(ConfigError) as e:
        validate(compose(o, config_name="batch"), "batch", o)
    [p] = e.value.problems
    assert p.startswith("batch.scene_overrides.room0001: tsdf.voxelsiz: unknown option") and "tsdf.voxel_size" in p


# -- depth scale -------------------------------------------------------------------------------------
CAM = PinholeCamera(80, 60, 65.625, 65.625, 39.5, 29.5)


def _redwood_in_millimetres(root):
    (root / "image").mkdir(parents=True)
    (root / "depth").mkdir()
    for i, pose in enumerate(orbit_poses(4, radius=1.5)):  # depths 0.3-2 m
        cv2.imwrite(str(root / "image" / f"{i:05d}.jpg"), np.full((CAM.height, CAM.width, 3), 80, np.uint8))
        depth = render_depth(box_room_scene(), CAM, pose)
        cv2.imwrite(str(root / "depth" / f"{i:05d}.png"), np.round(depth * 1000).astype(np.uint16))
    return ["dataset=redwood", f"dataset.root={root}", f"dataset.intrinsics={{fx:{CAM.fx},fy:{CAM.fy},cx:{CAM.cx},cy:{CAM.cy}}}"]


def test_a_depth_scale_that_puts_every_depth_out_of_range_is_refused_with_the_observed_range(tmp_path):
    dataset = _redwood_in_millimetres(tmp_path / "scene")
    [p] = problems(*dataset, "dataset.depth_scale=1.0")
    assert p.startswith("dataset.depth_scale=1.0: the depths read from frames 0, 2, 3 lie in [")
    assert "outside [0.1, 5] m (tracker.icp.depth_min_m / depth_max_m)" in p
    assert "dataset.depth_scale=1000" in p
    assert problems(*dataset, "dataset.depth_scale=1000") == []
    assert problems(*dataset) == []


# -- the command line -------------------------------------------------------------------------------
def semrecon_fails(*args):
    out = subprocess.run([sys.executable, "-m", "flows.cli", *args], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 2, out.stdout + out.stderr
    assert "Traceback" not in out.stdout + out.stderr
    return out.stderr


def test_semrecon_run_refuses_an_unknown_key_before_any_work(tmp_path):
    err = semrecon_fails("run", "+tsdf.voxelsize=0.05", "tsdf.voxel_size=-0.02", "segmenter=model",
                         f"paths.store={tmp_path / 'store'}", f"paths.outputs={tmp_path / 'out'}", "runner.orchestrator=none")
    assert "tsdf.voxelsize: unknown option; did you mean tsdf.voxel_size?" in err
    assert "tsdf.voxel_size=-0.02: must be a positive number" in err
    assert "segmenter.path is required" in err
    assert not (tmp_path / "store").exists()  # no step ran


def test_semrecon_score_batch_and_train_refuse_before_any_work(tmp_path):
    common = [f"paths.store={tmp_path / 'store'}", f"paths.outputs={tmp_path / 'out'}"]
    assert "did you mean scoring.threshold_m?" in semrecon_fails("score", "+scoring.treshold_m=0.1", "mesh=x.ply", *common)
    assert "masks.t_iou=2: must be in [0, 1)" in semrecon_fails("batch", "masks.t_iou=2", "runner.orchestrator=none", *common)
    assert "tsdf.voxel_size=-0.02" in semrecon_fails("train", "tsdf.voxel_size=-0.02", *common)
    assert not (tmp_path / "store").exists()


# -- sweeps ----------------------------------------------------------------------------------------
def test_every_member_of_a_sweep_is_checked_and_a_problem_of_all_is_listed_once():
    from flows.validation import sweep_problems

    assert sweep_problems("config", ["+sweep=mask_thresholds"]) == []  # 12 members from the sweep's config
    assert sweep_problems("config", ["+sweep=mask_thresholds", "masks.t_p2=3"]) == ["masks.t_p2=3: must be in [0, 1]"]
    assert sweep_problems("config", ["masks.t_iou=0.3,5", "tsdf.voxel_size=0.04"]) == [
        "[masks.t_iou=5] masks.t_iou=5: must be in [0, 1)"]


def test_semrecon_run_m_refuses_a_bad_last_member_before_the_first_runs(tmp_path):
    err = semrecon_fails("run", "-m", "tsdf.voxel_size=0.04,-0.02", f"paths.store={tmp_path / 'store'}",
                         f"paths.outputs={tmp_path / 'out'}", "runner.orchestrator=none")
    assert "[tsdf.voxel_size=-0.02] tsdf.voxel_size=-0.02: must be a positive number" in err
    assert not (tmp_path / "store").exists()
