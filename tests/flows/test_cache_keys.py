"""Cache keys that do not ripple: a recomputed step whose content is byte-identical keeps the keys
of every step downstream of it, so they stay cached. Timings (different on every run) are stored
beside an artifact's content, never hashed into its digest."""

import shutil

from flows.reconstruct import reconstruct
from flows.store import ArtifactStore


def test_a_recomputed_pose_step_with_the_same_poses_leaves_every_downstream_step_cached(small_cfg, tmp_path):
    cfg = small_cfg("runner.orchestrator=none", "runner.report=false")
    first = reconstruct(cfg, str(tmp_path / "first"))
    assert not first.outcomes["poses"].cached
    store = ArtifactStore(cfg.paths.store)
    poses_ref = first.outcomes["poses"].ref

    shutil.rmtree(store.path(poses_ref.dataset, poses_ref.scene, poses_ref.step, poses_ref.key))
    second = reconstruct(cfg, str(tmp_path / "second"))

    assert not second.outcomes["poses"].cached  # tracked again: new per-frame times, same poses
    assert second.outcomes["poses"].ref.digest == poses_ref.digest
    downstream = {name: o.cached for name, o in second.outcomes.items() if name not in ("frames", "poses")}
    assert {"tsdf", "score", "segment", "masks", "labels"} <= set(downstream)
    assert all(downstream.values()), downstream
    assert {n: o.ref.key for n, o in second.outcomes.items()} == {n: o.ref.key for n, o in first.outcomes.items()}
    assert len(store.open(second.outcomes["poses"].ref).attrs["timings"]["frame_seconds"]) == 16  # kept, unhashed
