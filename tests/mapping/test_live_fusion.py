"""Fusion beside the tracker (tasks/mapping/live_fusion.py): the same volume as fusing after tracking."""

import multiprocessing
import os
import signal
import time

import numpy as np
import pytest

from tasks.geometry.camera import PinholeCamera
from tasks.mapping.live_fusion import LiveFusion, can_start_processes
from tasks.metrics.mesh import canonical_triangles
from tasks.mapping.tsdf_mesh import TSDFParams, fuse_tsdf
from tests.scenes import box_room_scene, orbit_poses, render_depth

CAM = PinholeCamera(160, 120, 131.25, 131.25, 79.5, 59.5)
PARAMS = TSDFParams(voxel_size=0.04)


@pytest.fixture(scope="module")
def frames():
    scene = box_room_scene()
    rng = np.random.default_rng(0)
    return [(T, rng.integers(0, 255, (120, 160, 3), dtype=np.uint8), render_depth(scene, CAM, T)) for T in orbit_poses(10)]


def sorted_triangles(mesh):
    """The mesh's triangles in an order fixed by their geometry: Open3D's threaded hash map lists
    the same surface in another vertex / face order from run to run."""
    return canonical_triangles(mesh.vertices, mesh.faces)[1]


def fuse_live(frames, mode, slots=2, skip=()):
    with LiveFusion(CAM, PARAMS, len(frames), mode, slots) as live:
        for i, (T, c, d) in enumerate(frames):
            live.submit(i, np.full((4, 4), np.nan) if i in skip else T, c, d)
        return live.finish()


@pytest.mark.parametrize("mode", ["process", "thread"])
def test_the_live_volume_is_the_volume_fused_after_tracking(frames, mode):
    res = fuse_live(frames, mode)
    ref = fuse_tsdf(frames, CAM, PARAMS)
    assert res.fusion.num_integrated == ref.num_integrated == len(frames)
    assert len(res.fusion.mesh.faces) == len(ref.mesh.faces) > 500
    np.testing.assert_array_equal(sorted_triangles(res.fusion.mesh), sorted_triangles(ref.mesh))
    colours = lambda m: np.sort(m.colors.view([("", np.uint8)] * 3).ravel())  # noqa: E731
    np.testing.assert_array_equal(colours(res.fusion.mesh), colours(ref.mesh))


def test_the_result_names_the_poses_it_fused_so_moved_poses_are_not_taken_for_it(frames):
    res = fuse_live(frames, "process", skip={3})
    poses = np.stack([T for T, _, _ in frames])
    assert res.fusion.num_integrated == len(frames) - 1
    assert np.isnan(res.poses[3]).all()
    with_3_unposed = poses.copy()
    with_3_unposed[3] = np.nan
    assert res.matches(with_3_unposed, PARAMS)
    assert not res.matches(poses, PARAMS)  # frame 3 has a pose now that the volume never saw
    moved = with_3_unposed.copy()
    moved[5, 0, 3] += 1e-9  # e.g. loop closure moved a frame after it was fused
    assert not res.matches(moved, PARAMS)
    assert not res.matches(with_3_unposed, TSDFParams(voxel_size=0.02))


def test_a_failing_fusion_is_an_error_at_the_tracker_not_a_hang(frames):
    bad = TSDFParams(voxel_size=0.04, depth_max=-1.0)  # nothing is fused: meshing an empty volume fails
    with LiveFusion(CAM, bad, 2, "process", 1) as live:
        live.submit(0, frames[0][0], frames[0][1], frames[0][2])
        with pytest.raises(RuntimeError, match="fusion process failed"):
            live.finish()


def test_leaving_without_finish_stops_the_child_and_frees_the_shared_memory(frames):
    with pytest.raises(KeyboardInterrupt):
        with LiveFusion(CAM, PARAMS, len(frames), "process", 2) as live:
            live.submit(0, *[frames[0][k] for k in (0, 1, 2)])
            names = [m.name for m in live._shms]
            child = live._child
            raise KeyboardInterrupt
    child.join(timeout=10)
    assert not child.is_alive()
    for name in names:
        assert not os.path.exists(f"/dev/shm/{name.lstrip('/')}")


def _run_and_get_killed(q):
    """A 'run' that starts a live fusion, reports its child's pid, then waits to be SIGKILLed."""
    cam = PinholeCamera(160, 120, 131.25, 131.25, 79.5, 59.5)
    live = LiveFusion(cam, TSDFParams(voxel_size=0.04), 4, "process", 1)
    q.put(live._child.pid)
    time.sleep(120)


def test_a_killed_run_leaves_no_fusion_process_behind():
    ctx = multiprocessing.get_context("spawn")
    q = ctx.Queue()
    run = ctx.Process(target=_run_and_get_killed, args=(q,))
    run.start()
    child_pid = q.get(timeout=60)
    os.kill(run.pid, signal.SIGKILL)
    run.join()
    deadline = time.time() + 20
    while time.time() < deadline and _alive(child_pid):
        time.sleep(0.2)
    assert not _alive(child_pid), "the fusion child outlived its killed parent"


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def test_daemonic_workers_cannot_start_a_child_so_the_flow_falls_back_to_a_thread():
    assert can_start_processes()
    ctx = multiprocessing.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_report_can_start, args=(q,), daemon=True)
    p.start()
    assert q.get(timeout=60) is False
    p.join()


def _report_can_start(q):
    q.put(can_start_processes())
