"""The 2D-3D network: MinkUNet, ResNet-18 pyramid, SP-Block (B_k masks, projection, view max),
SemanticReconNet. Tiny configs on a synthetic box room (``tasks.nn.toy_scene``), CPU."""

from dataclasses import replace

import pytest
import torch
import torch.nn.functional as F

from tasks.nn.minkunet import MinkUNet, count_parameters, minkunet_config
from tasks.nn.network_config import SPBlockConfig, network_config
from tasks.nn.resnet18_pyramid import (PyramidConfig, ResNet18, ResNet18Pyramid,
                                       encode_semantic_image)
from tasks.nn.sp_block import (SemanticReconNet, SPBlock, Views, project_to_view,
                               scale_intrinsics, voxel_centres)
from tasks.nn.sparse import SparseTensor
from tasks.nn.toy_scene import look_at
from tests.nn.toy import ROOM, fresh


def small_block(**kw) -> SPBlock:
    """An SP-Block with a minimal pyramid (for tests of ``volume``, which does not use it)."""
    return SPBlock(SPBlockConfig(pyramid=PyramidConfig(in_channels=1, base_width=4,
                                                       channels=(4, 4, 4, 4)),
                                 dot_channels=(4, 4, 4, 4), **kw))


def tiny_net(seed=0, **kw) -> SemanticReconNet:
    torch.manual_seed(seed)
    return SemanticReconNet(network_config("tiny", **kw))


# --- whole network --------------------------------------------------------------------------
@pytest.mark.parametrize("views", [[0], [0, 1, 2]])
def test_forward_shapes_finite(scene, views):
    net = tiny_net().train()
    out = net(fresh(scene.voxels), scene.views.select(views))
    assert out.feats.shape == (len(scene.voxels), 20)
    assert out.stride == 1 and torch.equal(out.coords, scene.voxels.coords)
    assert torch.isfinite(out.feats).all()


def test_gradients_reach_every_parameter(scene):
    net = tiny_net().train()
    out = net(fresh(scene.voxels), scene.views)
    assert (scene.targets == -100).any()  # the ceiling is ignored
    loss = F.cross_entropy(out.feats, scene.targets, ignore_index=-100)
    loss.backward()
    for name, p in net.named_parameters():
        assert p.grad is not None, name
        assert torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, name


def test_3d_only_has_no_sp_block(scene):
    torch.manual_seed(0)
    net = SemanticReconNet("tiny-3d")
    assert net.sp_block is None
    names = [n for n, _ in net.named_parameters()]
    assert all(n.startswith("unet.") for n in names)
    assert count_parameters(net) == count_parameters(MinkUNet(minkunet_config("tiny")))
    out = net(fresh(scene.voxels))
    assert out.feats.shape == (len(scene.voxels), 20)
    full = tiny_net()
    assert any(n.startswith("sp_block.") for n, _ in full.named_parameters())


def test_paper_preset_wiring(scene):
    """The paper config end to end (voxel size set to the scene's, one small view): the DoT
    outputs 256/128/128/96 land on encoder levels 4/3/2/1."""
    cfg = network_config("paper")
    cfg = replace(cfg, sp_block=replace(cfg.sp_block, voxel_size=0.1))
    torch.manual_seed(0)
    net = SemanticReconNet(cfg).eval()
    assert net.unet.config.extra_channels == (0, 96, 128, 128, 256)
    assert net.unet.config.planes == (32, 64, 128, 256, 256, 128, 96, 96)
    x = fresh(scene.voxels)
    with torch.no_grad():
        extra = net.sp_block(x, scene.views.select([0]))
        assert {lvl: t.num_channels for lvl, t in extra.items()} == {4: 256, 3: 128, 2: 128,
                                                                     1: 96}
        out = net.unet(x, extra)
    assert out.feats.shape == (len(x), 20) and torch.isfinite(out.feats).all()


def test_deterministic_on_cpu(scene):
    outs = []
    for _ in range(2):
        net = tiny_net(seed=3).train()
        out = net(fresh(scene.voxels), scene.views)
        F.cross_entropy(out.feats, scene.targets, ignore_index=-100).backward()
        outs.append((out.feats.detach(), net.sp_block.dot[3][0].kernel.grad.clone()))
    assert torch.equal(outs[0][0], outs[1][0])
    assert torch.equal(outs[0][1], outs[1][1])


