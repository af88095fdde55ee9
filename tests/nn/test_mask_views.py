"""Training with a segmenter's masks as views (``TrainParams.mask_views``): in a share of the
iterations a scene's views are its consistent masks instead of its ground-truth labels, so that
the network meets wrong masks in training (issue 14, item 2)."""

import dataclasses

import numpy as np
import pytest
import torch

from tasks.nn.augment import NO_AUGMENT
from tasks.nn.sp_block import SemanticReconNet
from tasks.nn.training import Keyframes, TrainParams, scene_views, train, training_views
from tests.nn.test_training import TINY, toy_sample

MASK_LABEL = 7  # every pixel of the toy's "masks" says picture: a view from them is easy to tell


@pytest.fixture(scope="module")
def sample():
    s = toy_sample(0)
    kf = s.keyframes
    masks = Keyframes(np.full_like(kf.labels, MASK_LABEL), np.full(kf.labels.shape, 0.6, np.float32),
                      kf.poses, kf.camera, kf.depth)
    return dataclasses.replace(s, mask_keyframes=masks)


def _from_masks(views) -> bool:
    return bool((views.labels == MASK_LABEL).all())


def test_a_share_of_the_iterations_sees_the_masks(sample):
    model = SemanticReconNet(TINY)
    gen = torch.Generator().manual_seed(0)
    params = TrainParams(augment=NO_AUGMENT, num_views=2, mask_views=0.3)
    seen = [_from_masks(training_views(model, sample, params, gen)) for _ in range(300)]
    assert 0.2 < np.mean(seen) < 0.4
    never = TrainParams(augment=NO_AUGMENT, num_views=2)
    assert not any(_from_masks(training_views(model, sample, never, gen)) for _ in range(50))
    always = dataclasses.replace(never, mask_views=1.0)
    assert all(_from_masks(training_views(model, sample, always, gen)) for _ in range(20))


def test_off_draws_nothing_so_earlier_runs_keep_their_random_streams(sample):
    model = SemanticReconNet(TINY)
    a, b = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    v = training_views(model, sample, TrainParams(augment=NO_AUGMENT, num_views=2), a)
    w = scene_views(model, sample, 2, "random", b)
    assert torch.equal(v.labels, w.labels) and torch.equal(a.get_state(), b.get_state())


def test_masks_must_be_of_the_same_keyframes(sample):
    kf = sample.mask_keyframes
    moved = Keyframes(kf.labels, kf.probabilities, kf.poses + 1.0, kf.camera, kf.depth)
    with pytest.raises(ValueError, match="not the label keyframes"):
        dataclasses.replace(sample, mask_keyframes=moved)


def test_a_run_with_mask_views_needs_each_scenes_masks_and_records_the_share(sample, tmp_path):
    unmasked = dataclasses.replace(sample, name="toy-unmasked", mask_keyframes=None)
    params = TrainParams(augment=NO_AUGMENT, epochs=1, num_views=2, mask_views=0.5, progress=False)
    with pytest.raises(ValueError, match="toy-unmasked"):
        train(TINY, [sample, unmasked], [], params, str(tmp_path), resume=False)
    assert params.identity()["mask_views"] == 0.5
    assert "mask_views" not in TrainParams().identity()  # the runs before the option resume as they were
    with pytest.raises(ValueError, match="mask_views"):
        TrainParams(mask_views=1.5)


def test_the_3d_branch_alone_ignores_the_share(sample, tmp_path):
    unmasked = dataclasses.replace(sample, mask_keyframes=None)
    params = TrainParams(augment=NO_AUGMENT, epochs=1, num_views=2, mask_views=0.5, progress=False)
    res = train(dataclasses.replace(TINY, use_2d=False), [unmasked], [], params, str(tmp_path), resume=False)
    assert np.isfinite(res.metrics["train_loss"].iloc[0])
