"""``semrecon batch``: every scene of a batch in one table; a failing scene is a row, not the end; the
same command again computes nothing; the split mIoU pools the scenes' confusion matrices."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pandas as pd
import pytest

from flows.batch import batch_folder, run_batch, scene_names
from flows.config import ROOT, compose
from flows.store import ArtifactStore
from tasks.metrics import semantic as semantic_metrics
from tests.flows.conftest import SMALL

FAST = ["dataset.num_frames=8"]  # the fast tests run several scenes: fewer frames than SMALL
BAD_SCENE = '+batch.scene_overrides.room0001=["tracker.method=bogus"]'


def batch_cfg(tmp_path, *overrides):
    switched = {o.split("=")[0] for o in overrides if "=" in o and "." not in o.split("=")[0]}  # dataset=scannet
    small = [s for s in SMALL if s.split(".")[0] not in switched]
    return compose([*small, f"paths.store={tmp_path / 'store'}", f"paths.outputs={tmp_path / 'outputs'}", *overrides],
                   config_name="batch")  # fmt: skip


def test_a_three_scene_batch_records_the_failing_scene_and_a_rerun_computes_nothing(prefect_server, tmp_path):
    cfg = batch_cfg(tmp_path, *FAST, "batch.seeds=[0,1,2]", "batch.runner=threads", "batch.workers=2", BAD_SCENE)
    first = run_batch(cfg)

    table = pd.read_parquet(os.path.join(first.folder, "scenes.parquet"))
    assert list(table.scene) == ["room0000", "room0001", "room0002"]
    assert list(table.status) == ["ok", "failed", "ok"]
    assert "tracker.method" in table.error[1] and "bogus" in table.error[1]
    assert pd.read_csv(os.path.join(first.folder, "scenes.csv")).shape == table.shape
    ok = table[table.status == "ok"]
    assert not ok[[c for c in table.columns if c.startswith("cached_")]].any(axis=None)  # all computed
    assert (ok.time_tsdf_s > 0).all() and ok.ate_rmse_m.notna().all()

    agg = pd.read_parquet(os.path.join(first.folder, "aggregate.parquet")).set_index("statistic")
    assert agg.loc["mean", "ate_rmse_m"] == pytest.approx(ok.ate_rmse_m.mean())
    assert agg.loc["mean", "scenes_ok"] == 2 and agg.loc["mean", "scenes_failed"] == 1
    # ScanNet's split score: the scenes' confusion matrices summed, then the mIoU of the sum.
    store = ArtifactStore(str(tmp_path / "store"))
    confusions = [store.open(r)["gt_confusion"][:] for r in store.list(step="labels")]
    assert len(confusions) == 2
    assert agg.loc["split", "labelfusion_miou"] == pytest.approx(semantic_metrics.miou(semantic_metrics.sum_confusions(confusions)))

    artifacts = {r.uri for r in store.list()}
    second = run_batch(cfg)
    assert second.folder == first.folder
    again = pd.read_parquet(os.path.join(second.folder, "scenes.parquet"))
    assert list(again.read_back) == [True, False, True]  # finished scenes read back, the failed one retried
    assert list(again.status) == ["ok", "failed", "ok"]
    assert {r.uri for r in store.list()} == artifacts  # nothing new computed
    assert again[[c for c in again.columns if c.startswith("cached_")]].loc[[0, 2]].all(axis=None)  # reused
    same = [c for c in table.columns if c != "read_back" and not c.startswith("cached_")]
    pd.testing.assert_frame_equal(again[same], table[same])


def test_a_scene_whose_artifact_was_deleted_is_rerun_and_only_the_missing_steps_are_computed(tmp_path):
    cfg = batch_cfg(tmp_path, *FAST, "batch.seeds=[0]", "runner.orchestrator=none", "batch.runner=sequential")
    run_batch(cfg)
    store = ArtifactStore(str(tmp_path / "store"))
    (tsdf,) = store.list(step="tsdf")
    shutil.rmtree(tsdf.uri)  # the store is the source of truth, not the batch's metrics.json

    row = run_batch(cfg).rows[0]
    assert row["status"] == "ok" and row["read_back"] is False
    cached = {k[len("cached_"):]: v for k, v in row.items() if k.startswith("cached_")}
    # The steps after tsdf are recomputed exactly when the new tsdf artifact's content differs (the
    # first run fused it while tracking, the second after: the same surface, maybe another digest).
    (again,) = store.list(step="tsdf")
    reused = again.digest == tsdf.digest
    assert cached == {"frames": True, "poses": True, "tsdf": False, "score": reused, "segment": True, "masks": True,
                      "mask_score": True, "labels": reused, "mask_agreement": reused}  # fmt: skip


def test_scenes_come_from_a_list_file_a_split_or_synthetic_seeds(tmp_path):
    listed = tmp_path / "scenes.txt"
    listed.write_text("scene0000_00\n# a comment\nscene0002_01  # trailing comment\n\n")
    assert scene_names(batch_cfg(tmp_path, "dataset=scannet", f"batch.scenes_file={listed}")) == ["scene0000_00", "scene0002_01"]
    (tmp_path / "scannet").mkdir()
    (tmp_path / "scannet" / "scannetv2_val.txt").write_text("scene0011_00\nscene0015_00\n")
    split = batch_cfg(tmp_path, "dataset=scannet", f"dataset.root={tmp_path / 'scannet'}", "dataset.split=val")
    assert scene_names(split) == ["scene0011_00", "scene0015_00"]
    assert scene_names(batch_cfg(tmp_path, "batch.num_scenes=2")) == ["0", "1"]
    assert scene_names(batch_cfg(tmp_path, "batch.seeds=[5,7]")) == ["5", "7"]


def test_the_batch_folder_depends_on_the_shared_config_not_on_the_runner_or_scene_list(tmp_path):
    base = batch_folder(batch_cfg(tmp_path, "batch.seeds=[0,1]"))
    assert batch_folder(batch_cfg(tmp_path, "batch.seeds=[0,1,2]", "batch.runner=dask", "batch.workers=4")) == base
    assert batch_folder(batch_cfg(tmp_path, "batch.seeds=[0,1]", "tsdf.voxel_size=0.04")) != base
    assert batch_folder(batch_cfg(tmp_path, "batch.name=val")).endswith(os.path.join("batch", "val"))


SIX = [*SMALL, "batch.seeds=[0,1,2,3,4,5]", "batch.runner=dask", "batch.workers=2"]


def _batch_cli(tmp_path, name, extra=()):
    cmd = [sys.executable, "-m", "flows.cli", "batch", *SIX, f"paths.store={tmp_path / name / 'store'}",
           f"paths.outputs={tmp_path / name / 'outputs'}", "batch.name=six", *extra]  # fmt: skip
    return subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)


def _finished(out):
    return sum(os.path.isfile(os.path.join(out, "scenes", s, "metrics.json")) for s in os.listdir(out / "scenes")) if (out / "scenes").is_dir() else 0


@pytest.mark.slow
def test_a_six_scene_dask_batch_killed_midway_resumes_and_ends_with_the_uninterrupted_table(tmp_path):
    folder = tmp_path / "killed" / "outputs" / "batch" / "six"
    driver = _batch_cli(tmp_path, "killed")
    deadline = time.time() + 400
    while time.time() < deadline and _finished(folder) < 2 and driver.poll() is None:
        time.sleep(0.5)
    assert driver.poll() is None, driver.communicate()[0]
    driver.send_signal(signal.SIGKILL)  # the driver only: its Dask workers and Prefect server are orphaned
    driver.wait()
    time.sleep(1)
    os.killpg(driver.pid, signal.SIGKILL)  # then the orphans, so they do not finish the work behind our back
    done_before = {s for s in os.listdir(folder / "scenes") if (folder / "scenes" / s / "metrics.json").is_file()}
    assert 2 <= len(done_before) < 6
    before = {s: json.load(open(folder / "scenes" / s / "metrics.json"))["wall_seconds"] for s in done_before}

    resumed = _batch_cli(tmp_path, "killed")
    assert resumed.wait(timeout=600) == 0, resumed.communicate()[0]
    clean = _batch_cli(tmp_path, "clean")
    assert clean.wait(timeout=600) == 0, clean.communicate()[0]

    table = pd.read_parquet(folder / "scenes.parquet")
    reference = pd.read_parquet(tmp_path / "clean" / "outputs" / "batch" / "six" / "scenes.parquet")
    assert set(table.scene[table.read_back]) == done_before  # finished scenes were not run again
    for s in done_before:  # ... and their outputs were not rewritten
        assert json.load(open(folder / "scenes" / s / "metrics.json"))["wall_seconds"] == before[s]
    assert list(table.status) == ["ok"] * 6 and list(table.scene) == list(reference.scene)
    _assert_same_results(table, reference)


def _assert_same_results(a, b):
    """Equal metrics; the mesh-sampled ones by content (Open3D reorders vertices between runs: 2 %)."""
    skip = ("read_back", "output_dir", "wall_s")
    for col in b.columns:
        if col in skip or col.startswith(("time_", "cached_")):
            continue
        if pd.api.types.is_float_dtype(b[col]):
            rtol = 0.02 if col.startswith(("recon_", "labelfusion_", "labelled_", "gt_")) else 1e-6
            np.testing.assert_allclose(a[col].to_numpy(float), b[col].to_numpy(float), rtol=rtol, atol=1e-9, err_msg=col)
        else:
            assert list(a[col]) == list(b[col]), col


def test_the_batch_report_links_each_scene_report_relatively_and_shows_each_status(tmp_path):
    from html.parser import HTMLParser

    cfg = batch_cfg(tmp_path, "dataset.num_frames=6", "batch.seeds=[0,1]", "runner.orchestrator=none", "batch.runner=sequential",
                    BAD_SCENE)  # fmt: skip
    result = run_batch(cfg)
    page = os.path.join(result.folder, "report.html")

    class Links(HTMLParser):
        def __init__(self):
            super().__init__()
            self.refs, self.rows = [], []

        def handle_starttag(self, tag, attrs):
            attrs = dict(attrs)
            if tag in ("a", "img"):
                self.refs.append(attrs.get("href") or attrs.get("src"))
            if tag == "tr" and attrs.get("class"):
                self.rows.append(attrs["class"])

    parser = Links()
    parser.feed(open(page).read())
    assert "scenes/room0000/report.html" in parser.refs and "scenes/room0000/metrics.json" in parser.refs
    assert not any("room0001" in r for r in parser.refs)  # the failed scene has no report to link
    for ref in parser.refs:
        assert not os.path.isabs(ref) and "://" not in ref, ref  # the folder can be moved or zipped
        assert os.path.isfile(os.path.join(result.folder, ref)), ref
    assert parser.rows == ["status-ok", "status-failed"]
    text = open(page).read()
    assert "1 ok, 1 failed, 0 read back" in text and "bogus" in text
    # The scene's own report links its files relatively too.
    scene_page = os.path.join(result.folder, "scenes", "room0000", "report.html")
    scene = Links()
    scene.feed(open(scene_page).read())
    assert scene.refs and all(os.path.isfile(os.path.join(os.path.dirname(scene_page), r)) for r in scene.refs)


def test_with_scene_subflow_false_a_scene_is_one_prefect_task_without_a_flow_run_of_its_own(prefect_server, tmp_path):
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import FlowFilter, FlowFilterName

    def runs(name):
        with get_client(sync_client=True) as client:
            return {r.id for r in client.read_flow_runs(flow_filter=FlowFilter(name=FlowFilterName(any_=[name])), limit=200)}

    before = runs("reconstruct_scene"), runs("reconstruct_batch")
    base = [*FAST, "dataset.num_frames=6", "batch.seeds=[0]", "batch.runner=threads", "runner.report=false"]
    plain = run_batch(batch_cfg(tmp_path / "plain", *base, "batch.scene_subflow=false"))
    assert runs("reconstruct_scene") == before[0] and len(runs("reconstruct_batch") - before[1]) == 1
    subflow = run_batch(batch_cfg(tmp_path / "subflow", *base))
    assert len(runs("reconstruct_scene") - before[0]) == 1

    for result, flows in ((plain, False), (subflow, True)):
        summary = json.load(open(os.path.join(result.folder, "batch.json")))
        orchestration = summary["orchestration"]
        assert orchestration["scene_subflow"] is flows and set(summary["phases"]) == {"room0000"}
        assert (orchestration["flow_enter_s"] > 0) is flows and (orchestration["step_tasks_s"] != 0) is flows
        assert orchestration["dispatch_s"] >= 0 and orchestration["collect_s"] >= 0
    a, b = plain.rows[0], subflow.rows[0]
    assert a["status"] == b["status"] == "ok" and a["ate_rmse_m"] == pytest.approx(b["ate_rmse_m"], rel=1e-9)
