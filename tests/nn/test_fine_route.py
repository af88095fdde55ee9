"""The finest-level route of the views (``SPBlockConfig.fine_route``, beyond the paper): the
views' encoded images projected into the stride-1 voxels under the B_k rule, pooled over views
(mean, max, count), concatenated before the classifier ("head") or to encoder level 0 ("skip")."""

from dataclasses import replace

import pytest
import torch
import torch.nn.functional as F

from tasks.nn.checkpoints import config_from_dict, config_to_dict, load_model, save_checkpoint
from tasks.nn.network_config import FINE_LEVEL, network_config
from tasks.nn.sp_block import SemanticReconNet, SurfacePoints, project_to_view, voxel_centres
from tests.nn.toy import fresh

ROUTES = ("head", "skip")
C = 42  # the one-hot encoding: 41 NYU40 ids + probability


def tiny(route: str, seed: int = 0, init: float = 0.0) -> SemanticReconNet:
    cfg = network_config("tiny")
    torch.manual_seed(seed)
    return SemanticReconNet(replace(cfg, sp_block=replace(cfg.sp_block, fine_route=route,
                                                          fine_init=init)))


def test_presets_and_channels():
    assert network_config("paper").fine_route == "none"  # the paper's network stays the paper's
    assert network_config("small").fine_route == "none"
    fine = network_config("small-fine")
    assert fine.fine_route == "head" and fine.fine_channels == 2 * C + 1
    assert fine.sp_block.fine_init > 0 and network_config("small-fine-rand").sp_block.fine_init == 0
    assert fine.head_channels == 2 * C + 1 and fine.extra_channels[0] == 0
    skip = network_config("small-fine-skip")
    assert skip.head_channels == 0 and skip.extra_channels[0] == 2 * C + 1
    three_d = network_config("small-fine-3d")
    assert three_d.fine_route == "none" and three_d.head_channels == 0
    assert sum(three_d.extra_channels) == 0
    with pytest.raises(ValueError, match="fine_route"):
        replace(fine.sp_block, fine_route="everywhere")
    with pytest.raises(ValueError, match="fine_init"):
        replace(fine.sp_block, fine_route="skip")  # the init is the classifier's


@pytest.mark.parametrize("route", ROUTES)
def test_shapes_and_stages_equal_forward(scene, route):
    model = tiny(route).eval()
    sp = model.sp_block
    assert sp.levels == (4, 3, 2, 1, FINE_LEVEL)
    with torch.no_grad():
        whole = model(fresh(scene.voxels), scene.views).feats
        fmaps = [f.clone() for f in sp.feature_pyramid(scene.views)]
        volumes = sp.project(fresh(scene.voxels), scene.views, fmaps)
        volumes = {lvl: tuple(t.clone() for t in v) for lvl, v in volumes.items()}
        pooled = sp.fuse(fresh(scene.voxels), volumes)
        z = fresh(scene.voxels)
        parts = model.decode(z, sp.extras(z, {k: p.clone() for k, p in pooled.items()})).feats
    n = len(scene.voxels)
    assert whole.shape == (n, 20) and pooled[FINE_LEVEL].shape == (n, 2 * C + 1)
    rows, view, feats = volumes[FINE_LEVEL]
    assert feats.shape == (len(rows), C) and view.max() < len(scene.views)
    assert torch.allclose(parts, whole, atol=1e-6)


@pytest.mark.parametrize("route", ROUTES)
def test_gradients_reach_the_weights_that_read_the_route(scene, route):
    model = tiny(route).train()
    out = model(fresh(scene.voxels), scene.views)
    F.cross_entropy(out.feats, scene.targets, ignore_index=-100).backward()
    if route == "head":  # the classifier's rows for the route's channels
        g = model.unet.final.kernel.grad  # (1, C_in, C_out): the route's channels are last
        assert g.shape[1] == model.unet.config.planes[7] + 2 * C + 1
        assert g[:, -(2 * C + 1):].abs().sum() > 0
    else:  # the last decoder block's first convolution reads them after the stem's channels
        g = model.unet.block8[0].conv1.kernel.grad
        lo = model.unet.config.planes[7] + model.unet.config.init_dim
        assert g.shape[1] == lo + 2 * C + 1 and g[:, lo:].abs().sum() > 0
    assert all(p.grad is not None for p in model.parameters())


