"""The per-class table of a run, laid out as the paper's Table II.

Rows are methods (label fusion, the network, an external label file), columns the 20 ScanNet
benchmark classes in the paper's order (``semantic_metrics.TABLE2_COLUMNS``: bath bed bkshf ...
wall window), then mIoU and mAcc; values are percent, computed from the methods' stored
confusion matrices under the ScanNet rules of ``tasks.metrics.semantic`` (an empty cell: the
class is absent from the ground truth and never predicted, so its IoU is undefined).
"""

from __future__ import annotations

from typing import Mapping

import numpy as np

from tasks.metrics.semantic import TABLE2_COLUMNS, macc, per_class_table

COLUMNS = (*TABLE2_COLUMNS, "mIoU", "mAcc")


def table2(confusions: Mapping[str, np.ndarray], decimals: int = 2):
    """A DataFrame indexed by method (the mapping's keys, in order) with ``COLUMNS``, in percent."""
    if not confusions:
        raise ValueError("no method to tabulate")
    df = per_class_table(dict(confusions), metric="iou", percent=True, with_mean=True, decimals=None)
    df["mAcc"] = [100.0 * macc(np.asarray(m)) for m in confusions.values()]
    return df[list(COLUMNS)].round(decimals)


def write_table2_csv(path, confusions: Mapping[str, np.ndarray], decimals: int = 2) -> None:
    """``per_class.csv``: a header ``method,bath,...,window,mIoU,mAcc`` and one row per method."""
    table2(confusions, decimals).to_csv(path, index=True, na_rep="", float_format=f"%.{decimals}f")
