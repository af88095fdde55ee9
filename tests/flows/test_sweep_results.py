"""Sweeps: a multirun reuses what its parameters do not touch, and its members end up in one table
with plots of each headline metric against each swept parameter (``flows.sweep_results``)."""

import os
import re
import subprocess
import sys

import pandas as pd
import pytest
from hydra import compose as hydra_compose
from hydra import initialize_config_dir

from flows.config import CONF_DIR, ROOT
from tests.flows.conftest import SMALL

# 8 frames: the sweep tests run several members each.
TINY = [*[s for s in SMALL if not s.startswith("dataset.num_frames")], "dataset.num_frames=8", "runner.orchestrator=none"]


def sweep(tmp_path, *args):
    cmd = [sys.executable, "-m", "flows.cli", "run", "-m", *TINY, f"paths.store={tmp_path / 'store'}",
           f"paths.outputs={tmp_path / 'out'}", *args]  # fmt: skip
    out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stdout + out.stderr
    (report,) = re.findall(r"^sweep report: (.*)$", out.stdout, re.M)
    folder = os.path.dirname(report)
    return folder, pd.read_parquet(os.path.join(folder, "sweep_results.parquet"))


def test_a_mask_threshold_sweep_computes_poses_and_tsdf_once_and_tabulates_and_plots_every_member(tmp_path):
    folder, table = sweep(tmp_path, "masks.t_iou=0.3,0.5", "masks.t_p1=0.8,0.9")
    assert len(table) == 4 and list(table.status) == ["ok"] * 4
    assert sorted(zip(table["masks.t_iou"], table["masks.t_p1"])) == [(0.3, 0.8), (0.3, 0.9), (0.5, 0.8), (0.5, 0.9)]
    for step in ("frames", "poses", "tsdf", "score", "segment"):  # untouched by the thresholds: computed once
        assert list(table[f"cached_{step}"]) == [False, True, True, True], step
    assert not table.cached_masks.any()  # every member its own masks
    assert "dataset.num_frames" not in table.columns  # a fixed override is not a swept parameter
    assert pd.read_csv(os.path.join(folder, "sweep_results.csv")).shape == table.shape

    page = open(os.path.join(folder, "report.html")).read()
    for metric in ("recon_fscore", "mask_miou_consistent", "labelfusion_miou"):
        for param in ("masks.t_iou", "masks.t_p1"):
            png = os.path.join("plots", f"{metric}__vs__{param}.png")
            assert open(os.path.join(folder, png), "rb").read(8) == b"\x89PNG\r\n\x1a\n"
            assert f"src='{png}'" in page  # linked relatively: the page opens from disk


@pytest.mark.slow  # two loky workers each import the whole stack: ~20 s of CPU
def test_members_run_in_parallel_with_the_joblib_launcher_and_compute_each_step_once(tmp_path):
    # Through Prefect: the callback's one API server serves both member processes (no SQLite lock-up).
    folder, table = sweep(tmp_path, "hydra/launcher=joblib", "hydra.launcher.n_jobs=2", "masks.t_iou=0.3,0.5", "runner.orchestrator=prefect")
    assert list(table.status) == ["ok", "ok"]
    for step in ("frames", "poses", "tsdf"):  # the store's lock: one member computes, the other waits and reuses
        assert sorted(table[f"cached_{step}"]) == [False, True], step


def test_the_declared_mask_threshold_sweep_has_twelve_members():
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = hydra_compose("config", overrides=["+sweep=mask_thresholds"], return_hydra_config=True)
    params = cfg.hydra.sweeper.params
    sizes = [len(str(params[k]).split(",")) for k in ("masks.t_iou", "masks.t_p1")]
    assert sizes[0] * sizes[1] == 12 and set(params) == {"masks.t_iou", "masks.t_p1"}
    assert cfg.hydra.callbacks.sweep_results._target_ == "flows.sweep_results.SweepResults"