def test_only_voxels_in_some_b_k_get_features_and_they_read_their_pixel(scene):
    model = tiny("head").eval()
    sp, views, x = model.sp_block, scene.views, fresh(scene.voxels)
    with torch.no_grad():
        pooled = sp.fuse(x, sp.project(x, views, sp.feature_pyramid(views)))[FINE_LEVEL]
    centres = voxel_centres(x.coords, 1, 0.1)
    count = torch.zeros(len(x.coords))
    first = torch.full((len(x.coords),), -1, dtype=torch.long)
    for k in range(len(views)):  # B_k at stride 1, by the SP-Block's own test
        idx, cam = project_to_view(centres, views.poses[k], views.intrinsics[k], views.labels[k],
                                   views.depth[k], 0.1, sp.config.min_depth)
        count[idx] += 1
        K = views.intrinsics[k].double()
        u = torch.floor(K[0, 0] * cam[:, 0] / cam[:, 2] + K[0, 2] + 0.5).long()
        v = torch.floor(K[1, 1] * cam[:, 1] / cam[:, 2] + K[1, 2] + 0.5).long()
        new = first[idx] < 0
        first[idx[new]] = views.labels[k][v, u][new]
    seen = count > 0
    assert 0 < seen.sum() < len(seen)  # some voxels are seen, some (ceiling, occluded) not
    assert torch.equal(pooled[~seen], torch.zeros_like(pooled[~seen]))  # outside every B_k: 0
    assert torch.equal(pooled[:, -1], count)  # the count of seeing views
    mean_onehot = pooled[seen, :C - 1]
    assert torch.allclose(mean_onehot.sum(1), torch.ones(int(seen.sum())))
    once = count[seen] == 1  # seen by one view: its label is the pixel's
    assert torch.equal(mean_onehot[once].argmax(1), first[seen][once])
    assert (pooled[seen, C:2 * C] >= pooled[seen, :C]).all()  # max over views >= mean


def test_fine_init_starts_the_classifier_at_the_pixel_lookup(scene):
    """With a large fine_init an untrained network labels every seen voxel with the train id of
    its views' majority NYU40 label; the route's other classifier weights start at 0."""
    from tasks.nn.scene_inputs import nyu40_to_train_ids

    model = tiny("head", init=100.0).eval()
    base = model.unet.config.planes[7]
    k = model.unet.final.kernel[0, base:]
    assert k[C:].abs().sum() == 0 and (k[:C - 1] == 100).sum() == 20  # 20 ids map to train ids
    x = fresh(scene.voxels)
    with torch.no_grad():
        sp = model.sp_block
        pooled = sp.fuse(x, sp.project(x, scene.views, sp.feature_pyramid(scene.views)))
        pred = model.decode(x, sp.extras(x, pooled)).feats.argmax(1)
    fine = pooled[FINE_LEVEL]
    lookup = torch.as_tensor(nyu40_to_train_ids(fine[:, :C - 1].argmax(1).numpy()))
    ok = (fine[:, -1] > 0) & (lookup >= 0) & (fine[:, :C - 1].max(1).values > 0.5)
    assert ok.sum() > 100 and torch.equal(pred[ok], lookup[ok])


def test_no_views_give_zeros(scene):
    model = tiny("head").eval()
    with torch.no_grad():
        pooled = model.sp_block.fuse(fresh(scene.voxels), None)
        a = model(fresh(scene.voxels), None).feats
    assert pooled[FINE_LEVEL].abs().sum() == 0 and torch.isfinite(a).all()


def test_checkpoints_carry_the_route_and_old_ones_load(tmp_path):
    model = tiny("head")
    loaded, meta = load_model(save_checkpoint(tmp_path / "fine.pt", model))
    assert meta["config"].fine_route == "head" and loaded.config == model.config
    # a checkpoint written before the option existed has neither field: it loads as "none"
    d = config_to_dict(network_config("tiny"))
    del d["sp_block"]["fine_route"], d["minkunet"]["head_extra_channels"]
    old = config_from_dict(d)
    assert old == network_config("tiny") and old.fine_route == "none"
    shipped, _ = load_model("checkpoints/synthetic_small.pt")
    assert shipped.config.name in ("small", "small-fine", "small-fine-pts")
    # fine_sampling came later: left out at its old default (so older files' digests and
    # training identities stay), written when it is "points"
    assert "fine_sampling" not in config_to_dict(network_config("small-fine"))["sp_block"]
    pts = network_config("small-fine-pts")
    assert pts.sp_block.fine_sampling == "points" and config_from_dict(config_to_dict(pts)) == pts
    with pytest.raises(ValueError, match="fine_sampling"):
        replace(pts.sp_block, fine_sampling="corners")


def points_model(init: float = 0.0) -> SemanticReconNet:
    cfg = network_config("tiny")
    torch.manual_seed(0)
    return SemanticReconNet(replace(cfg, sp_block=replace(cfg.sp_block, fine_route="head",
                                                          fine_init=init, fine_sampling="points")))


