"""Sparse-convolution backend against dense torch references on a small grid.

Inputs: a few hundred voxels in a 12^3 grid ([-6, 6) per axis, negative coordinates), batch of
2. Dense references run on the 16^3 box [-8, 8) (its origin a multiple of every stride used)
and are sampled at the sparse output coordinates.
"""

import pytest
import torch
import torch.nn.functional as F

from tasks.nn.sparse import (COORD_MAX, COORD_MIN, SparseBatchNorm, SparseConv3d,
                             SparseConvTranspose3d, SparseDropout, SparseMaxPool3d, SparseReLU,
                             SparseTensor, SubMConv3d, conv3d_weight_to_kernel,
                             convert_minkowski_kernel, convert_minkowski_state_dict,
                             coordinate_max_pool, decode_keys, encode_keys, global_max_pool,
                             kernel_offsets, kernel_to_conv3d_weight,
                             kernel_to_conv_transpose3d_weight, max_pool_onto, segment_max,
                             sparse_cat, sparse_conv, voxelize)

ORIGIN = -8
BOX = 16
FWD_TOL = dict(atol=1e-5, rtol=1e-5)
GRAD_TOL = dict(atol=1e-4, rtol=1e-4)


def random_coords(n=400, seed=0, device="cpu"):
    g = torch.Generator().manual_seed(seed)
    xyz = torch.randint(-6, 6, (n, 3), generator=g)
    b = torch.randint(0, 2, (n, 1), generator=g)
    return torch.unique(torch.cat([b, xyz], 1), dim=0).to(device)


def random_tensor(channels=4, seed=0, stride=1, dtype=torch.float64, device="cpu"):
    """Leaf features on random coordinates, brought down to ``stride`` (same manager)."""
    x = SparseTensor(torch.zeros(len(random_coords(seed=seed)), channels), random_coords(seed=seed))
    s = 1
    while s < stride:
        s = x.manager.downsample(s, 2)
    coords = x.manager.coords(stride).to(device)
    g = torch.Generator().manual_seed(seed + 1)
    feats = torch.randn(len(coords), channels, generator=g, dtype=dtype).to(device)
    if device == "cpu":
        return SparseTensor(feats.requires_grad_(), stride=stride, manager=x.manager)
    return SparseTensor(feats.requires_grad_(), coords, stride=stride)


def sample(grid, coords, spacing, shift=0):
    """Dense (B, C, X, Y, Z) at sparse coordinates; cell i <-> ORIGIN + (i - shift) * spacing."""
    i = torch.div(coords[:, 1:] - ORIGIN, spacing, rounding_mode="floor") + shift
    return grid[coords[:, 0], :, i[:, 0], i[:, 1], i[:, 2]]


def dense(x, fill=0.0):
    n = BOX // x.stride
    if fill == 0.0:
        return x.dense((ORIGIN,) * 3, (n, n, n), batch_size=2)
    c = x.coords
    i = torch.div(c[:, 1:] - ORIGIN, x.stride, rounding_mode="floor")
    grid = x.feats.new_full((2, n, n, n, x.num_channels), fill)
    grid = grid.index_put((c[:, 0], i[:, 0], i[:, 1], i[:, 2]), x.feats)
    return grid.permute(0, 4, 1, 2, 3)


def assert_same_forward_and_grads(sparse_out, dense_out, leaves):
    """Outputs within 1e-5; gradients of a random projection w.r.t. ``leaves`` within 1e-4."""
    torch.testing.assert_close(sparse_out, dense_out, **FWD_TOL)
    r = torch.randn_like(sparse_out)
    gs = torch.autograd.grad((sparse_out * r).sum(), leaves)
    gd = torch.autograd.grad((dense_out * r).sum(), leaves)
    assert any(g.abs().max() > 0 for g in gs)
    for a, b in zip(gs, gd):
        torch.testing.assert_close(a, b, **GRAD_TOL)


def expected_down_coords(coords, out_stride):
    s = torch.div(coords[:, 1:], out_stride, rounding_mode="floor") * out_stride
    return torch.unique(torch.cat([coords[:, :1], s], 1), dim=0)


def sorted_rows(c):
    return c[torch.argsort(encode_keys(c))]


@pytest.mark.parametrize("kernel_size,dilation,stride", [(3, 1, 1), (5, 1, 1), (3, 2, 1),
                                                         (1, 1, 1), (3, 1, 2)])
