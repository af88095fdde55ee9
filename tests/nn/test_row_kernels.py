"""The sparse convolutions' compiled row gather / scatter-add are torch's ops, bit for bit."""

import pytest
import torch

from tasks.nn import row_kernels, sparse_layers
from tasks.nn.row_kernels import gather_rows, scatter_add_rows
from tasks.nn.sparse_tensor import SparseTensor


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_gather_is_index_select_bit_for_bit(dtype):
    g = torch.Generator().manual_seed(0)
    src = torch.randn(500, 24, generator=g, dtype=dtype)
    idx = torch.randint(0, 500, (333,), generator=g)
    assert torch.equal(gather_rows(src, idx), torch.index_select(src, 0, idx))
    out = torch.empty(333, 24, dtype=dtype)
    assert gather_rows(src, idx, out=out) is out


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_scatter_add_is_index_add_bit_for_bit_with_repeated_rows(dtype):
    g = torch.Generator().manual_seed(1)
    base = torch.randn(200, 16, generator=g, dtype=dtype)
    src = torch.randn(900, 16, generator=g, dtype=dtype)
    idx = torch.randint(0, 200, (900,), generator=g)  # every row hit ~4.5 times, in index order
    want = base.clone().index_add_(0, idx, src)
    got = base.clone()
    assert scatter_add_rows(got, idx, src) is got
    assert torch.equal(got, want)


def test_other_dtypes_and_shapes_take_torchs_ops():
    src = torch.randn(10, 4).to(torch.bfloat16)
    idx = torch.tensor([3, 1, 3])
    assert torch.equal(gather_rows(src, idx), src[idx])
    out = torch.zeros(10, 4, dtype=torch.bfloat16)
    assert torch.equal(scatter_add_rows(out, idx, src[:3]), torch.zeros(10, 4, dtype=torch.bfloat16).index_add_(0, idx, src[:3]))
    with pytest.raises(RuntimeError):  # a shape mismatch is torch's error, not a silent write
        scatter_add_rows(torch.zeros(10, 4), idx, torch.randn(3, 5))


def test_an_index_out_of_range_raises_instead_of_writing():
    with pytest.raises(IndexError):
        gather_rows(torch.randn(5, 3), torch.tensor([0, 5]))
    with pytest.raises(IndexError):
        scatter_add_rows(torch.zeros(5, 3), torch.tensor([-1]), torch.randn(1, 3))


def test_a_convolution_forward_and_backward_match_torchs_ops(monkeypatch):
    g = torch.Generator().manual_seed(2)
    coords = torch.unique(torch.randint(0, 12, (600, 3), generator=g), dim=0)
    coords = torch.cat([torch.zeros(len(coords), 1, dtype=torch.long), coords], 1)
    feats = torch.randn(len(coords), 8, generator=g)
    conv = sparse_layers.SubMConv3d(8, 6, 3)
    down = sparse_layers.SparseConv3d(6, 5, 2, 2)

    def run():
        x = SparseTensor(feats.clone().requires_grad_(True), coords)
        y = down(conv(x))
        y.feats.square().sum().backward()
        return y.feats.detach(), x.feats.grad, conv.kernel.grad.clone(), down.kernel.grad.clone()

    compiled = run()
    conv.zero_grad(), down.zero_grad()
    monkeypatch.setattr(sparse_layers, "gather_rows", lambda s, i, out=None: torch.index_select(s, 0, i, out=out))
    monkeypatch.setattr(sparse_layers, "scatter_add_rows", lambda o, i, s: o.index_add_(0, i, s))
    reference = run()
    for a, b in zip(compiled, reference):
        assert torch.equal(a, b)


def test_convolutions_on_two_threads_use_their_own_workspaces():
    """The gather / product scratch is per thread: a batch of scenes on threads gets the
    results one thread alone gets."""
    from concurrent.futures import ThreadPoolExecutor
    g = torch.Generator().manual_seed(3)
    conv = sparse_layers.SubMConv3d(8, 8, 3)
    scenes = []
    for n in (300, 900, 600, 1200):
        coords = torch.unique(torch.randint(0, 14, (n, 3), generator=g), dim=0)
        coords = torch.cat([torch.zeros(len(coords), 1, dtype=torch.long), coords], 1)
        scenes.append((torch.randn(len(coords), 8, generator=g), coords))

    def run(scene):
        with torch.no_grad():
            return conv(SparseTensor(scene[0], scene[1])).feats

    alone = [run(s) for s in scenes]
    with ThreadPoolExecutor(2) as pool:
        threaded = list(pool.map(run, scenes * 3))
    for i, out in enumerate(threaded):  # a shared scratch would mix rows: far beyond rounding
        assert torch.allclose(out, alone[i % len(scenes)], rtol=1e-6, atol=1e-6)


def test_the_workspace_serves_inference_mode_and_autograd_alike():
    """A network step runs under ``inference_mode``, training with autograd, in one process."""
    g = torch.Generator().manual_seed(4)
    coords = torch.unique(torch.randint(0, 10, (400, 3), generator=g), dim=0)
    coords = torch.cat([torch.zeros(len(coords), 1, dtype=torch.long), coords], 1)
    feats = torch.randn(len(coords), 8, generator=g)
    conv = sparse_layers.SubMConv3d(8, 8, 3)
    row_kernels._WORKSPACE.buffers = {}  # the buffer is made under inference_mode
    with torch.inference_mode():
        first = conv(SparseTensor(feats, coords)).feats.clone()
    x = SparseTensor(feats.clone().requires_grad_(True), coords)
    out = conv(x).feats
    out.sum().backward()
    assert torch.equal(out.detach(), first) and x.feats.grad is not None
