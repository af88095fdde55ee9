"""The files a training run writes beside its checkpoint: ``metrics.csv`` (one row per epoch) and
``metrics.png`` (loss and mIoU per epoch), each written atomically (temporary file, then
``os.replace``). Moved out of ``tasks/nn/training.py``, which stays free of file I/O but for the
resume state (``tasks/nn/training_state.py``)."""

from __future__ import annotations

import os

METRICS_FILE = "metrics.csv"
PLOT_FILE = "metrics.png"  # loss and mIoU per epoch, beside METRICS_FILE
METRIC_COLUMNS = ("epoch", "iterations", "train_loss", "train_miou", "train_macc", "val_miou",
                  "val_macc", "seconds")


def plot_metrics(table, path: str) -> None:
    """Training / validation loss and mIoU per epoch as a PNG (matplotlib, Agg)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_loss, ax_iou) = plt.subplots(1, 2, figsize=(9, 3.5))
    ep = table["epoch"]
    ax_loss.plot(ep, table["train_loss"], "o-", label="train")
    ax_loss.set(xlabel="epoch", ylabel="cross entropy", title="loss")
    ax_iou.plot(ep, table["train_miou"], "o-", label="train (running, train mode)")
    if table["val_miou"].notna().any():
        ax_iou.plot(ep, table["val_miou"], "o-", label="val (eval mode)")
    ax_iou.set(xlabel="epoch", ylabel="voxel mIoU", title="mIoU", ylim=(0, 1))
    for ax in (ax_loss, ax_iou):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    tmp = f"{path}.partial-{os.getpid()}.png"
    fig.savefig(tmp, dpi=80)
    plt.close(fig)
    os.replace(tmp, path)


def write_metrics(rows: list, out_dir: str):
    import pandas as pd

    table = pd.DataFrame(rows, columns=list(METRIC_COLUMNS))
    tmp = os.path.join(out_dir, f"{METRICS_FILE}.partial-{os.getpid()}")
    table.to_csv(tmp, index=False)
    os.replace(tmp, os.path.join(out_dir, METRICS_FILE))
    plot_metrics(table, os.path.join(out_dir, PLOT_FILE))
    return table
