"""The SP-Block's forward pass in cacheable stages (pyramid, projection, DoT fusion, decoding):
their composition is the forward pass, and a shifted voxel origin is honoured."""

import torch

from tasks.nn.network_config import network_config
from tasks.nn.sp_block import SemanticReconNet
from tasks.nn.sparse import SparseTensor
from tests.nn.toy import fresh


def net(name="tiny") -> SemanticReconNet:
    torch.manual_seed(0)
    return SemanticReconNet(network_config(name)).eval()


def staged(model: SemanticReconNet, x: SparseTensor, views, origin=None) -> torch.Tensor:
    """The four stages run one after another, each from a fresh coordinate manager and with
    only the previous stage's tensors, as the cached flow steps run them."""
    sp = model.sp_block
    fmaps = [f.detach().clone() for f in sp.feature_pyramid(views)]
    assert [f.shape[0] for f in fmaps] == [len(views)] * 4
    volumes = sp.project(fresh(x), views, fmaps, origin)
    volumes = {lvl: tuple(t.clone() for t in v) for lvl, v in volumes.items()}
    y = fresh(x)
    pooled = sp.fuse(y, volumes)
    z = fresh(x)
    return model.decode(z, sp.extras(z, {lvl: p.clone() for lvl, p in pooled.items()})).feats


def test_staged_equals_forward(scene):
    model = net()
    with torch.no_grad():
        whole = model(fresh(scene.voxels), scene.views).feats
        parts = staged(model, scene.voxels, scene.views)
    assert torch.allclose(parts, whole, atol=1e-6)
    assert whole.abs().max() > 0


def test_stage_outputs_per_level(scene):
    model = net()
    sp = model.sp_block
    x = fresh(scene.voxels)
    with torch.no_grad():
        volumes = sp.project(x, scene.views, sp.feature_pyramid(scene.views))
        pooled = sp.fuse(x, volumes)
    assert sorted(volumes) == sorted(pooled) == [1, 2, 3, 4]
    for lvl, (rows, view, feats) in volumes.items():
        n = x.manager.coords(2 ** lvl).shape[0]
        assert rows.max() < n and view.max() < len(scene.views) and len(feats) == len(rows)
        assert pooled[lvl].shape == (n, sp.config.dot_channels[4 - lvl])


def test_origin_shifts_the_projection_with_the_coordinates(scene):
    """Voxels quantised from an origin o (here 16 voxels per axis step, so every level groups
    them alike) and told o give the world-origin volumes; not told o, they miss the views."""
    model = net()
    sp = model.sp_block
    shift = torch.tensor([0, 16, -32, 48])
    x = scene.voxels
    shifted = SparseTensor(x.feats.clone(), x.coords - shift)
    origin = (shift[1:].double() * 0.1).tolist()
    with torch.no_grad():
        fmaps = sp.feature_pyramid(scene.views)
        a = sp.project(fresh(x), scene.views, fmaps)
        b = sp.project(shifted, scene.views, fmaps, origin)
        c = sp.project(fresh(shifted), scene.views, fmaps)
    for lvl in a:
        assert torch.equal(a[lvl][0], b[lvl][0]) and torch.equal(a[lvl][1], b[lvl][1])
        assert torch.allclose(a[lvl][2], b[lvl][2], atol=1e-5)
    assert len(c[1][0]) < 0.5 * len(a[1][0])


def test_3d_only_decodes_without_extras(scene):
    model = net("tiny-3d")
    with torch.no_grad():
        assert torch.equal(model.decode(fresh(scene.voxels), None).feats,
                           model(fresh(scene.voxels)).feats)
