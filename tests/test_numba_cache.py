"""Freshly compiled and cached numba kernels give the same bits (issue 13, item 7).

numba 0.68 runs other code for a ``parallel=True, fastmath=True`` kernel when it was just compiled
than when it was loaded from the cache: a cold run's poses differed from a warm run's by ~5e-9
and mesh vertices moved. ``tasks.tracking.icp_kernels.PAR_OPTS`` keeps value-changing fast-math flags out
of the parallel kernels; these tests hold that, once by the flags and once by running kernels in
a child process on an empty cache and again on the cache it left.
"""

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from numba.core.registry import CPUDispatcher

from flows.config import ROOT

# Flags that cannot change a finite result: what a parallel kernel may use.
SAFE = {"nnan", "ninf"}


def _dispatchers(module):
    return {name: f for name, f in vars(module).items() if isinstance(f, CPUDispatcher)}


def test_parallel_kernels_use_no_value_changing_fastmath():
    from tasks.geometry import depth_kernels
    from tasks.segmentation import geometric_segmentation
    from tasks.tracking import icp_frames, icp_kernels, icp_photometric, icp_registration

    checked = 0
    for module in (icp_kernels, icp_photometric, icp_frames, icp_registration, depth_kernels, geometric_segmentation):
        for name, f in _dispatchers(module).items():
            if not f.targetoptions.get("parallel"):
                continue
            fm = f.targetoptions.get("fastmath", False)
            flags = set(fm) if isinstance(fm, (set, frozenset)) else (set() if not fm else {"fast"})
            assert flags <= SAFE, f"{module.__name__}.{name}: parallel with fastmath {sorted(flags)}"
            checked += 1
    assert checked >= 6  # the tracker's parallel kernels were found


# One call each of the kernels that differed (vertex_normal_maps) or that every frame runs
# (icp_normal_equations), on a fixed depth image; prints the outputs' bytes and the cache hits.
_CHILD = textwrap.dedent(
    """
    import sys
    import numpy as np
    from tasks.tracking import icp_frames as F, icp_kernels as K

    h, w, f, cx, cy = 120, 160, 131.25, 79.5, 59.5
    v, u = np.mgrid[0:h, 0:w]
    depth = (1.5 + 0.3 * np.sin(u / 9.0) * np.cos(v / 7.0) + 0.001 * ((u * 7 + v * 13) % 17)).astype(np.float32)
    V = np.zeros((h, w, 3), np.float32)
    N = np.zeros((h, w, 3), np.float32)
    F.vertex_normal_maps(depth, f, f, cx, cy, 0.1, True, V, N)
    T = np.eye(4)
    T[:3, 3] = (0.01, -0.005, 0.02)
    rows = np.zeros((h, K.NSUM))
    K.icp_normal_equations(V, N, 0, V, N, f, f, cx, cy, T, 0.1, 0.8, 0.01, 2.0, 1, rows)
    hits = sum(sum(k.stats.cache_hits.values()) for k in (F.vertex_normal_maps, K.icp_normal_equations))
    np.savez(sys.argv[1], V=V, N=N, rows=rows, hits=hits)
    """
)


def _run_child(cache_dir, out):
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache_dir), "OMP_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1"}
    res = subprocess.run([sys.executable, "-c", _CHILD, str(out)], cwd=ROOT, env=env, capture_output=True, text=True,
                         timeout=600)  # fmt: skip
    assert res.returncode == 0, res.stderr
    return np.load(out)


def test_cold_and_warm_numba_cache_give_the_same_bytes(tmp_path):
    cache = tmp_path / "numba_cache"
    cold = _run_child(cache, tmp_path / "cold.npz")
    warm = _run_child(cache, tmp_path / "warm.npz")
    assert int(cold["hits"]) == 0 and int(warm["hits"]) == 2  # compiled, then both loaded from the cache
    assert (cold["V"][..., 2] > 0).all() and np.abs(cold["N"]).sum() > 0 and cold["rows"][:, 28].sum() > 1000
    for key in ("V", "N", "rows"):
        assert cold[key].tobytes() == warm[key].tobytes(), key


