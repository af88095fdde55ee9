"""Two runs of the same scene and config at once: both succeed with identical outputs, and each
step is computed by exactly one of them (the other waits on the store's lock, then reuses it)."""

import json
import subprocess
import sys

from flows.config import ROOT
from tests.flows.conftest import SMALL


def test_two_simultaneous_runs_compute_each_step_once(tmp_path):
    cmd = [sys.executable, "-m", "flows.cli", "run", *SMALL, f"paths.store={tmp_path / 'store'}", "runner.orchestrator=none"]
    procs = [
        subprocess.Popen([*cmd, f"paths.outputs={tmp_path / f'out{k}'}"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        for k in range(2)
    ]
    outs = [p.communicate(timeout=600)[0] for p in procs]
    assert all(p.returncode == 0 for p in procs), outs
    metrics = [json.load(open(o.strip().splitlines()[-1].split("outputs: ")[1] + "/metrics.json")) for o in outs]
    assert list(metrics[0]["steps"]) == list(metrics[1]["steps"]) and len(metrics[0]["steps"]) == 9  # geometry + semantic
    for step in metrics[0]["steps"]:  # every step, not only the geometry ones
        assert sorted(m["steps"][step]["cached"] for m in metrics) == [False, True], step
        assert metrics[0]["steps"][step]["uri"] == metrics[1]["steps"][step]["uri"]
    assert metrics[0]["ate_rmse_m"] == metrics[1]["ate_rmse_m"]
    assert metrics[0]["recon_accuracy_m"] == metrics[1]["recon_accuracy_m"]
