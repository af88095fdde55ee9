"""The 3D branch's norms per scene (``MinkUNetConfig.norm="scene"``): trained one scene per
iteration, BatchNorm normalises each scene by its own statistics in training and by one running
average at test; a scene norm does the first in both (issue 14, item 1)."""

import dataclasses

import pytest
import torch

from tasks.nn.checkpoints import load_model, save_checkpoint
from tasks.nn.network_config import network_config
from tasks.nn.sparse import SparseBatchNorm
from tasks.nn.sparse_layers import scene_norm
from tasks.nn.sparse_tensor import SparseTensor
from tasks.nn.sp_block import SemanticReconNet


def _tensor(feats, batch):
    n = len(feats)
    coords = torch.stack([batch, torch.arange(n), torch.zeros(n, dtype=torch.long), torch.zeros(n, dtype=torch.long)], 1)
    return SparseTensor(feats, coords)


def test_one_scene_is_normalised_as_train_mode_batchnorm_and_the_running_averages_stay():
    torch.manual_seed(0)
    x = _tensor(torch.randn(50, 4) * 3 + 1, torch.zeros(50, dtype=torch.long))
    bn = SparseBatchNorm(4)
    torch.nn.init.uniform_(bn.weight)
    torch.nn.init.uniform_(bn.bias)
    want = bn(x).feats  # training mode: batch statistics (and the running averages move)
    scene = SparseBatchNorm(4)
    scene.load_state_dict(bn.state_dict())
    scene.per_scene = True
    before = scene.running_mean.clone()
    for mode in (True, False):  # training and test alike
        scene.train(mode)
        assert torch.allclose(scene(x).feats, want, atol=1e-5)
    assert torch.equal(scene.running_mean, before)


def test_each_scene_of_a_batch_gets_its_own_statistics():
    torch.manual_seed(1)
    a, b = torch.randn(30, 3), torch.randn(20, 3) * 5 - 2
    w, bias = torch.rand(3), torch.rand(3)
    both = scene_norm(torch.cat([a, b]), torch.cat([torch.zeros(30), torch.ones(20)]).long(), w, bias, 1e-5)
    one = lambda f: scene_norm(f, torch.zeros(len(f), dtype=torch.long), w, bias, 1e-5)  # noqa: E731
    assert torch.allclose(both[:30], one(a), atol=1e-5) and torch.allclose(both[30:], one(b), atol=1e-5)


def test_the_sn_presets_set_the_3d_branchs_norms_and_round_trip_through_a_checkpoint(tmp_path):
    cfg = network_config("tiny-3d-sn")
    assert cfg.minkunet.norm == "scene" and not cfg.use_2d and cfg.name == "tiny-3d-sn"
    assert network_config("tiny").minkunet.norm == "batch"
    model = SemanticReconNet(cfg)
    norms = [m for m in model.unet.modules() if isinstance(m, SparseBatchNorm)]
    assert norms and all(m.per_scene for m in norms)
    save_checkpoint(tmp_path / "m.pt", model, cfg)
    again, meta = load_model(tmp_path / "m.pt")
    assert meta["config"].minkunet.norm == "scene"
    assert all(m.per_scene for m in again.unet.modules() if isinstance(m, SparseBatchNorm))
    with pytest.raises(ValueError, match="norm"):
        dataclasses.replace(cfg.minkunet, norm="group")
