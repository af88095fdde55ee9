"""A run's semantic outputs (per_class.csv, instance AP) and ``semrecon score labels=...``."""

import json

import numpy as np
import pandas as pd
import pytest

from flows.config import compose
from flows.reconstruct import reconstruct
from flows.score_external import score_external
from tasks.metrics.tables import COLUMNS
from tests.flows.conftest import SMALL


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """The SMALL synthetic scene with the simulated segmenter and the ICP tracker (direct runner)."""
    tmp = tmp_path_factory.mktemp("run")
    cfg = compose([*SMALL, f"paths.store={tmp / 'store'}", f"paths.outputs={tmp / 'outputs'}"])
    res = reconstruct(cfg, str(tmp / "out"))
    return tmp, res


def _score(tmp, *overrides):
    dataset = [o for o in SMALL if o.startswith(("dataset.", "scoring."))]
    cfg = compose([*dataset, f"paths.store={tmp / 'store'}", *overrides], config_name="score")
    return score_external(cfg, str(tmp / "scored"))


def test_the_run_reports_instance_ap_and_writes_the_per_class_table(run):
    tmp, res = run
    m = res.metrics
    for k in ("labelfusion_ap50", "labelfusion_ap25"):
        assert m[k] is None or 0.0 <= m[k] <= 1.0
    assert m["labelfusion_ap25"] is None or m["labelfusion_ap25"] >= m["labelfusion_ap50"]  # a looser overlap
    df = pd.read_csv(tmp / "out" / "per_class.csv", index_col="method")
    assert list(df.index) == ["label fusion"] and tuple(df.columns) == COLUMNS
    assert df.loc["label fusion", "mIoU"] == pytest.approx(100 * m["labelfusion_miou"], abs=0.01)
    assert df.loc["label fusion", "mAcc"] == pytest.approx(100 * m["labelfusion_macc"], abs=0.01)


def test_external_labels_of_the_run_reproduce_its_label_fusion_scores(run, capsys):
    tmp, res = run
    out = tmp / "out"
    scored = _score(tmp, f"labels={out}/labels.txt", f"mesh={out}/semantic_mesh.ply", f"trajectory={out}/trajectory.txt")
    # the TUM trajectory keeps 6 decimals, so the alignment differs in the last digits from the run's
    assert scored["labels_miou"] == pytest.approx(res.metrics["labelfusion_miou"], abs=2e-3)
    assert scored["labels_macc"] == pytest.approx(res.metrics["labelfusion_macc"], abs=2e-3)
    df = pd.read_csv(tmp / "scored" / "per_class.csv", index_col="method")
    assert list(df.index) == ["labels.txt"]
    assert json.load(open(tmp / "scored" / "metrics.json"))["labels_miou"] == scored["labels_miou"]


def test_external_labels_errors_name_the_files(run, tmp_path):
    tmp, _ = run
    out = tmp / "out"
    short = tmp_path / "short.txt"
    short.write_text("5\n5\n")
    with pytest.raises(ValueError, match="short.txt has 2 lines"):
        _score(tmp, f"labels={short}", f"mesh={out}/semantic_mesh.ply")
    with pytest.raises(ValueError, match="give mesh="):
        _score(tmp, f"labels={out}/labels.txt", f"trajectory={out}/trajectory.txt")
    with pytest.raises(FileNotFoundError, match="nope.txt"):
        _score(tmp, f"labels={tmp_path / 'nope.txt'}", f"mesh={out}/semantic_mesh.ply")
    assert np.loadtxt(out / "labels.txt").ndim == 1
