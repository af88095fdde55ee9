"""Training of SemanticReconNet (tasks/nn/training.py): it learns a toy room, a killed run resumes
to the same weights and metrics as an uninterrupted one, and the checkpoint guards its run."""

import numpy as np
import pandas as pd
import pytest
import torch

from tasks.camera import PinholeCamera
from tasks.nn.network_config import network_config
from tasks.nn.scene_inputs import IGNORE_INDEX, VoxelInput
from tasks.nn.toy_scene import make_toy_scene
from tasks.nn.training import (METRIC_COLUMNS, Keyframes, SceneSample, TrainParams, collate,
                               train, voxel_confusion)

ROOM = ((0.0, 0.0, 0.0), (2.4, 2.0, 2.2))  # ~3800 voxels: an iteration is ~0.1 s
TINY = network_config("tiny")


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """One intra-op thread (small tensors on shared cores; also what makes runs comparable)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def toy_sample(seed: int, num_views: int = 4) -> SceneSample:
    """A toy room as a training sample: its voxels (colour - 0.5, as voxelize_points), targets and
    ray-cast views at tiny's 48x64, probability 0.9 on labelled pixels."""
    t = make_toy_scene(voxel_size=0.1, num_views=num_views, image_hw=TINY.image_size, room=ROOM,
                       seed=seed)
    v = t.views
    labels = v.labels.numpy()
    h, w = labels.shape[1:]
    keyframes = Keyframes(labels, np.where(labels > 0, 0.9, 0.0).astype(np.float32),
                          v.poses.double().numpy(),
                          PinholeCamera.from_K(v.intrinsics[0].numpy(), w, h), v.depth.numpy())
    n = len(t.targets)
    vox = VoxelInput(t.voxels.coords.numpy(), t.voxels.feats.numpy() - 0.5, np.arange(n), 0.1,
                     np.zeros(3))
    return SceneSample(f"toy{seed}", vox, t.targets.numpy(), keyframes)


@pytest.fixture(scope="module")
def scenes():
    return [toy_sample(s) for s in (0, 1, 2)]


def test_loss_decreases_when_overfitting_one_scene(scenes, tmp_path):
    params = TrainParams(epochs=6, num_views=3, progress=False)
    res = train(TINY, scenes[:1], [], params, str(tmp_path), resume=False)
    loss = res.metrics["train_loss"].to_numpy()
    assert list(res.metrics.columns) == list(METRIC_COLUMNS)
    assert len(loss) == 6 and np.all(np.isfinite(loss))
    assert loss[-1] < 0.75 * loss[0]
    assert res.metrics["train_miou"].iloc[-1] > res.metrics["train_miou"].iloc[0]
    on_disk = pd.read_csv(tmp_path / "metrics.csv")
    assert np.allclose(on_disk["train_loss"], loss)


class Kill(Exception):
    pass


def kill_after(epoch: int, step: int):
    def callback(e, s, loss):
        if (e, s) == (epoch, step):
            raise Kill
    return callback


@pytest.mark.parametrize("kill_at", [(1, 1), (1, 2), (1, 3)],
                         ids=["between-checkpoints", "at-a-checkpoint", "before-the-epoch-checkpoint"])
def test_a_killed_run_resumes_to_the_uninterrupted_weights_and_table(scenes, tmp_path, kill_at):
    """3 scenes (3 iterations an epoch), 2 epochs, a checkpoint every 2 iterations and at each
    epoch end: killed after iteration 1 (resumes from the epoch start and redoes it), 2 (just
    checkpointed) or 3 (before the epoch's evaluation and checkpoint), the resumed run ends equal."""
    params = TrainParams(epochs=2, num_views=2, checkpoint_every=2, seed=3, progress=False)
    whole = train(TINY, scenes, scenes[:1], params, str(tmp_path / "whole"), resume=False)
    with pytest.raises(Kill):
        train(TINY, scenes, scenes[:1], params, str(tmp_path / "cut"), on_iteration=kill_after(*kill_at))
    resumed = train(TINY, scenes, scenes[:1], params, str(tmp_path / "cut"), resume=True)
    assert resumed.resumed_from is not None and resumed.resumed_from[0] == kill_at[0]
    a, b = whole.model.state_dict(), resumed.model.state_dict()
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    cols = [c for c in METRIC_COLUMNS if c != "seconds"]  # wall time is the one column that differs
    pd.testing.assert_frame_equal(whole.metrics[cols], resumed.metrics[cols])
    on_disk = pd.read_csv(tmp_path / "cut" / "metrics.csv")
    pd.testing.assert_frame_equal(pd.read_csv(tmp_path / "whole" / "metrics.csv")[cols], on_disk[cols])


def test_a_finished_run_resumed_trains_nothing_and_a_different_run_is_refused(scenes, tmp_path):
    params = TrainParams(epochs=1, num_views=2, progress=False)
    first = train(TINY, scenes[:2], [], params, str(tmp_path))
    again = train(TINY, scenes[:2], [], params, str(tmp_path))
    assert again.resumed_from == (1, 0)
    for k, v in first.model.state_dict().items():
        assert torch.equal(v, again.model.state_dict()[k])
    with pytest.raises(ValueError, match="different training run"):
        train(TINY, scenes[:2], [], TrainParams(epochs=1, lr=0.02, progress=False), str(tmp_path))


def test_batches_of_scenes_keep_each_scene_its_batch_index_and_views(scenes, tmp_path):
    views = [s.keyframes.views(np.array([0, 1]), TINY) for s in scenes[:2]]
    x, targets, v = collate(scenes[:2], views)
    n0 = len(scenes[0].voxels)
    assert x.coords[:n0, 0].eq(0).all() and x.coords[n0:, 0].eq(1).all()
    assert len(targets) == n0 + len(scenes[1].voxels)
    assert v.batch.tolist() == [0, 0, 1, 1]
    params = TrainParams(epochs=1, num_views=2, batch_scenes=2, progress=False)
    res = train(TINY, scenes, [], params, str(tmp_path), resume=False)
    assert res.metrics["iterations"].tolist() == [2]  # 3 scenes in batches of 2


def test_voxel_confusion_ignores_untargeted_voxels_and_counts_by_scannet_rules():
    target = np.array([0, 0, 1, IGNORE_INDEX, 2])
    pred = np.array([0, 1, 1, 5, 2])
    conf = voxel_confusion(pred, target)
    assert conf.shape == (20, 21) and conf.sum() == 4  # the ignored voxel counts nowhere
    assert conf[0, 0] == 1 and conf[0, 1] == 1 and conf[1, 1] == 1 and conf[2, 2] == 1