_TRACK = textwrap.dedent(
    """
    import sys
    import numpy as np
    from tasks.tracking.icp_params import ICPParams
    from tasks.tracking.icp_tracker import track_icp
    from tests.scenes import CAM, box_room_scene, render_rgbd, trajectory

    scene = box_room_scene()
    frames = [render_rgbd(scene, T) for T in trajectory(12)]
    res = track_icp([(True, c, d) for c, d in frames], len(frames), CAM, ICPParams())
    np.savez(sys.argv[1], poses=res.poses)
    """
)


@pytest.mark.slow
def test_cold_and_warm_numba_cache_give_the_same_poses(tmp_path):
    """The whole tracker on 12 frames of the box room (~1 min of compiling on 2 cores)."""
    cache = tmp_path / "numba_cache"
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache), "OMP_NUM_THREADS": "1"}
    poses = []
    for run in ("cold", "warm"):
        out = tmp_path / f"{run}.npz"
        res = subprocess.run([sys.executable, "-c", _TRACK, str(out)], cwd=ROOT, env=env, capture_output=True, text=True,
                             timeout=900)  # fmt: skip
        assert res.returncode == 0, res.stderr
        poses.append(np.load(out)["poses"])
    assert np.isfinite(poses[0]).all()
    assert poses[0].tobytes() == poses[1].tobytes(), np.abs(poses[0] - poses[1]).max()


# In a fresh process: warm_up, then the tracker on the 24-frame box room of tests/scenes.py
# (320x240, keyframe switches and refinements) compiles no new kernel signature.
_WARM_UP = textwrap.dedent(
    """
    import json, sys
    from numba.core.registry import CPUDispatcher
    from tasks.tracking import icp_frames, icp_kernels, icp_photometric, icp_registration, icp_structure
    from tasks.geometry.camera import PinholeCamera
    from tasks.tracking.icp_params import ICPParams
    from tasks.tracking.icp_tracker import track_icp
    from tasks.tracking.icp_warmup import warm_up
    from tests.scenes import CAM, box_room_scene, render_rgbd, trajectory

    def signatures():
        mods = (icp_frames, icp_kernels, icp_photometric, icp_registration, icp_structure)
        return {f"{m.__name__}.{n}": len(f.signatures) for m in mods for n, f in vars(m).items()
                if isinstance(f, CPUDispatcher)}

    seconds = warm_up(PinholeCamera(640, 480, 525.0, 525.0, 319.5, 239.5), ICPParams())
    before = signatures()
    scene = box_room_scene()
    frames = [render_rgbd(scene, T) for T in trajectory(24)]
    res = track_icp([(True, c, d) for c, d in frames], len(frames), CAM, ICPParams())
    after = signatures()
    json.dump({"seconds": seconds, "before": before, "after": after, "notes": res.notes,
               "lost": int(res.lost.sum())}, open(sys.argv[1], "w"))
    """
)


def test_after_warm_up_the_tracker_compiles_nothing(tmp_path):
    out = tmp_path / "warm_up.json"
    res = subprocess.run([sys.executable, "-c", _WARM_UP, str(out)], cwd=ROOT, env={**os.environ, "OMP_NUM_THREADS": "1"},
                         capture_output=True, text=True, timeout=900)  # fmt: skip
    assert res.returncode == 0, res.stderr
    r = json.loads(out.read_text())
    assert r["seconds"] > 0 and r["lost"] == 0, r["notes"]
    assert "keyframes refined" in r["notes"][-1] and "1 keyframes (" not in r["notes"][-1]  # a switch was tracked
    assert sum(v > 0 for v in r["before"].values()) >= 6  # the kernels called from Python were compiled or loaded
    new = {k: (r["before"][k], v) for k, v in r["after"].items() if v != r["before"][k]}
    assert not new, f"compiled after warm_up: {new}"