def test_the_height_channel_is_metres_above_each_scenes_floor():
    from tasks.nn.minkunet import height_above_floor
    z = torch.arange(-1, 101)  # one stray voxel under a floor at z = 0, then 100 voxels up
    coords = torch.stack([torch.zeros_like(z), z * 0, z * 0, z], 1)
    lifted = coords.clone()
    lifted[:, 0], lifted[:, 3] = 1, z + 40  # a second scene of the batch, 2 m higher
    h = height_above_floor(torch.cat([coords, lifted]), 0.05)
    assert torch.allclose(h[:102], h[102:])  # each scene from its own floor
    assert abs(float(h[1])) < 0.01 and abs(float(h[101]) - 5.0) < 0.01  # the 1st percentile, in m


def test_eval_norms_and_relus_in_place_give_the_same_bits(scene):
    """At test (eval, no autograd) the 3D branch's norms and ReLUs overwrite the fresh tensors
    they read; the logits are those of the out-of-place layers, bit for bit."""
    from tasks.nn.sparse import SparseBatchNorm, SparseReLU
    net = tiny_net(seed=4).train()
    net(fresh(scene.voxels), scene.views)  # running statistics away from 0 / 1
    net.eval()
    with torch.no_grad():
        fast = net(fresh(scene.voxels), scene.views).feats
        layers = [m for m in net.modules() if isinstance(m, (SparseBatchNorm, SparseReLU))]
        assert all(m.inplace for m in layers)
        for m in layers:
            m.inplace = False
        slow = net(fresh(scene.voxels), scene.views).feats
    assert torch.equal(fast, slow)


def test_without_views_the_2d_features_are_zero(scene):
    net = tiny_net().eval()
    extra = net.sp_block(fresh(scene.voxels), None)
    assert sorted(extra) == [1, 2, 3, 4]
    assert all(float(t.feats.abs().max()) == 0 for t in extra.values())
    assert net(fresh(scene.voxels)).feats.shape == (len(scene.voxels), 20)


# --- SP-Block: B_k and view aggregation -----------------------------------------------------
def test_sp_output_only_on_visible_voxels(scene):
    net = tiny_net().eval()
    x = fresh(scene.voxels)
    extra = net.sp_block(x, scene.views)
    cfg = net.config.sp_block
    for lvl, t in extra.items():
        s = 2 ** lvl
        centres = voxel_centres(t.coords, s, cfg.voxel_size)
        seen = torch.zeros(len(t), dtype=torch.bool)
        for k in range(len(scene.views)):
            idx, _ = project_to_view(centres, scene.views.poses[k], scene.views.intrinsics[k],
                                     scene.views.labels[k], scene.views.depth[k],
                                     cfg.depth_tolerance * s * cfg.voxel_size, cfg.min_depth)
            seen[idx] = True
        assert seen.any() and not seen.all(), lvl
        nonzero = t.feats.abs().sum(1) > 0
        assert not nonzero[~seen].any(), lvl
        assert t.feats.shape[1] == cfg.dot_channels[4 - lvl]


def test_voxel_seen_by_two_views_gets_the_max(scene):
    net = tiny_net().eval()
    both = net.sp_block(fresh(scene.voxels), scene.views.select([0, 1]))
    one = net.sp_block(fresh(scene.voxels), scene.views.select([0]))
    two = net.sp_block(fresh(scene.voxels), scene.views.select([1]))
    overlap = 0
    for lvl in both:
        a, b = one[lvl].feats, two[lvl].feats
        torch.testing.assert_close(both[lvl].feats, torch.maximum(a, b), atol=1e-5, rtol=1e-5)
        shared = (a.abs().sum(1) > 0) & (b.abs().sum(1) > 0)
        overlap += int(shared.sum())
        # where both see a voxel the max differs from either view alone somewhere
        if shared.any():
            assert not torch.equal(both[lvl].feats[shared], a[shared])
    assert overlap > 0


