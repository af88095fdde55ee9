"""The pose step's timings: numba's compile (or cache load) before the timed loop, reported apart
(``compile_seconds``), so ``fps`` is the tracking rate alone (issue 13, item 9)."""

from flows import datasets
from flows.pipeline import GEOMETRY
from flows.steps import SceneContext, run_step
from flows.store import ArtifactStore

STEPS = {s.name: s for s in GEOMETRY.steps}


def _pose_timings(cfg):
    ctx = SceneContext(store=ArtifactStore(cfg.paths.store), dataset=str(cfg.dataset.name), scene=datasets.scene_id(cfg.dataset), cfg=cfg,
                       progress=False)  # fmt: skip
    frames = run_step(STEPS["frames"], ctx, {})
    poses = run_step(STEPS["poses"], ctx, {"frames": frames.ref})
    return ctx.store.open(poses.ref).attrs["timings"]


def test_icp_pose_step_reports_compile_time_apart(small_cfg):
    t = _pose_timings(small_cfg("runner.orchestrator=none", "runner.live_mapping=off"))
    assert t["compile_seconds"] > 0
    assert t["fps"] == 16 / t["tracking_seconds"]
    assert sum(t["frame_seconds"]) <= t["tracking_seconds"]


def test_pose_step_without_numba_has_no_compile_time(small_cfg):
    t = _pose_timings(small_cfg("runner.orchestrator=none", "tracker=groundtruth"))
    assert "compile_seconds" not in t
