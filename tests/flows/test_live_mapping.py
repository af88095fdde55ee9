"""Tracking and mapping concurrently in the flow (runner.live_mapping): the pose step fuses the
TSDF while it tracks, the tsdf step adopts that volume only when it is the fusion of the committed
poses, and the artifacts are those of the one-after-the-other run."""

import numpy as np
import pytest
import zarr
from omegaconf import OmegaConf

from flows.config import compose
from flows.reconstruct import reconstruct, reconstruct_scene_flow
from tasks.metrics.mesh import canonical_triangles
from tests.flows.conftest import SMALL


def run(tmp_path, name, *overrides):
    cfg = compose([*SMALL, f"paths.store={tmp_path / name / 'store'}", f"paths.outputs={tmp_path / name}",
                   "segmenter=none", *overrides])  # fmt: skip
    return reconstruct(cfg, str(tmp_path / name / "run")).metrics


def timings(metrics, step):
    return dict(zarr.open_group(metrics["steps"][step]["uri"], mode="r").attrs["timings"])


def surface(metrics):
    g = zarr.open_group(metrics["steps"]["tsdf"]["uri"], mode="r")
    return canonical_triangles(g["vertices"][:], g["faces"][:])[1]


@pytest.mark.parametrize("mode", ["process", "thread"])
def test_the_tsdf_fused_while_tracking_is_the_tsdf_fused_after_it(tmp_path, mode):
    live = run(tmp_path, "live", f"runner.live_mapping={mode}")
    after = run(tmp_path, "after", "runner.live_mapping=off")
    assert timings(live, "poses")["live_mapping"] == mode
    assert timings(live, "tsdf")["live_mapping"] == mode
    assert "live_mapping" not in timings(after, "tsdf")
    assert live["steps"]["poses"]["key"] == after["steps"]["poses"]["key"]
    np.testing.assert_array_equal(surface(live), surface(after))
    for k in ("ate_rmse_m", "recon_accuracy_m", "recon_completeness_m", "mesh_vertices"):
        assert live[k] == after[k], k


def test_auto_fuses_short_sequences_in_a_thread_and_long_ones_in_a_child(tmp_path):
    from flows.geometry_steps import live_mapping_mode
    from flows.steps import SceneContext
    from tasks.tracking.icp_params import ICPParams

    ctx = SceneContext(None, "synthetic", "x", compose([*SMALL, "runner.live_mapping=auto"]), progress=False)
    assert live_mapping_mode(ctx, 16, ICPParams()) == "thread"  # a child's ~3 s start-up would cost more
    assert live_mapping_mode(ctx, 300, ICPParams()) == "process"
    ctx.cfg.runner.live_mapping = "off"
    assert live_mapping_mode(ctx, 1000, ICPParams()) is None
    ctx.cfg.runner.live_mapping = "sometimes"
    with pytest.raises(ValueError, match="runner.live_mapping must be"):
        live_mapping_mode(ctx, 16, ICPParams())


def test_with_loop_closure_the_tsdf_is_fused_after_tracking(tmp_path):
    closed = run(tmp_path, "closed", "runner.live_mapping=process", "tracker.icp.loop_closure.enabled=true")
    assert "live_mapping" not in timings(closed, "poses")  # loop closure moves poses after the last frame
    assert "live_mapping" not in timings(closed, "tsdf") and closed["mesh_vertices"] > 1000


class _Writer:  # what compute_tsdf writes, kept in memory
    def __init__(self):
        self.arrays, self.attrs, self.timings = {}, {}, {}

    def put(self, name, data):
        self.arrays[name] = data


def test_a_live_volume_is_used_only_for_its_own_tsdf_settings_and_poses(tmp_path):
    """A real live volume (LiveFusion over the run's frames and poses) is adopted by the tsdf step
    for those poses and settings, and fused again for other TSDF settings or other poses."""
    from flows.artifacts import read_camera
    from flows.geometry_steps import compute_tsdf
    from flows.steps import SceneContext
    from flows.store import ArtifactStore
    from tasks.mapping.live_fusion import LiveFusion
    from tasks.mapping.tsdf_mesh import TSDFParams

    m = run(tmp_path, "a", "runner.live_mapping=off")
    fr = zarr.open_group(m["steps"]["frames"]["uri"], mode="r")
    poses = zarr.open_group(m["steps"]["poses"]["uri"], mode="r")["poses"][:]

    def tsdf_step(live, step_poses, *overrides):
        cfg = compose([*SMALL, f"paths.store={tmp_path / 'a' / 'store'}", *overrides])
        ctx = SceneContext(ArtifactStore(cfg.paths.store), "synthetic", "x", cfg, progress=False)
        ctx.pending["tsdf"] = live
        w = _Writer()
        compute_tsdf(ctx, {"frames": fr, "poses": {"poses": step_poses}}, w)
        assert "tsdf" not in ctx.pending  # taken or dropped, never left for a later step
        return w

    params = TSDFParams(**OmegaConf.to_container(compose(SMALL).tsdf))
    with LiveFusion(read_camera(fr), params, len(poses), "thread") as fusion:
        for i, pose in enumerate(poses):
            fusion.submit(i, pose, fr["color"][i], fr["depth"][i])
        live = fusion.finish()

    same = tsdf_step(live, poses)
    assert same.timings["live_mapping"] == "thread" and len(same.arrays["vertices"]) == m["mesh_vertices"]
    coarser = tsdf_step(live, poses, "tsdf.voxel_size=0.04")
    assert "live_mapping" not in coarser.timings and 0 < len(coarser.arrays["vertices"]) < m["mesh_vertices"]
    moved = poses.copy()
    moved[len(moved) // 2, :3, 3] += 0.05  # one pose other than the one the volume was fused with
    other = tsdf_step(live, moved)
    assert "live_mapping" not in other.timings and len(other.arrays["vertices"]) > 0


def test_under_prefect_the_tsdf_task_gets_the_pose_task_s_live_volume(prefect_server, small_cfg, tmp_path):
    cfg = small_cfg("runner.live_mapping=thread", "segmenter=none")
    m = reconstruct_scene_flow()(OmegaConf.to_container(cfg, resolve=True), str(tmp_path / "run"))
    assert timings(m, "tsdf")["live_mapping"] == "thread"
    assert m["fps"]["tsdf"] > 0 and m["mesh_vertices"] > 1000