def _single_camera_setup():
    """Camera at the origin looking along +z (pose = identity), 8x6 image, fx = fy = 10.
    Voxels (10 cm, stride 1): A on the surface (depth 1.05 m there), B behind A on the same
    ray, C outside the image, D on an unlabelled pixel, E behind the camera."""
    h, w = 6, 8
    K = torch.tensor([[10.0, 0, 3.5], [0, 10.0, 2.5], [0, 0, 1]])
    coords = torch.tensor([[0, 0, 0, 10], [0, 0, 0, 20], [0, 40, 0, 10], [0, -3, -2, 10],
                           [0, 0, 0, -10]])
    centres = voxel_centres(coords, 1, 0.1)  # A = (0.05, 0.05, 1.05)
    u = 10 * centres[:, 0] / centres[:, 2] + 3.5
    v = 10 * centres[:, 1] / centres[:, 2] + 2.5
    ua, va = int(torch.floor(u[0] + 0.5)), int(torch.floor(v[0] + 0.5))
    ud, vd = int(torch.floor(u[3] + 0.5)), int(torch.floor(v[3] + 0.5))
    assert (ua, va) != (ud, vd) and 0 <= ud < w and 0 <= vd < h
    labels = torch.ones(1, h, w, dtype=torch.long)
    labels[0, vd, ud] = 0
    depth = torch.full((1, h, w), 1.05)
    images = torch.arange(h * w, dtype=torch.float32).reshape(1, 1, h, w)
    views = Views(images, labels, torch.eye(4).unsqueeze(0), K, depth)
    return coords, centres, views


def test_bk_mask_depth_image_and_label_tests():
    coords, centres, views = _single_camera_setup()
    idx, cam = project_to_view(centres, views.poses[0], views.intrinsics[0], views.labels[0],
                               views.depth[0], tolerance=0.1, min_depth=0.05)
    assert idx.tolist() == [0]  # only A: B occluded, C outside, D unlabelled, E behind
    torch.testing.assert_close(cam[0], centres[0])
    # without a depth map B passes too (no occlusion test)
    idx, _ = project_to_view(centres, views.poses[0], views.intrinsics[0], views.labels[0],
                             None, tolerance=0.1, min_depth=0.05)
    assert idx.tolist() == [0, 1]
    # invalid depth (0) fails the depth test
    idx, _ = project_to_view(centres, views.poses[0], views.intrinsics[0], views.labels[0],
                             torch.zeros_like(views.depth[0]), tolerance=0.1, min_depth=0.05)
    assert idx.tolist() == []


def test_bk_mask_in_the_sp_block_volume():
    coords, centres, views = _single_camera_setup()
    block = small_block(voxel_size=0.1, depth_tolerance=1.0, sampling="nearest")
    rows, view, feats = block.volume(coords, 1, views.images, views, image_stride=1)
    assert rows.tolist() == [0] and view.tolist() == [0]
    u = 10 * centres[0, 0] / centres[0, 2] + 3.5
    v = 10 * centres[0, 1] / centres[0, 2] + 2.5
    expect = torch.floor(v + 0.5) * 8 + torch.floor(u + 0.5)
    assert float(feats[0, 0]) == float(expect)


