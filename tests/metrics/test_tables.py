"""The per-class table (tasks/metrics/tables.py): the paper's Table II layout from confusion matrices."""

import numpy as np
import pandas as pd
import pytest

from tasks.segmentation.labels import NYU40_ID as L
from tasks.metrics.semantic import confusion_matrix
from tasks.metrics.tables import COLUMNS, table2, write_table2_csv


def _confusion():
    # GT: 4 chair, 4 table, 2 wall; prediction: chairs right, 2 tables as chair, 2 tables unlabelled,
    # walls as "ceiling" (not a benchmark id: an error, never a false positive of any class)
    gt = np.array([L["chair"]] * 4 + [L["table"]] * 4 + [L["wall"]] * 2)
    pred = np.array([L["chair"]] * 4 + [L["chair"]] * 2 + [0] * 2 + [L["ceiling"]] * 2)
    return confusion_matrix(gt, pred)


def test_table_has_the_paper_columns_and_scannet_rule_values():
    t = table2({"label fusion": _confusion()})
    assert tuple(t.columns) == COLUMNS and COLUMNS[0] == "bath" and COLUMNS[-3:] == ("window", "mIoU", "mAcc")
    row = t.loc["label fusion"]
    assert row["chair"] == pytest.approx(100 * 4 / 6, abs=0.01)  # 4 TP, 2 tables predicted chair
    assert row["table"] == 0.0 and row["wall"] == 0.0
    assert np.isnan(row["sofa"])  # absent from GT, never predicted: undefined, not 0
    assert row["mIoU"] == pytest.approx(100 * (4 / 6) / 3, abs=0.01)  # over chair, table, wall
    assert row["mAcc"] == pytest.approx(100 * 1 / 3, abs=0.01)  # recalls 1, 0, 0


def test_csv_has_one_row_per_method_in_order(tmp_path):
    perfect = confusion_matrix(np.array([L["chair"], L["bed"]]), np.array([L["chair"], L["bed"]]))
    write_table2_csv(tmp_path / "per_class.csv", {"label fusion": _confusion(), "network": perfect})
    df = pd.read_csv(tmp_path / "per_class.csv", index_col="method")
    assert list(df.index) == ["label fusion", "network"] and tuple(df.columns) == COLUMNS
    assert df.loc["network", "mIoU"] == 100.0 and df.loc["network", "bed"] == 100.0
    assert np.isnan(df.loc["network", "table"])
    with pytest.raises(ValueError):
        table2({})
