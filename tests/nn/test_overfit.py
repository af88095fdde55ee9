"""The 3D branch fits one scene (issue 14's sanity check, a fast version of
``benchmarks/overfit.py``): the sparse U-Net's down/up-sampling reaches every voxel, the loss
goes down, and with ``constant_input`` geometry alone (constant colour) is enough to fit."""

import numpy as np
import torch
import torch.nn.functional as F

from tasks.nn.minkunet import MinkUNet, minkunet_config
from tasks.nn.sparse import SparseTensor
from tasks.nn.training import class_weights
from tests.nn.toy import fresh, toy_scene


def fit_accuracy(x: SparseTensor, targets: torch.Tensor, iterations: int, **config) -> tuple:
    """Train-mode fit of a tiny MinkUNet to one scene; (eval-mode voxel accuracy, losses)."""
    torch.manual_seed(0)
    net = MinkUNet(minkunet_config("tiny", **config)).train()
    opt = torch.optim.SGD(net.parameters(), lr=0.05, momentum=0.9, weight_decay=1e-4)
    losses = []
    for _ in range(iterations):
        loss = F.cross_entropy(net(fresh(x)).feats, targets, ignore_index=-100)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    net.eval()
    with torch.no_grad():
        out = net(fresh(x))
    assert torch.equal(out.coords, x.coords)  # logits come back on every input voxel
    ok = targets >= 0
    return float((out.feats.argmax(1)[ok] == targets[ok]).float().mean()), losses


def test_one_scene_overfit_with_colour():
    s = toy_scene()
    acc, losses = fit_accuracy(s.voxels, s.targets, 40)
    assert losses[-1] < 0.2 * losses[0]
    assert acc >= 0.95


def test_geometry_alone_needs_the_constant_channel():
    s = toy_scene()
    grey = s.voxels.replace(torch.zeros_like(s.voxels.feats))  # colour carries nothing
    # 80 iterations, not 40: at 40 the fit is still climbing (0.94-0.95), and where it crosses 0.95
    # moves with the CPU's float rounding (AVX-512 against AVX2 kernels); at 80 it is at 0.9996
    acc, losses = fit_accuracy(grey, s.targets, 80, constant_input=True)
    assert acc >= 0.95
    # without it the zero input stays zero through every BatchNorm + ReLU: the network is dead
    # and predicts one class everywhere (the final layer's bias)
    dead, _ = fit_accuracy(grey, s.targets, 10)
    majority = torch.bincount(s.targets[s.targets >= 0]).max().item() / (s.targets >= 0).sum().item()
    assert dead <= majority + 1e-6 < acc


def test_constant_input_default_keeps_the_stem():
    assert MinkUNet(minkunet_config("tiny")).conv0p1s1.kernel.shape[1] == 3
    assert MinkUNet(minkunet_config("tiny", constant_input=True)).conv0p1s1.kernel.shape[1] == 4


def test_class_weights_mean_one_and_inverse_order():
    class S:  # the only field class_weights reads
        def __init__(self, t):
            self.targets = np.asarray(t)

    samples = [S([0] * 90 + [1] * 9 + [2] + [-100] * 5)]
    assert class_weights(samples, 0.0) is None
    w = class_weights(samples, 0.5).numpy()
    f = np.array([0.9, 0.09, 0.01])
    assert np.isclose((w[:3] * f).sum(), 1.0)
    assert w[0] < w[1] < w[2] and np.all(w[3:] == 0)
    assert np.isclose(w[2] / w[0], np.sqrt(90.0))
