"""A run killed with SIGKILL in the middle of a step resumes: finished steps are reused, the
interrupted step is recomputed from scratch, and the result equals an uninterrupted run."""

import glob
import os
import signal
import subprocess
import sys
import time

import numpy as np

from flows.config import ROOT
from flows.reconstruct import reconstruct
from flows.store import ArtifactStore
from tests.flows.conftest import SMALL


def _run_cli(store, outputs, env_extra=None):
    cmd = [sys.executable, "-m", "flows.cli", "run", *SMALL, f"paths.store={store}", f"paths.outputs={outputs}", "runner.orchestrator=none"]
    env = {**os.environ, **(env_extra or {})}
    return subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _sorted_vertices(group):
    v = group["vertices"][:]
    return v[np.lexsort(v.T[::-1])]


def test_sigkill_in_the_middle_of_the_tsdf_step_then_rerun(tmp_path, small_cfg):
    store_dir = tmp_path / "store"
    proc = _run_cli(store_dir, tmp_path / "out", {"SEMRECON_FAULT_PAUSE": "tsdf:120"})
    deadline = time.time() + 180
    partial = []
    while time.time() < deadline and not partial and proc.poll() is None:
        time.sleep(0.2)
        partial = glob.glob(str(store_dir / "synthetic/room0000/tsdf/*.partial-*"))
    assert partial, f"the tsdf step never started: {proc.communicate()[0] if proc.poll() is not None else ''}"
    proc.send_signal(signal.SIGKILL)
    proc.wait()

    store = ArtifactStore(str(store_dir))
    assert [r.step for r in store.list()] == ["frames", "poses"]  # the killed step left nothing complete

    resumed = reconstruct(small_cfg(), str(tmp_path / "resumed")).metrics
    cached = {k: v["cached"] for k, v in resumed["steps"].items()}
    assert cached == {"frames": True, "poses": True, "tsdf": False, "score": False, "segment": False, "masks": False, "mask_score": False,
                      "labels": False, "mask_agreement": False}
    assert not glob.glob(str(store_dir / "synthetic/room0000/tsdf/*.partial-*"))  # replaced, not kept

    clean = reconstruct(small_cfg(f"paths.store={tmp_path / 'clean'}"), str(tmp_path / "clean_out")).metrics
    a, b = ArtifactStore(str(store_dir)), ArtifactStore(str(tmp_path / "clean"))
    ga = {r.step: a.open(r) for r in a.list()}
    gb = {r.step: b.open(r) for r in b.list()}
    # frames and the semantic masks are deterministic: bitwise equal (same content digests)
    for step in ("frames", "segment", "masks"):
        assert ga[step].attrs["digest"] == gb[step].attrs["digest"], step
    # VoxelBlockGrid's multi-threaded hash map reorders vertices, and tracker sums may differ in the last bits: poses are
    # compared to 1e-6 and mesh vertices by content (sorted), not bitwise.
    np.testing.assert_allclose(ga["poses"]["poses"][:], gb["poses"]["poses"][:], atol=1e-6)
    va, vb = _sorted_vertices(ga["tsdf"]), _sorted_vertices(gb["tsdf"])
    assert va.shape == vb.shape
    np.testing.assert_allclose(va, vb, atol=1e-6)
    # The accuracy samples the surface in a canonical face order (mesh_metrics.canonical_triangles), so the same
    # mesh in another vertex / face order scores the same (it differed by up to ~4 % when sampled in face order).
    assert abs(resumed["recon_accuracy_m"] - clean["recon_accuracy_m"]) < 1e-4 * clean["recon_accuracy_m"]
