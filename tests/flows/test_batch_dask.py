"""``semrecon batch`` on a Dask LocalCluster whose worker process is SIGKILLed in the middle of a scene:
Dask reschedules the scene, the store's completed steps are reused (not recomputed), the killed
writer's leftover is never read, and the table equals that of an uninterrupted run."""

import glob
import os
import signal
import threading
import time

import pandas as pd
import psutil
import pytest

from flows.batch import run_batch
from flows.store import ArtifactStore
from tests.flows.test_batch import FAST, _assert_same_results, batch_cfg

PAUSE_S = 8  # SEMRECON_FAULT_PAUSE: each tsdf step holds this long after its arrays are written, before it commits


def _snapshot(store: ArtifactStore) -> dict[str, tuple[str, float]]:
    """Every complete artifact: uri -> (digest, mtime of its root metadata): a rewrite changes the mtime."""
    return {r.uri: (r.digest, os.path.getmtime(os.path.join(r.uri, "zarr.json"))) for r in store.list()}


def _partial_writer(store_dir: str, step: str) -> tuple[str, str, int] | None:
    """(scene, folder, pid) of a writer of ``step`` that holds a ``<key>.zarr.partial-<host>-<pid>-<rand>`` folder."""
    for path in glob.glob(os.path.join(store_dir, "*", "*", step, "*.zarr.partial-*")):
        pid = path.rsplit(".partial-", 1)[1].rsplit("-", 2)[1]
        if pid.isdigit():
            return path.split(os.sep)[-3], path, int(pid)
    return None


@pytest.mark.slow
def test_a_dask_worker_killed_mid_scene_is_rescheduled_and_the_table_equals_an_uninterrupted_run(prefect_server, tmp_path, monkeypatch):
    seeds = "batch.seeds=[0,1,2]"
    reference = run_batch(batch_cfg(tmp_path / "clean", *FAST, seeds, "runner.orchestrator=none", "batch.runner=sequential"))

    # Worker processes inherit the driver's environment: every tsdf step pauses before its commit.
    monkeypatch.setenv("SEMRECON_FAULT_PAUSE", f"tsdf:{PAUSE_S}")
    cfg = batch_cfg(tmp_path / "killed", *FAST, seeds, "batch.runner=dask", "batch.workers=2")
    store_dir = str(tmp_path / "killed" / "store")
    store = ArtifactStore(store_dir)
    seen: dict = {}

    def kill_the_first_tsdf_writer():
        deadline = time.time() + 400
        while time.time() < deadline and "pid" not in seen:
            found = _partial_writer(store_dir, "tsdf")
            if found:
                scene, partial, pid = found
                if pid not in {p.pid for p in psutil.Process().children(recursive=True)}:
                    seen["not_ours"] = pid  # only a Dask worker of this test's LocalCluster is killed
                    return
                time.sleep(1.0)  # well inside the pause: the arrays are (being) written, nothing committed
                seen.update(snapshot=_snapshot(store), scene=scene, partial=partial, pid=pid)
                os.kill(pid, signal.SIGKILL)
                return
            time.sleep(0.1)

    killer = threading.Thread(target=kill_the_first_tsdf_writer, daemon=True)
    killer.start()
    first = run_batch(cfg)
    killer.join(timeout=5)
    assert "pid" in seen, f"no tsdf writer of this test was seen to kill: {seen}"
    assert not psutil.pid_exists(seen["pid"]) or psutil.Process(seen["pid"]).status() == psutil.STATUS_ZOMBIE

    # Dask reschedules the killed worker's task (distributed.scheduler.allowed-failures, 3 by default)
    # on a live worker, and Prefect's scene task takes that result: one invocation is enough.
    table = pd.read_parquet(os.path.join(first.folder, "scenes.parquet"))
    assert list(table.status) == ["ok"] * 3, dict(zip(table.scene, table.error))

    # The killed scene's finished steps were reused; its tsdf was computed again, by a live worker.
    row = table.set_index("scene").loc[seen["scene"]]
    assert row.cached_frames and row.cached_poses and not row.cached_tsdf
    # Nothing complete before the kill was rewritten; the killed writer's leftover was removed, never read.
    after = _snapshot(store)
    for uri, (digest, mtime) in seen["snapshot"].items():
        assert after.get(uri) == (digest, mtime), uri
    assert not os.path.exists(seen["partial"])
    assert not glob.glob(os.path.join(store_dir, "*", "*", "*", "*.zarr.partial-*"))
    for r in store.list():
        assert store.open(r) is not None
    steps = {(r.scene, r.step) for r in store.list()}
    assert len(steps) == len(store.list())  # one artifact per scene and step: none computed twice under two keys

    # The same command once more: everything read back, nothing new in the store.
    again = run_batch(cfg)
    assert [r["read_back"] for r in again.rows] == [True] * 3
    assert _snapshot(store) == after

    _assert_same_results(table, pd.read_parquet(os.path.join(reference.folder, "scenes.parquet")))
