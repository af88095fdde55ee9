"""``semrecon train`` end to end: two tiny synthetic scenes through the cached flow, the tiny
network for two epochs, then the same command again (scenes read back from the store, the
finished run resumed instead of retrained)."""

import subprocess
import sys

import pandas as pd

from flows.config import ROOT
from tasks.nn.checkpoints import load_model

TINY_SCENES = ["dataset.num_frames=8", "dataset.width=160", "dataset.height=120", "keyframes.every_n=2"]


def semrecon_train(*args):
    out = subprocess.run([sys.executable, "-m", "flows.cli", "train", *args], cwd=ROOT,
                         capture_output=True, text=True, timeout=600,
                         env={"OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"})
    assert out.returncode == 0, out.stdout + out.stderr
    return out.stdout, out.stdout + out.stderr  # the summary; every line (step logs included)


def test_train_builds_the_scenes_trains_exports_and_a_second_run_reuses_everything(tmp_path):
    args = [*TINY_SCENES, "train.scenes=[11,12]", "train.val_scenes=[12]", "train.network=tiny",
            "train.epochs=2", "train.num_views=2", "train.progress=false",
            f"paths.store={tmp_path / 'store'}", f"paths.outputs={tmp_path / 'out'}",
            f"train.export={tmp_path / 'model.pt'}"]
    text, log = semrecon_train(*args)
    lines = dict(line.split(": ", 1) for line in text.splitlines() if ": " in line)
    assert lines["checkpoint"] == str(tmp_path / "model.pt")
    table = pd.read_csv(lines["metrics"])
    assert table["epoch"].tolist() == [1, 2]
    assert f"val mIoU {table['val_miou'].iloc[-1]:.4f}" in text
    model, meta = load_model(tmp_path / "model.pt")
    assert meta["config"].name == "tiny" and meta["extra"]["train"]["scenes"] == [11, 12]
    assert "tsdf   computed" in log

    text2, log2 = semrecon_train(*args)
    assert "computed" not in log2 and "cached" in log2  # every step of both scenes reused
    assert "resumed from the checkpoint after 2 epochs" in text2
    pd.testing.assert_frame_equal(pd.read_csv(lines["metrics"]), table)
    again, _ = load_model(tmp_path / "model.pt")
    for k, v in model.state_dict().items():
        assert (again.state_dict()[k] == v).all(), k


def test_with_masks_a_training_scene_keeps_the_simulated_segmenters_consistent_masks(tmp_path):
    from flows.config import compose
    from flows.train import build_samples
    from tasks.nn.network_config import network_config

    cfg = compose([*TINY_SCENES, "runner.progress=false", f"paths.store={tmp_path / 'store'}",
                   f"paths.outputs={tmp_path / 'out'}"], config_name="train")
    (plain,) = build_samples(cfg, [11], network_config("tiny"), str(tmp_path / "out"))
    (s,) = build_samples(cfg, [11], network_config("tiny"), str(tmp_path / "out"), with_masks=True)
    assert plain.mask_keyframes is None
    kf, mk = s.keyframes, s.mask_keyframes
    assert len(mk) == len(kf) == 4 and (mk.poses == kf.poses).all() and (mk.depth == kf.depth).all()
    assert set(kf.probabilities.ravel()) <= {0.0, 1.0}  # ground truth: certain where labelled
    assert 0.0 < mk.probabilities.max() <= 1.0 and mk.probabilities.min() >= 0.0
    labelled = (mk.labels > 0) & (kf.labels > 0)
    agree = (mk.labels == kf.labels)[labelled].mean()
    assert 0.3 < agree < 1.0  # the masks are a segmenter's: mostly right, not the ground truth
