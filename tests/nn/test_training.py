"""Training of SemanticReconNet (tasks/nn/training.py): it learns a toy room, a killed run resumes
to the same weights and metrics as an uninterrupted one, and the checkpoint guards its run."""

import numpy as np
import pandas as pd
import pytest
import torch

from tasks.geometry.camera import PinholeCamera
from tasks.nn.network_config import network_config
from tasks.nn.scene_inputs import IGNORE_INDEX, VoxelInput
from tasks.nn.toy_scene import make_toy_scene
from tasks.nn.augment import NO_AUGMENT
from tasks.nn.training import (METRIC_COLUMNS, Augment, Keyframes, SceneSample, TrainParams,
                               augment_sample, collate, train, voxel_confusion)

ROOM = ((0.0, 0.0, 0.0), (2.4, 2.0, 2.2))  # ~3800 voxels: an iteration is ~0.1 s
TINY = network_config("tiny")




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
    params = TrainParams(augment=NO_AUGMENT, epochs=6, num_views=3, progress=False)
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
    params = TrainParams(augment=NO_AUGMENT, epochs=2, num_views=2, checkpoint_every=2, seed=3, progress=False)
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
    params = TrainParams(augment=NO_AUGMENT, epochs=1, num_views=2, progress=False)
    first = train(TINY, scenes[:2], [], params, str(tmp_path))
    again = train(TINY, scenes[:2], [], params, str(tmp_path))
    assert again.resumed_from == (1, 0)
    for k, v in first.model.state_dict().items():
        assert torch.equal(v, again.model.state_dict()[k])
    with pytest.raises(ValueError, match="different training run"):
        train(TINY, scenes[:2], [], TrainParams(augment=NO_AUGMENT, epochs=1, lr=0.02, progress=False), str(tmp_path))


def test_batches_of_scenes_keep_each_scene_its_batch_index_and_views(scenes, tmp_path):
    views = [s.keyframes.views(np.array([0, 1]), TINY) for s in scenes[:2]]
    x, targets, v = collate(scenes[:2], views)
    n0 = len(scenes[0].voxels)
    assert x.coords[:n0, 0].eq(0).all() and x.coords[n0:, 0].eq(1).all()
    assert len(targets) == n0 + len(scenes[1].voxels)
    assert v.batch.tolist() == [0, 0, 1, 1]
    params = TrainParams(augment=NO_AUGMENT, epochs=1, num_views=2, batch_scenes=2, progress=False)
    res = train(TINY, scenes, [], params, str(tmp_path), resume=False)
    assert res.metrics["iterations"].tolist() == [2]  # 3 scenes in batches of 2


def test_voxel_confusion_ignores_untargeted_voxels_and_counts_by_scannet_rules():
    target = np.array([0, 0, 1, IGNORE_INDEX, 2])
    pred = np.array([0, 1, 1, 5, 2])
    conf = voxel_confusion(pred, target)
    assert conf.shape == (20, 21) and conf.sum() == 4  # the ignored voxel counts nowhere
    assert conf[0, 0] == 1 and conf[0, 1] == 1 and conf[1, 1] == 1 and conf[2, 2] == 1


AUGMENT = Augment(rotate=True, scale=0.1, color_shift=0.1, color_noise=0.02, color_drop=0.5,
                  random_view_count=True)


