"""The ICP tracker's poses on fixed sequences, to show that a change of code leaves them as they were.

    .venv/bin/python benchmarks/tracker_poses.py save CHECKOUT OUT.npz   # the tracker of that checkout
    .venv/bin/python benchmarks/tracker_poses.py compare A.npz B.npz      # bit for bit

``save`` imports ``tasks`` from CHECKOUT (this tree, or e.g. ``git worktree add /tmp/old fe06206``;
both the layout with ``tasks/tracking/icp_params.py`` and the one before it) and runs ``track_icp``
on: 60 frames of the synthetic default room of ``benchmarks/tracking.py`` (640x480) with 7
settings (the default, photometric 3e-3, Manhattan prior 0.01, planes 0.01, loop closure, the v4
default, eager ORB with a keyframe cap of 3), the 24-frame box room of ``tests/scenes.py``
(320x240) with the same 7, 60 frames of the fast room (default, photometric) and the fast orbit
around the sphere of the tracker's tests (relocalisation). It stores poses, lost flags, fitness
and notes (the notes carry the loop-closure time, which may differ between runs). The kernels
are deterministic (docs/decisions.md: parallel kernels without fast-math), so a change that
keeps the arithmetic gives the same bytes.
"""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import numpy as np


def save(checkout: Path, out: Path) -> None:
    sys.path.insert(0, str(checkout / "benchmarks"))
    sys.path.insert(0, str(checkout))
    import tasks

    assert Path(tasks.__file__).resolve().is_relative_to(checkout), f"tasks from {tasks.__file__}, not {checkout}"
    try:
        from tasks.tracking.icp_params import ICPParams
    except ImportError:  # before the tracker was split
        from tasks.tracking.icp_tracker import ICPParams
    from tasks.tracking.icp_tracker import track_icp
    try:
        from tests.scenes import CAM, box_room_scene, render_blocks, render_rgbd, trajectory
        from tests.tracking.test_icp_tracker import fast_orbit
    except ImportError:  # before the tests moved to tests/tracking/
        from tests.scenes import box_room_scene
        from tests.test_icp_tracker import CAM, fast_orbit, render_rgbd, trajectory
        from tests.test_relocalisation import render as render_blocks
    import tracking as bench

    room, fast = bench.load_synthetic(60, 0, "default"), bench.load_synthetic(60, 0, "fast")
    scene = box_room_scene()
    small = [render_rgbd(scene, T) for T in trajectory()]
    orbit = [render_blocks(scene, T) for T in fast_orbit(10)]
    variants = {
        "default": ICPParams(),
        "photometric": replace(ICPParams(), photometric_weight=3e-3),
        "manhattan": replace(ICPParams(), manhattan_weight=0.01),
        "planes": replace(ICPParams(), plane_weight=0.01),
        "loop": ICPParams(loop_closure=True),
        "v4": bench.V4,
        "eager_orb": ICPParams(relocalisation={"lazy_features": False, "max_keyframes": 3}),
    }
    arrays = {}

    def run(key, camera, frames, params):
        res = track_icp([(True, c, d) for c, d in frames], len(frames), camera, params)
        arrays.update({f"{key}/poses": res.poses, f"{key}/lost": res.lost, f"{key}/fitness": res.fitness,
                       f"{key}/notes": np.array(res.notes)})

    for name, params in variants.items():
        run(f"room/{name}", room.camera, list(zip(room.colors, room.depths)), params)
        run(f"small/{name}", CAM, small, params)
    for name in ("default", "photometric"):
        run(f"fast/{name}", fast.camera, list(zip(fast.colors, fast.depths)), variants[name])
    run("orbit/default", CAM, orbit, ICPParams())
    np.savez(out, **arrays)
    print(f"{out}: {len(arrays) // 4} tracker runs")


def compare(a_path: Path, b_path: Path) -> int:
    a, b = np.load(a_path), np.load(b_path)
    if sorted(a.files) != sorted(b.files):
        print("different runs:", sorted(set(a.files) ^ set(b.files)))
        return 1
    differ = 0
    for k in sorted(a.files):
        x, y = a[k], b[k]
        same = x.shape == y.shape and (np.array_equal(x, y, equal_nan=True) if x.dtype.kind == "f" else np.array_equal(x, y))
        if not same:
            differ += 1
            gap = float(np.nanmax(np.abs(x - y))) if x.dtype.kind == "f" and x.shape == y.shape else "-"
            print(f"differs: {k} (max abs difference {gap})")
    print(f"{len(a.files)} arrays of {len(a.files) // 4} tracker runs compared, {differ} differ")
    return 1 if differ else 0


if __name__ == "__main__":
    if len(sys.argv) != 4 or sys.argv[1] not in ("save", "compare"):
        sys.exit(__doc__)
    if sys.argv[1] == "save":
        save(Path(sys.argv[2]).resolve(), Path(sys.argv[3]))
    else:
        sys.exit(compare(Path(sys.argv[2]), Path(sys.argv[3])))