def test_submanifold_conv_equals_dense_conv3d_at_active_sites(kernel_size, dilation, stride):
    torch.manual_seed(0)
    x = random_tensor(4, stride=stride)
    conv = SubMConv3d(4, 5, kernel_size, dilation=dilation, bias=True).double()
    y = conv(x)
    assert y.coords is x.coords and y.stride == x.stride
    ref = F.conv3d(dense(x), kernel_to_conv3d_weight(conv.kernel), conv.bias,
                   padding=dilation * (kernel_size // 2), dilation=dilation)
    assert_same_forward_and_grads(y.feats, sample(ref, x.coords, stride),
                                  [x.feats, conv.kernel, conv.bias])


@pytest.mark.parametrize("kernel_size,in_stride", [(2, 1), (3, 1), (2, 2), (3, 2), (4, 1)])
def test_strided_conv_equals_dense_strided_conv3d_at_downsampled_coords(kernel_size, in_stride):
    torch.manual_seed(1)
    x = random_tensor(3, stride=in_stride)
    conv = SparseConv3d(3, 6, kernel_size, stride=2).double()
    y = conv(x)
    assert y.stride == 2 * in_stride
    assert torch.equal(sorted_rows(y.coords), expected_down_coords(x.coords, y.stride))
    ref = F.conv3d(dense(x), kernel_to_conv3d_weight(conv.kernel), stride=2,
                   padding=kernel_size // 2 if kernel_size % 2 else 0)
    assert_same_forward_and_grads(y.feats, sample(ref, y.coords, y.stride),
                                  [x.feats, conv.kernel])


def test_stride_one_even_kernel_conv_keeps_coords_and_equals_unpadded_dense_conv3d():
    x = random_tensor(3, seed=8)
    conv = SparseConv3d(3, 4, kernel_size=2, stride=1).double()
    y = conv(x)
    assert y.coords is x.coords
    ref = F.conv3d(dense(x), kernel_to_conv3d_weight(conv.kernel))
    assert_same_forward_and_grads(y.feats, sample(ref, y.coords, 1), [x.feats, conv.kernel])


@pytest.mark.parametrize("kernel_size,coarse_stride", [(2, 2), (3, 2), (2, 4)])
def test_transposed_conv_equals_dense_conv_transpose3d_at_cached_fine_coords(kernel_size,
                                                                             coarse_stride):
    torch.manual_seed(2)
    x = random_tensor(5, stride=coarse_stride)
    up = SparseConvTranspose3d(5, 3, kernel_size, stride=2, bias=True).double()
    y = up(x)
    fine = coarse_stride // 2
    assert y.stride == fine and y.coords is x.manager.coords(fine)
    ref = F.conv_transpose3d(dense(x), kernel_to_conv_transpose3d_weight(up.kernel), up.bias,
                             stride=2)
    shift = kernel_size // 2 if kernel_size % 2 else 0
    assert_same_forward_and_grads(y.feats, sample(ref, y.coords, fine, shift),
                                  [x.feats, up.kernel, up.bias])


@pytest.mark.parametrize("kernel_size,stride", [(2, 2), (3, 2), (3, 1)])
def test_max_pool_equals_dense_max_pool3d_over_active_sites(kernel_size, stride):
    x = random_tensor(4, seed=3)
    y = SparseMaxPool3d(kernel_size, stride)(x)
    ref = F.max_pool3d(dense(x, fill=float("-inf")), kernel_size, stride,
                       padding=kernel_size // 2 if kernel_size % 2 else 0)
    assert_same_forward_and_grads(y.feats, sample(ref, y.coords, y.stride), [x.feats])


def test_kernel_maps_are_built_once_per_level_and_shared_by_transposed_conv_and_pool():
    x = random_tensor(4)
    m = x.manager
    a, b = SubMConv3d(4, 4).double(), SubMConv3d(4, 4).double()
    b(a(x))
    assert m.stats["kernel_map_builds"] == 1 and m.stats["kernel_map_hits"] == 1
    down = SparseConv3d(4, 8, 2, 2).double()(x)
    assert m.stats["kernel_map_builds"] == 2 and m.stats["downsample_builds"] == 1
    SparseMaxPool3d(2, 2)(x)
    SparseConvTranspose3d(8, 4, 2, 2).double()(down)
    assert m.stats["kernel_map_builds"] == 2 and m.stats["downsample_builds"] == 1
    fwd = m.kernel_map(1, 2, 2)
    assert m.kernel_map(2, 1, 2).in_idx is fwd.out_idx
    assert m.kernel_map(1, 1, 3) is m.kernel_map(1, 1, 3)


def test_submanifold_map_of_a_level_has_centre_identity_and_mirrored_offsets():
    x = random_tensor(1)
    km = x.manager.kernel_map(1, 1, 3)
    assert km.identity_k == 13
    pairs = {k: set(zip(km.in_idx[a:b].tolist(), km.out_idx[a:b].tolist()))
             for k, a, b in km.splits}
    assert pairs[13] == {(i, i) for i in range(len(x))}
    for k in pairs:
        assert pairs[26 - k] == {(o, i) for i, o in pairs[k]}


def test_conv_results_are_bitwise_deterministic_on_cpu():
    torch.set_num_threads(2)
    x = random_tensor(8, dtype=torch.float32)
    conv = SparseConv3d(8, 8, 3, 2)
    runs = []
    for _ in range(2):
        y = conv(x)
        g = torch.autograd.grad(y.feats.square().sum(), [x.feats, conv.kernel])
        runs.append((y.feats, *g))
    for a, b in zip(*runs):
        assert torch.equal(a, b)


def test_float32_conv_matches_dense_within_1e_5():
    x = random_tensor(8, dtype=torch.float32)
    conv = SubMConv3d(8, 8)
    ref = F.conv3d(dense(x), kernel_to_conv3d_weight(conv.kernel), padding=1)
    torch.testing.assert_close(conv(x).feats, sample(ref, x.coords, 1), **FWD_TOL)


def test_conv_runs_under_autocast_and_returns_grads_in_parameter_dtype():
    x = random_tensor(8, dtype=torch.float32)
    conv = SparseConv3d(8, 8, 3, 2)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        y = conv(x)
    assert y.feats.dtype == torch.bfloat16
    g = torch.autograd.grad(y.feats.float().sum(), [x.feats, conv.kernel])
    assert g[0].dtype == g[1].dtype == torch.float32
    ref = conv(x).feats
    torch.testing.assert_close(y.feats.float(), ref, atol=0.1, rtol=0.05)


def test_voxelize_averages_features_and_inverse_map_carries_voxels_back_to_points():
    g = torch.Generator().manual_seed(4)
    xyz = torch.rand(2000, 3, generator=g, dtype=torch.float64) * 1.6 - 0.8
    batch = torch.randint(0, 2, (2000,), generator=g)
    feats = torch.randn(2000, 3, generator=g, dtype=torch.float64)
    vox = voxelize(xyz, 0.1, feats, batch)
    t = vox.tensor
    expected = torch.cat([batch[:, None], torch.floor(xyz / 0.1).long()], 1)
    assert torch.equal(t.coords[vox.inverse], expected)
    assert (t.coords[:, 1:] < 0).any() and len(t) == len(torch.unique(expected, dim=0))
    assert int(vox.counts.sum()) == 2000
    onehot = F.one_hot(vox.inverse, len(t)).double()  # (P, N) reference average
    torch.testing.assert_close(t.feats, (onehot.t() @ feats) / onehot.sum(0)[:, None])
    back = vox.to_points(t.feats)
    torch.testing.assert_close(back, (onehot @ t.feats))
    assert back.shape == feats.shape


def test_coordinate_max_pool_reduces_rows_sharing_a_voxel_like_views():
    g = torch.Generator().manual_seed(5)
    coords = torch.cat([torch.randint(0, 2, (300, 1), generator=g),
                        torch.randint(-3, 3, (300, 3), generator=g)], 1)
    feats = torch.randn(300, 6, generator=g, dtype=torch.float64, requires_grad=True)
    pooled, inverse = coordinate_max_pool(coords, feats)
    assert torch.equal(pooled.coords[inverse], coords)
    member = inverse[None, :] == torch.arange(len(pooled))[:, None]  # (N, M)
    ref = torch.where(member[:, :, None], feats[None], float("-inf")).amax(1)
    assert_same_forward_and_grads(pooled.feats, ref, [feats])
    target = random_tensor(6, seed=6)
    onto = max_pool_onto(target, coords, feats)
    rows = target.lookup(coords)
    assert onto.coords is target.coords
    hit = torch.zeros(len(target), dtype=torch.bool)
    hit[rows[rows >= 0]] = True
    assert (onto.feats[~hit] == 0).all()
    torch.testing.assert_close(onto.feats[rows[rows >= 0]].detach().max(),
                               feats[rows >= 0].detach().max())


def test_global_and_segment_max():
    x = random_tensor(3)
    ref = torch.stack([x.feats[x.coords[:, 0] == b].amax(0) for b in range(2)])
    torch.testing.assert_close(global_max_pool(x), ref)
    assert segment_max(x.feats, torch.zeros(len(x), dtype=torch.long), 3)[1:].eq(0).all()


def test_concat_add_and_featurewise_layers_keep_coordinates():
    x = random_tensor(4, dtype=torch.float32)
    y = SubMConv3d(4, 2)(x)
    z = sparse_cat(x, y)
    assert z.num_channels == 6 and z.coords is x.coords
    for layer in (SparseBatchNorm(6), SparseReLU(), SparseDropout(0.5)):
        assert layer(z).coords is x.coords
    assert torch.equal((x + x).feats, 2 * x.feats)
    other = random_tensor(4, seed=9, dtype=torch.float32)
    with pytest.raises(ValueError):
        sparse_cat(x, other)


def test_keys_round_trip_at_range_limits_and_reject_out_of_range():
    c = torch.tensor([[0, COORD_MIN, COORD_MAX, 0], [4095, COORD_MAX, COORD_MIN, -1],
                      [1, -1, 0, 1]])
    assert torch.equal(decode_keys(encode_keys(c)), c)
    assert (encode_keys(c) >= 0).all()
    with pytest.raises(ValueError):
        SparseTensor(torch.zeros(1, 1), torch.tensor([[0, COORD_MAX + 1, 0, 0]]))
    with pytest.raises(ValueError):
        SparseTensor(torch.zeros(2, 1), torch.tensor([[0, 1, 2, 3], [0, 1, 2, 3]]))
    edge = SparseTensor(torch.zeros(1, 1), torch.tensor([[0, COORD_MAX, 0, 0]]))
    with pytest.raises(ValueError):
        SubMConv3d(1, 1)(edge)


def test_offset_order_and_weight_layout_match_minkowski_engine():
    off = kernel_offsets(3)
    assert off[:4].tolist() == [[-1, -1, -1], [0, -1, -1], [1, -1, -1], [-1, 0, -1]]
    assert off[13].tolist() == [0, 0, 0]
    assert kernel_offsets(2, tensor_stride=2).tolist() == [
        [0, 0, 0], [2, 0, 0], [0, 2, 0], [2, 2, 0], [0, 0, 2], [2, 0, 2], [0, 2, 2], [2, 2, 2]]
    w = torch.randn(27, 2, 3)
    assert torch.equal(conv3d_weight_to_kernel(kernel_to_conv3d_weight(w)), w)
    assert convert_minkowski_kernel(torch.randn(2, 3)).shape == (1, 2, 3)
    assert torch.equal(convert_minkowski_kernel(w), w)
    sd = {"conv.kernel": w, "conv.bias": torch.ones(1, 3), "norm.bn.weight": torch.ones(3),
          "norm.bn.running_mean": torch.zeros(3)}
    out = convert_minkowski_state_dict(sd)
    assert set(out) == {"conv.kernel", "conv.bias", "norm.weight", "norm.running_mean"}
    assert out["conv.bias"].shape == (3,)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_layers_match_cpu():
    torch.manual_seed(7)
    layers = [SubMConv3d(4, 6), SparseConv3d(6, 8, 2, 2), SparseConvTranspose3d(8, 4, 2, 2),
              SparseMaxPool3d(3, 2)]
    outs = {}
    for dev in ("cpu", "cuda"):
        x = random_tensor(4, dtype=torch.float32, device=dev)
        mods = [m.to(dev) for m in layers]
        h = mods[0](x)
        d = mods[1](h)
        u = mods[2](d)
        p = mods[3](u)
        loss = p.feats.square().sum() + u.feats.sum()
        grads = torch.autograd.grad(loss, [x.feats] + [m.kernel for m in mods[:3]])
        outs[dev] = [u.feats, p.feats, *grads]
    for a, b in zip(outs["cpu"], outs["cuda"]):
        torch.testing.assert_close(b.cpu(), a, atol=1e-4, rtol=1e-4)


def test_two_level_encoder_decoder_with_skip_concat_backpropagates():
    x = random_tensor(4, dtype=torch.float32)
    enc = torch.nn.Sequential(SubMConv3d(4, 8), SparseBatchNorm(8), SparseReLU())
    down = SparseConv3d(8, 16, 2, 2)
    pool = SparseMaxPool3d(2, 2)
    up = SparseConvTranspose3d(32, 8, 2, 2)
    head = SubMConv3d(16, 3, kernel_size=1, bias=True)
    h = enc(x)
    d = down(h)
    d = sparse_cat(d, SubMConv3d(8, 16)(pool(h)))
    out = head(sparse_cat(up(d), h))
    assert out.coords is x.coords and out.num_channels == 3
    params = [x.feats, down.kernel, up.kernel, head.kernel]
    grads = torch.autograd.grad(out.feats.square().mean(), params)
    assert all(torch.isfinite(g).all() and g.abs().sum() > 0 for g in grads)
    assert x.manager.stats["kernel_map_builds"] == 3  # stride-1 k3, 1->2 k2, stride-2 k3


def naive_pairs(in_coords, out_coords, offsets, submanifold):
    """Pairs (k, in_row, out_row) by a dict of coordinates, in the map's documented order: by
    offset, then output row (the mirrored half of a submanifold map: by input row)."""
    rows = {tuple(c): i for i, c in enumerate(in_coords.tolist())}
    centre = len(offsets) // 2
    pairs = []
    for k, d in enumerate(offsets.tolist()):
        found = [(rows[q], o) for o, (b, *xyz) in enumerate(out_coords.tolist())
                 if (q := (b, *(a + e for a, e in zip(xyz, d)))) in rows]
        if submanifold and k > centre:
            found.sort()
        pairs += [(k, i, o) for i, o in found]
    return pairs


@pytest.mark.parametrize("path", ["grid", "search"])
@pytest.mark.parametrize("kernel_size,dilation,in_stride,factor",
                         [(3, 1, 1, 1), (5, 1, 1, 1), (3, 2, 1, 1), (3, 1, 2, 1), (3, 1, 1, 2),
                          (2, 1, 1, 1), (4, 1, 2, 2)])
def test_kernel_map_pairs_equal_a_naive_coordinate_lookup(monkeypatch, path, kernel_size,
                                                          dilation, in_stride, factor):
    from tasks.nn import kernel_map as kernel_map_module
    if path == "search":  # the grid is never small enough: every query by searchsorted
        monkeypatch.setattr(kernel_map_module, "GRID_CELLS_PER_QUERY", 0)
    x = random_tensor(1, stride=in_stride, seed=11)
    m = x.manager
    out_stride = in_stride * factor
    km = m.kernel_map(in_stride, out_stride, kernel_size, dilation)
    offsets = kernel_offsets(kernel_size, in_stride, dilation)
    submanifold = factor == 1 and kernel_size % 2 == 1
    got = [(k, int(i), int(o)) for k, a, b in km.splits
           for i, o in zip(km.in_idx[a:b], km.out_idx[a:b])]
    assert got == naive_pairs(m.coords(in_stride), m.coords(out_stride), offsets, submanifold)
    assert km.identity_k == (len(offsets) // 2 if submanifold else None)


@pytest.mark.parametrize("layer", ["subm", "strided", "transposed"])
def test_sparse_conv_passes_gradcheck_in_double(layer):
    coords = random_coords(n=60, seed=12)
    m = SparseTensor(torch.zeros(len(coords), 1), coords).manager
    km = {"subm": lambda: m.kernel_map(1, 1, 3), "strided": lambda: m.kernel_map(1, 2, 3),
          "transposed": lambda: m.kernel_map(1, 2, 2).transposed()}[layer]()
    assert len(km.splits) > 4
    g = torch.Generator().manual_seed(13)
    feats = torch.randn(km.n_in, 2, generator=g, dtype=torch.float64, requires_grad=True)
    kernel = torch.randn(km.kernel_volume, 2, 3, generator=g, dtype=torch.float64,
                         requires_grad=True)
    assert torch.autograd.gradcheck(lambda f, w: sparse_conv(f, w, km), (feats, kernel),
                                    fast_mode=True)