def _seen_label_accuracy(sample, views):
    """Share of targeted voxels (seen by a view) whose pixel label (first view that sees it) is
    their target: rotation / scale must keep voxels and poses consistent."""
    from tasks.nn.scene_inputs import nyu40_to_train_ids
    from tasks.nn.sp_block import project_to_view, voxel_centres

    sp = TINY.sp_block
    coords = torch.as_tensor(sample.voxels.coords)
    centres = voxel_centres(coords, 1, sp.voxel_size, sp.origin)
    seen = torch.zeros(len(coords), dtype=torch.bool)
    lab = torch.zeros(len(coords), dtype=torch.long)
    K = views.intrinsics
    for k in range(len(views)):
        idx, cam = project_to_view(centres, views.poses[k], K[k], views.labels[k], views.depth[k],
                                   sp.depth_tolerance * sp.voxel_size, sp.min_depth)
        z = cam[:, 2]
        u = (K[k, 0, 0] * cam[:, 0] / z + K[k, 0, 2]).round().long()
        v = (K[k, 1, 1] * cam[:, 1] / z + K[k, 1, 2]).round().long()
        new = ~seen[idx]
        lab[idx[new]] = views.labels[k][v, u][new]
        seen[idx] = True
    t = torch.as_tensor(sample.targets)
    tid = torch.as_tensor(nyu40_to_train_ids(lab.numpy()))
    m = seen & (t >= 0)
    return float((tid[m] == t[m]).float().mean()), float(m.float().mean())


def test_augmentation_moves_voxels_and_views_together(scenes):
    s = scenes[0]
    views = s.keyframes.views(np.arange(len(s.keyframes)), TINY)
    acc0, seen0 = _seen_label_accuracy(s, views)
    geo = Augment(rotate=True, scale=0.1)
    for seed in range(3):
        a, av = augment_sample(s, views, geo, TINY, torch.Generator().manual_seed(seed))
        assert not np.array_equal(a.voxels.coords, s.voxels.coords)  # it did move
        acc, seen = _seen_label_accuracy(a, av)
        assert acc > acc0 - 0.1 and seen > 0.5 * seen0, (acc0, acc, seen0, seen)
        assert torch.allclose(av.poses[:, :3, :3].transpose(1, 2) @ av.poses[:, :3, :3],
                              torch.eye(3, dtype=av.poses.dtype).expand(len(av), 3, 3), atol=1e-5)
    # colour drop: one colour for the whole scene; inputs untouched
    feats = s.voxels.feats.copy()
    a, _ = augment_sample(s, views, Augment(rotate=False, scale=0.0, color_drop=1.0), TINY, torch.Generator().manual_seed(0))
    assert np.allclose(a.voxels.feats, a.voxels.feats[0]) and np.array_equal(s.voxels.feats, feats)


def test_an_augmented_killed_run_resumes_bit_for_bit(scenes, tmp_path):
    params = TrainParams(epochs=2, num_views=3, checkpoint_every=2, seed=5, progress=False,
                         augment=AUGMENT)
    whole = train(TINY, scenes, scenes[:1], params, str(tmp_path / "whole"), resume=False)
    with pytest.raises(Kill):
        train(TINY, scenes, scenes[:1], params, str(tmp_path / "cut"),
              on_iteration=kill_after(1, 1))
    resumed = train(TINY, scenes, scenes[:1], params, str(tmp_path / "cut"), resume=True)
    for k, v in whole.model.state_dict().items():
        assert torch.equal(v, resumed.model.state_dict()[k]), k
    cols = [c for c in METRIC_COLUMNS if c != "seconds"]
    pd.testing.assert_frame_equal(whole.metrics[cols], resumed.metrics[cols])
    plain = train(TINY, scenes, scenes[:1], TrainParams(augment=NO_AUGMENT, epochs=2, num_views=3, seed=5,
                                                        progress=False), str(tmp_path / "plain"))
    a, b = plain.model.state_dict(), whole.model.state_dict()
    assert any(not torch.equal(a[k], b[k]) for k in a)  # augmentation changed the run


def test_the_train_config_documents_and_enables_each_augmentation():
    from flows.config import compose
    from flows.train import augment_params, train_params

    cfg = compose(["runner.progress=false"], config_name="train")
    aug = augment_params(cfg.train.augment)
    assert set(cfg.train.augment) == {f.name for f in __import__("dataclasses").fields(Augment)}
    assert aug == Augment(rotate=True, scale=0.1)  # the recipe of checkpoints/synthetic_small.pt
    assert train_params(cfg.train).augment == aug
    on = compose(["runner.progress=false", "train.augment.color_drop=0.5",
                  "train.augment.random_view_count=true"], config_name="train")
    assert augment_params(on.train.augment).colour and augment_params(on.train.augment).random_view_count
    off = compose(["runner.progress=false", "train.augment.rotate=false", "train.augment.scale=0",
                   "train.augment.color_shift=0", "train.augment.color_noise=0",
                   "train.augment.color_drop=0", "train.augment.random_view_count=false"],
                  config_name="train")
    assert augment_params(off.train.augment) == NO_AUGMENT == augment_params(None)