def test_points_sampling_with_one_point_at_each_centre_equals_centre_sampling(scene):
    """fine_sampling="points" projects the surface points instead of the voxel centres: given
    exactly the centres as points, the route's features are those of centre sampling."""
    x = fresh(scene.voxels)
    centres = SurfacePoints(voxel_centres(x.coords, 1, 0.1), torch.arange(len(x.coords)))
    with torch.no_grad():
        a = tiny("head").sp_block
        b = points_model().sp_block
        pa = a.fuse(x, a.project(x, scene.views, a.feature_pyramid(scene.views)))[FINE_LEVEL]
        pb = b.fuse(x, b.project(x, scene.views, b.feature_pyramid(scene.views), surface=centres))
    assert torch.equal(pa, pb[FINE_LEVEL])


def test_points_sampling_reads_the_pixels_of_the_points_and_counts_views_once(scene):
    """A voxel's route features are the mean / max over its (point, view) pairs in B_k, the
    count that of distinct views; voxels whose points no view sees get 0."""
    sp, views, x = points_model().sp_block, scene.views, fresh(scene.voxels)
    centres = voxel_centres(x.coords, 1, 0.1)
    offsets = torch.tensor([[-0.02, 0.01, 0.0], [0.02, -0.01, 0.01]], dtype=torch.float64)
    pts = (centres[:, None, :] + offsets[None]).reshape(-1, 3)  # two points per voxel
    rows = torch.arange(len(centres)).repeat_interleave(2)
    with torch.no_grad():
        pooled = sp.fuse(x, sp.project(x, views, sp.feature_pyramid(views),
                                       surface=SurfacePoints(pts, rows)))[FINE_LEVEL]
    pairs = torch.zeros(len(centres))
    onehot = torch.zeros(len(centres), C - 1)
    seen_by = torch.zeros(len(centres), len(views), dtype=torch.bool)
    for k in range(len(views)):  # the B_k test on the points, by the SP-Block's own function
        idx, cam = project_to_view(pts, views.poses[k], views.intrinsics[k], views.labels[k],
                                   views.depth[k], 0.1, sp.config.min_depth)
        K = views.intrinsics[k].double()
        u = torch.floor(K[0, 0] * cam[:, 0] / cam[:, 2] + K[0, 2] + 0.5).long()
        v = torch.floor(K[1, 1] * cam[:, 1] / cam[:, 2] + K[1, 2] + 0.5).long()
        owner = rows[idx]
        pairs.index_add_(0, owner, torch.ones(len(idx)))
        onehot.index_add_(0, owner, F.one_hot(views.labels[k][v, u], C - 1).float())
        seen_by[owner, k] = True
    seen = pairs > 0
    assert 0 < seen.sum() < len(seen)
    assert torch.equal(pooled[~seen], torch.zeros_like(pooled[~seen]))
    assert torch.equal(pooled[:, -1], seen_by.sum(1).float())  # views, not (point, view) pairs
    assert torch.allclose(pooled[seen, :C - 1], onehot[seen] / pairs[seen, None], atol=1e-6)


def test_training_and_prediction_read_the_kept_points(scene):
    """Scenes that keep their points (mesh vertices) hand them to a points-sampling network, also
    after geometric augmentation (re-voxelised with them); others read voxel centres."""
    import numpy as np

    from tasks.nn.training import Augment, SceneSample, augment_sample, surface_of
    from tasks.nn.scene_inputs import VoxelInput

    vox = scene.voxels
    n = len(vox.coords)
    centres = voxel_centres(vox.coords, 1, 0.1).numpy()
    feats, targets = vox.feats.numpy(), scene.targets.numpy()
    plain = SceneSample("s", VoxelInput(vox.coords.numpy(), feats, np.arange(n), 0.1, np.zeros(3)),
                        targets)
    kept = SceneSample("s", plain.voxels, targets, points=(centres, feats, targets))
    model = points_model()
    assert surface_of([plain], model) is None and surface_of([kept], tiny("head")) is None
    s = surface_of([kept, kept], model)
    assert s.points.shape == (2 * n, 3) and torch.equal(s.rows[n:], torch.arange(n) + n)
    aug, _ = augment_sample(kept, None, Augment(rotate=True, scale=0.0), model.config,
                            torch.Generator().manual_seed(0))
    s = surface_of([aug], model)
    assert s is not None and s.rows.max() < len(aug.voxels) and len(s.rows) == n
    grid = np.floor(s.points.numpy() / 0.1).astype(np.int64)  # each point lies in its voxel
    assert np.array_equal(grid, aug.voxels.coords[s.rows.numpy(), 1:])
