"""The semrecon command line: help, a Hydra sweep that reuses upstream steps, and ``score``."""

import json
import subprocess
import sys

from flows.config import ROOT
from tests.flows.conftest import SMALL


def semrecon(*args, timeout=600):
    out = subprocess.run([sys.executable, "-m", "flows.cli", *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    assert out.returncode == 0, out.stdout + out.stderr
    return out.stdout


def test_run_help_lists_the_config_groups_and_the_step_table():
    from flows.pipeline import GROUPS

    text = semrecon("run", "--help")
    for group in ("dataset:", "tracker:", "tsdf:", "scoring:", "keyframes:", "runner:", "experiment:"):
        assert group in text
    assert "synthetic" in text and "rgbd_odometry" in text
    for step in (s for g in GROUPS for s in g.steps):  # flows/pipeline.py's table, one line a step
        assert f"  {step.name:<15}<- {', '.join(step.upstream) or '(the dataset)'}  [" in text, step.name
    assert "hands its live volume to tsdf" in text and "needs checkpoint" in text


def test_a_voxel_size_sweep_computes_the_poses_once_and_writes_one_output_per_member(tmp_path):
    text = semrecon("run", "-m", "tsdf.voxel_size=0.04,0.05", *SMALL, f"paths.store={tmp_path / 'store'}",
                    f"paths.outputs={tmp_path / 'out'}", "runner.orchestrator=none")  # fmt: skip
    outputs = [line.split("outputs: ", 1)[1] for line in text.splitlines() if line.startswith("outputs: ")]
    assert len(outputs) == 2
    metrics = [json.load(open(f"{o}/metrics.json")) for o in outputs]
    assert [m["steps"]["poses"]["cached"] for m in metrics] == [False, True]
    assert [m["steps"]["tsdf"]["cached"] for m in metrics] == [False, False]
    assert [m["provenance"]["config"]["tsdf"]["voxel_size"] for m in metrics] == [0.04, 0.05]


def test_score_rates_an_external_trajectory_and_mesh_against_the_synthetic_ground_truth(tmp_path):
    common = [*SMALL, f"paths.store={tmp_path / 'store'}", f"paths.outputs={tmp_path / 'out'}", "runner.orchestrator=none"]
    run_out = semrecon("run", *common).strip().splitlines()[-1].split("outputs: ")[1]
    dataset_only = [o for o in common if not o.startswith(("tracker.", "network."))]  # score has neither group
    text = semrecon("score", *dataset_only, f"trajectory={run_out}/trajectory.txt", f"mesh={run_out}/mesh.ply")
    scored = json.load(open(text.strip().splitlines()[-1].split("outputs: ")[1] + "/metrics.json"))
    ran = json.load(open(f"{run_out}/metrics.json"))
    assert abs(scored["ate_rmse_m"] - ran["ate_rmse_m"]) < 1e-4  # TUM text keeps 6 decimals
    assert abs(scored["recon_fscore"] - ran["recon_fscore"]) < 0.02