def test_lr_schedules_and_their_run_identity():
    const = TrainParams(epochs=4)
    assert "lr_schedule" not in const.identity() and "epochs" not in const.identity()  # as before
    assert [const.lr_at(i, 8) for i in (0, 7)] == [0.01, 0.01]
    poly, cos = TrainParams(epochs=4, lr_schedule="poly"), TrainParams(epochs=4, lr_schedule="cosine")
    assert poly.identity()["epochs"] == 4 and poly.identity()["lr_schedule"] == "poly"
    assert poly.lr_at(0, 8) == 0.01 and np.isclose(poly.lr_at(4, 8), 0.01 * 0.5 ** 0.9)
    assert np.isclose(cos.lr_at(4, 8), 0.005) and cos.lr_at(8, 8) < 1e-12
    with pytest.raises(ValueError, match="lr_schedule"):
        TrainParams(lr_schedule="step")


def test_a_poly_schedule_run_with_the_fine_route_resumes_bit_for_bit(scenes, tmp_path):
    from dataclasses import replace

    net = replace(TINY, sp_block=replace(TINY.sp_block, fine_route="head", fine_init=4.0))
    params = TrainParams(augment=NO_AUGMENT, epochs=2, num_views=2, checkpoint_every=1, seed=7, progress=False,
                         lr_schedule="poly")
    whole = train(net, scenes[:2], [], params, str(tmp_path / "whole"), resume=False)
    with pytest.raises(Kill):  # mid-schedule: lr(2 of 4) differs from lr(0) and lr(3)
        train(net, scenes[:2], [], params, str(tmp_path / "cut"), on_iteration=kill_after(1, 1))
    resumed = train(net, scenes[:2], [], params, str(tmp_path / "cut"), resume=True)
    assert resumed.resumed_from == (1, 1)
    for k, v in whole.model.state_dict().items():
        assert torch.equal(v, resumed.model.state_dict()[k]), k
    with pytest.raises(ValueError, match="different training run"):  # tied to its epoch count
        train(net, scenes[:2], [], replace(params, epochs=3), str(tmp_path / "whole"))


class _Payload:
    """A pickle that creates a file when unpickled: what a planted last.pt could do."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        import pathlib

        return pathlib.Path.touch, (pathlib.Path(self.marker),)


def test_a_planted_last_pt_is_refused_and_its_code_never_runs(scenes, tmp_path):
    from tasks.nn.training import STATE_FILE

    marker = tmp_path / "pwned"
    torch.save({"version": "1", "identity": _Payload(marker)}, tmp_path / "payload.pt")
    torch.load(tmp_path / "payload.pt", weights_only=False)  # a full unpickler runs it ...
    assert marker.exists()
    marker.unlink()
    out = tmp_path / "run"
    out.mkdir()
    (out / STATE_FILE).write_bytes((tmp_path / "payload.pt").read_bytes())
    params = TrainParams(augment=NO_AUGMENT, epochs=1, num_views=2, progress=False)
    with pytest.raises(ValueError, match=r"last\.pt: refusing to load .*resume=false"):
        train(TINY, scenes[:1], [], params, str(out), resume=True)
    assert not marker.exists()  # ... the resume path does not


def test_last_pt_holds_only_what_weights_only_loads(scenes, tmp_path):
    from tasks.nn.training import STATE_FILE

    params = TrainParams(augment=NO_AUGMENT, epochs=1, num_views=2, checkpoint_every=1, progress=False)
    train(TINY, scenes[:1], [], params, str(tmp_path))
    state = torch.load(tmp_path / STATE_FILE, weights_only=True)
    assert set(state) >= {"model", "optimizer", "generator", "torch_rng", "run"}
