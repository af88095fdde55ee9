"""notebooks/inspect_run.ipynb runs top to bottom on a small synthetic run: its cells assert what they
show (trajectory, raw vs consistent masks, the semantic mesh rendering, the metric tables)."""

import os

import nbformat
from nbclient import NotebookClient

from flows.config import ROOT
from flows.reconstruct import reconstruct

NOTEBOOK = os.path.join(ROOT, "notebooks", "inspect_run.ipynb")


def test_the_inspection_notebook_executes_on_a_small_synthetic_run(small_cfg, tmp_path, monkeypatch):
    run_dir = str(tmp_path / "run")
    reconstruct(small_cfg("runner.report=false"), run_dir)
    monkeypatch.setenv("SEMRECON_RUN_DIR", run_dir)  # the kernel inherits the environment
    nb = nbformat.read(NOTEBOOK, as_version=4)
    NotebookClient(nb, timeout=120, kernel_name="python3", resources={"metadata": {"path": ROOT}}).execute()
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    assert not [o for o in outputs if o.output_type == "error"]
    assert sum("image/png" in o.get("data", {}) for o in outputs) >= 3  # trajectory, masks, mesh
    assert any("room0000" in o.get("text", "") for o in outputs)