@pytest.mark.parametrize("alignment", ["resize", "stride"])
@pytest.mark.parametrize("sampling", ["bilinear", "nearest"])
def test_projection_samples_the_pixel_it_lands_on(alignment, sampling):
    """One view per voxel, its K chosen so that the voxel centre projects exactly onto a chosen
    pixel (uf, vf) of a 12x16 (stride 4) feature map holding a unique value per pixel."""
    h, w, stride, vs = 48, 64, 4, 0.1
    fh, fw = h // stride, w // stride
    block = small_block(voxel_size=vs, sampling=sampling, alignment=alignment)
    gen = torch.Generator().manual_seed(1)
    coords = torch.tensor([[0, 2, -3, 5], [0, -6, 4, 1], [0, 7, 7, -2], [0, 0, 1, 3]]) * 4
    s_level = 4
    centres = voxel_centres(coords, s_level, vs)
    targets = [(0, 0), (fw - 1, fh - 1), (5, 7), (11, 2)]
    poses, Ks, depths = [], [], []
    for k, (uf, vf) in enumerate(targets):
        eye = centres[k] + torch.tensor([0.3, -1.5, -0.4], dtype=torch.float64) * (k + 1) / 2
        pose = look_at(eye, centres[k] + torch.randn(3, generator=gen, dtype=torch.float64) * 0.2)
        cam = (centres[k] - pose[:3, 3]) @ pose[:3, :3]
        fx = fy = 50.0
        if alignment == "resize":
            ui, vi = (uf + 0.5) * w / fw - 0.5, (vf + 0.5) * h / fh - 0.5
        else:
            ui, vi = uf * stride, vf * stride
        cx = ui - fx * float(cam[0] / cam[2])
        cy = vi - fy * float(cam[1] / cam[2])
        Ks.append(torch.tensor([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=torch.float64))
        poses.append(pose)
        depths.append(torch.full((h, w), float(cam[2])))
    v_count = len(targets)
    views = Views(torch.zeros(v_count, 1, h, w), torch.ones(v_count, h, w, dtype=torch.long),
                  torch.stack(poses).float(), torch.stack(Ks).float(), torch.stack(depths))
    fmap = (torch.arange(fh * fw, dtype=torch.float32).reshape(1, 1, fh, fw)
            .repeat(v_count, 1, 1, 1))
    fmap = torch.cat([fmap, -fmap], 1)  # two channels
    rows, view, feats = block.volume(coords, s_level, fmap, views, image_stride=stride)
    for k, (uf, vf) in enumerate(targets):
        hit = (rows == k) & (view == k)
        assert hit.sum() == 1, k
        value = feats[hit][0]
        torch.testing.assert_close(value, torch.tensor([vf * fw + uf, -(vf * fw + uf)],
                                                       dtype=torch.float32),
                                   atol=1e-3, rtol=0)


def test_scale_intrinsics_keeps_pixel_centres():
    K = torch.tensor([[577.0, 0, 319.5], [0, 577.0, 239.5], [0, 0, 1]])
    half = scale_intrinsics(K, 0.5, 0.5)
    torch.testing.assert_close(half[0], torch.tensor([288.5, 0, 159.5]))
    torch.testing.assert_close(half[1], torch.tensor([0, 288.5, 119.5]))
    st = scale_intrinsics(K, 0.25, 0.25, "stride")
    torch.testing.assert_close(st[0, 2], torch.tensor(319.5 / 4))


# --- ResNet-18 pyramid ----------------------------------------------------------------------
def torchvision_resnet18_keys():
    """torchvision.models.resnet18().state_dict() keys and shapes (written out from its
    architecture: conv1 7x7/2, BasicBlocks [2, 2, 2, 2], 64..512, fc 512 -> 1000)."""
    bn = ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")
    keys = {"conv1.weight": (64, 3, 7, 7)}
    keys.update({f"bn1.{p}": ((64,) if p != "num_batches_tracked" else ()) for p in bn})
    cin = 64
    for i, c in enumerate((64, 128, 256, 512), start=1):
        for b in range(2):
            pre = f"layer{i}.{b}"
            keys[f"{pre}.conv1.weight"] = (c, cin if b == 0 else c, 3, 3)
            keys.update({f"{pre}.bn1.{p}": ((c,) if p != "num_batches_tracked" else ())
                         for p in bn})
            keys[f"{pre}.conv2.weight"] = (c, c, 3, 3)
            keys.update({f"{pre}.bn2.{p}": ((c,) if p != "num_batches_tracked" else ())
                         for p in bn})
            if b == 0 and i > 1:
                keys[f"{pre}.downsample.0.weight"] = (c, cin, 1, 1)
                keys.update({f"{pre}.downsample.1.{p}": ((c,) if p != "num_batches_tracked"
                                                         else ()) for p in bn})
        cin = c
    keys["fc.weight"] = (1000, 512)
    keys["fc.bias"] = (1000,)
    return keys


def test_resnet18_state_dict_matches_torchvision():
    expect = torchvision_resnet18_keys()
    full = ResNet18(3, 64, with_fc=True).state_dict()
    assert list(full) == list(expect)
    assert {k: tuple(v.shape) for k, v in full.items()} == expect
    trunk = ResNet18(3, 64).state_dict()  # fc absent by default
    assert list(trunk) == [k for k in expect if not k.startswith("fc.")]


def test_load_torchvision_weights_into_semantic_pyramid(tmp_path):
    torch.manual_seed(0)
    imagenet = ResNet18(3, 64, with_fc=True).state_dict()  # stands in for the ImageNet file
    torch.save(imagenet, tmp_path / "resnet18.pth")
    pyr = ResNet18Pyramid(PyramidConfig(in_channels=42))
    pyr.load_torchvision(tmp_path / "resnet18.pth")
    own = pyr.backbone.state_dict()
    torch.testing.assert_close(own["layer3.0.downsample.0.weight"],
                               imagenet["layer3.0.downsample.0.weight"])
    assert own["conv1.weight"].shape == (64, 42, 7, 7)
    torch.testing.assert_close(own["conv1.weight"].sum(1), imagenet["conv1.weight"].sum(1))
    bad = dict(imagenet)
    bad.pop("layer1.0.bn1.running_var")
    with pytest.raises(RuntimeError):
        pyr.load_torchvision(bad)


def test_pyramid_levels_and_channels():
    pyr = ResNet18Pyramid(PyramidConfig(in_channels=42, base_width=8, channels=(20, 12, 8, 6)))
    out = pyr(torch.randn(2, 42, 240, 320))
    assert [tuple(o.shape) for o in out] == [(2, 20, 8, 10), (2, 12, 15, 20), (2, 8, 30, 40),
                                             (2, 6, 60, 80)]
    paper = network_config("paper").sp_block
    assert paper.pyramid.channels == (512, 256, 128, 96)
    assert paper.dot_channels == (256, 128, 128, 96)
    assert paper.pyramid.image_size == (240, 320) and paper.voxel_size == 0.05


def test_the_stem_skips_the_classes_no_view_shows_and_computes_the_same():
    torch.manual_seed(0)
    net = ResNet18(42, 8)
    labels = torch.randint(0, 6, (2, 32, 40)) * 5  # 6 of the 41 classes
    x = encode_semantic_image(labels, torch.full((2, 32, 40), 0.7))
    y = net.stem_conv(x)
    assert torch.allclose(y, net.conv1(x), atol=1e-5)
    y.square().sum().backward()
    grad = net.conv1.weight.grad.clone()
    net.zero_grad()
    net.conv1(x).square().sum().backward()
    assert torch.allclose(grad, net.conv1.weight.grad, atol=1e-4)  # zero on the classes not shown
    dense = torch.rand(2, 42, 32, 40)  # no zero channel: the convolution as it is
    assert torch.equal(net.stem_conv(dense), net.conv1(dense))


def test_encode_semantic_image():
    labels = torch.tensor([[0, 5], [40, 99]])
    probs = torch.tensor([[0.0, 0.5], [0.9, 0.7]])
    enc = encode_semantic_image(labels, probs)
    assert enc.shape == (42, 2, 2)
    assert enc[5, 0, 1] == 1 and enc[0, 0, 0] == 1 and enc[0, 1, 1] == 1  # 99 -> unlabelled
    assert torch.equal(enc[:41].sum(0), torch.ones(2, 2))
    torch.testing.assert_close(enc[41], probs)
    pal = encode_semantic_image(labels.unsqueeze(0), probs.unsqueeze(0), mode="palette")
    assert pal.shape == (1, 4, 2, 2) and float(pal[0, :3, 0, 0].abs().sum()) == 0


# --- MinkUNet extra-feature hook ------------------------------------------------------------
@pytest.mark.parametrize("into_encoder", [False, True])
def test_minkunet_extra_hook(scene, into_encoder):
    torch.manual_seed(0)
    cfg = minkunet_config("tiny").with_extra((0, 0, 5, 0, 3), into_encoder)
    net = MinkUNet(cfg)
    x = fresh(scene.voxels)
    with pytest.raises(ValueError):
        net(x)
    s = 1
    for _ in range(4):
        s = x.manager.downsample(s, 2)
    n2, n16 = len(x.manager.coords(4)), len(x.manager.coords(16))
    extra = {2: SparseTensor(torch.randn(n2, 5), stride=4, manager=x.manager),
             4: SparseTensor(torch.randn(n16, 3), stride=16, manager=x.manager)}
    out = net(x, extra)
    assert out.feats.shape == (len(x), 20) and torch.isfinite(out.feats).all()
    with pytest.raises(ValueError):
        net(x, {2: extra[2], 4: SparseTensor(torch.randn(n16, 2), stride=16,
                                              manager=x.manager)})
