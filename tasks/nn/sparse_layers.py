"""Sparse 3D convolution, transposed convolution, pooling and feature-wise layers.

Weight layout (the same as MinkowskiEngine's ``kernel`` parameter): ``kernel`` has shape
``(kernel_volume, C_in, C_out)`` with ``kernel_volume = K**3`` and offset index
``k = ix + K*iy + K*K*iz`` (x fastest; see ``tasks.nn.kernel_map.kernel_offsets``); a layer
computes ``out[o] = sum_k in[o + offset_k] @ kernel[k] (+ bias)``. The equivalent dense weight
is ``kernel_to_conv3d_weight(kernel)`` for ``torch.nn.functional.conv3d`` on a grid indexed
``[x, y, z]`` (and ``kernel_to_conv_transpose3d_weight`` for ``conv_transpose3d``).

Each convolution is gather-GEMM-scatter per non-empty kernel offset
(``index_select -> mm -> index_add_``, into two scratch matrices of a per-thread workspace; on CPU the gather
and the scatter are ``tasks.nn.row_kernels``' compiled loops, bit for bit the same), the submanifold
centre offset as one plain matmul; the
backward pass is the same loop with the map read backwards (input gradient) and one
``gathered_in.T @ gathered_grad`` per offset (weight gradient), so nothing per offset is kept
for backward. Results are deterministic on CPU (``index_add_`` accumulates in order there; on
CUDA it uses atomics). Under autocast the matmuls run in the autocast dtype (float16 on CUDA,
bfloat16 on CPU by default) and gradients come back in the inputs' dtypes. Double backward is
not supported.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.autograd.function import once_differentiable

from tasks.nn.kernel_map import KernelMap, decode_keys, encode_keys
from tasks.nn.row_kernels import gather_rows, scatter_add_rows, workspace
from tasks.nn.sparse_tensor import SparseTensor


def _gather_gemm_scatter(feats: torch.Tensor, weight: torch.Tensor, in_idx: torch.Tensor,
                         out_idx: torch.Tensor, km: KernelMap, n_out: int) -> torch.Tensor:
    """out[out_idx] += feats[in_idx] @ weight[k], offset by offset; weight (K, C_in, C_out).

    The gathered rows and their products go to two scratch matrices sized for the largest
    offset, cut from the thread's workspace (``row_kernels.workspace``): a fresh multi-MB tensor per offset
    or per call costs page faults."""
    ident = km.identity_k
    if ident is not None:
        out = feats @ weight[ident]
    else:
        out = feats.new_zeros((n_out, weight.shape[2]))
    largest = max((b - a for k, a, b in km.splits if k != ident), default=0)
    gathered, product = workspace(feats, largest, feats.shape[1], weight.shape[2])
    for k, a, b in km.splits:
        if k == ident:
            continue
        g = gather_rows(feats, in_idx[a:b], out=gathered[:b - a])
        scatter_add_rows(out, out_idx[a:b], torch.mm(g, weight[k], out=product[:b - a]))
    return out


def _compute_dtype(feats: torch.Tensor) -> torch.dtype:
    dev = feats.device.type
    if feats.dtype.is_floating_point and torch.is_autocast_enabled(dev):
        return torch.get_autocast_dtype(dev)
    return feats.dtype


class _SparseConvFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx, feats: torch.Tensor, weight: torch.Tensor, km: KernelMap) -> torch.Tensor:
        # one explicit compute dtype (the autocast one if active) for the matmuls and the
        # index_add_ buffers alike; backward runs outside autocast and reuses it
        dtype = _compute_dtype(feats)
        ctx.dtypes = (feats.dtype, weight.dtype)
        with torch.autocast(feats.device.type, enabled=False):
            feats, weight = feats.to(dtype).contiguous(), weight.to(dtype)
            ctx.km = km
            ctx.save_for_backward(feats, weight)
            return _gather_gemm_scatter(feats, weight, km.in_idx, km.out_idx, km, km.n_out)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out: torch.Tensor):
        feats, weight = ctx.saved_tensors
        km: KernelMap = ctx.km
        grad_out = grad_out.to(feats.dtype).contiguous()
        grad_feats = grad_weight = None
        if ctx.needs_input_grad[0]:
            grad_feats = _gather_gemm_scatter(grad_out, weight.transpose(1, 2), km.out_idx,
                                              km.in_idx, km, km.n_in)
        if ctx.needs_input_grad[1]:
            grad_weight = torch.zeros_like(weight)
            for k, a, b in km.splits:
                if k == km.identity_k:
                    grad_weight[k] = feats.t() @ grad_out
                else:
                    gin = gather_rows(feats, km.in_idx[a:b])
                    grad_weight[k] = gin.t() @ gather_rows(grad_out, km.out_idx[a:b])
        if grad_feats is not None:
            grad_feats = grad_feats.to(ctx.dtypes[0])
        if grad_weight is not None:
            grad_weight = grad_weight.to(ctx.dtypes[1])
        return grad_feats, grad_weight, None


def sparse_conv(feats: torch.Tensor, kernel: torch.Tensor, km: KernelMap,
                bias: torch.Tensor | None = None) -> torch.Tensor:
    """Functional sparse convolution of ``feats`` (n_in, C_in) over kernel map ``km`` with
    ``kernel`` (K, C_in, C_out); returns (n_out, C_out)."""
    if kernel.shape[0] != km.kernel_volume:
        raise ValueError(f"kernel volume {kernel.shape[0]} != map's {km.kernel_volume}")
    out = _SparseConvFunction.apply(feats, kernel, km)
    return out if bias is None else out + bias


class _SparseConvBase(nn.Module):
    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, stride: int,
                 dilation: int, bias: bool, transposed: bool) -> None:
        super().__init__()
        if kernel_size < 1 or stride < 1 or dilation < 1:
            raise ValueError("kernel_size, stride and dilation must be >= 1")
        self.in_channels, self.out_channels = in_channels, out_channels
        self.kernel_size, self.stride, self.dilation = kernel_size, stride, dilation
        self.transposed = transposed
        self.kernel = nn.Parameter(torch.empty(kernel_size ** 3, in_channels, out_channels))
        self.bias = nn.Parameter(torch.empty(out_channels)) if bias else None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        # MinkowskiEngine's init: U(-1/sqrt(n), 1/sqrt(n)), n = fan (in, or out if transposed)
        n = (self.out_channels if self.transposed else self.in_channels) * self.kernel.shape[0]
        bound = 1.0 / math.sqrt(n)
        nn.init.uniform_(self.kernel, -bound, bound)
        if self.bias is not None:
            nn.init.uniform_(self.bias, -bound, bound)

    def extra_repr(self) -> str:
        return (f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, "
                f"stride={self.stride}, dilation={self.dilation}, bias={self.bias is not None}")


class SubMConv3d(_SparseConvBase):
    """Submanifold convolution: output coordinates = input coordinates; odd kernel."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3,
                 dilation: int = 1, bias: bool = False) -> None:
        if kernel_size % 2 == 0:
            raise ValueError("SubMConv3d needs an odd kernel size")
        super().__init__(in_channels, out_channels, kernel_size, 1, dilation, bias, False)

    def forward(self, x: SparseTensor) -> SparseTensor:
        if self.kernel_size == 1:
            out = x.feats @ self.kernel[0]
            return x.replace(out if self.bias is None else out + self.bias)
        km = x.manager.kernel_map(x.stride, x.stride, self.kernel_size, self.dilation)
        return x.replace(sparse_conv(x.feats, self.kernel, km, self.bias))


class SparseConv3d(_SparseConvBase):
    """Strided (downsampling) convolution as MinkowskiConvolution with ``stride``: output
    coordinates ``floor(c / (s*stride)) * (s*stride)`` at tensor stride ``s*stride``; offsets of
    the input's stride (kernel 2: {0, s} per axis; kernel 3: {-s, 0, s}). ``stride=1`` keeps the
    input coordinates."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 2,
                 stride: int = 2, dilation: int = 1, bias: bool = False) -> None:
        super().__init__(in_channels, out_channels, kernel_size, stride, dilation, bias, False)

    def forward(self, x: SparseTensor) -> SparseTensor:
        out_stride = x.stride * self.stride
        km = x.manager.kernel_map(x.stride, out_stride, self.kernel_size, self.dilation)
        out = sparse_conv(x.feats, self.kernel, km, self.bias)
        return SparseTensor(out, stride=out_stride, manager=x.manager)


class SparseConvTranspose3d(_SparseConvBase):
    """Transposed (upsampling) convolution onto the cached coordinates at ``s / stride`` (the
    finer level this tensor came down from): ``out[c + offset_k] += in[c] @ kernel[k]``, offsets
    of the output's (finer) stride, reusing the down-convolution's kernel map."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 2,
                 stride: int = 2, dilation: int = 1, bias: bool = False) -> None:
        super().__init__(in_channels, out_channels, kernel_size, stride, dilation, bias, True)

    def forward(self, x: SparseTensor) -> SparseTensor:
        if x.stride % self.stride:
            raise ValueError(f"tensor stride {x.stride} not divisible by {self.stride}")
        out_stride = x.stride // self.stride
        if not x.manager.has(out_stride):
            raise ValueError(f"no cached coordinates at stride {out_stride} to upsample onto")
        km = x.manager.kernel_map(out_stride, x.stride, self.kernel_size,
                                  self.dilation).transposed()
        out = sparse_conv(x.feats, self.kernel, km, self.bias)
        return SparseTensor(out, stride=out_stride, manager=x.manager)


def _scatter_max(values: torch.Tensor, index: torch.Tensor, n_out: int) -> torch.Tensor:
    """Row-wise max of ``values`` (M, C) into ``n_out`` rows by ``index`` (M,); rows with no
    value are 0. Gradient goes to the maximal entries (shared equally on exact ties)."""
    out = values.new_zeros((n_out, values.shape[1]))
    idx = index.unsqueeze(1).expand(-1, values.shape[1])
    return out.scatter_reduce(0, idx, values, reduce="amax", include_self=False)


class SparseMaxPool3d(nn.Module):
    """Max pooling over the same kernel maps as the convolutions (maxima over active inputs
    only; inactive sites are absent, not zero)."""

    def __init__(self, kernel_size: int = 2, stride: int = 2, dilation: int = 1) -> None:
        super().__init__()
        self.kernel_size, self.stride, self.dilation = kernel_size, stride, dilation

    def forward(self, x: SparseTensor) -> SparseTensor:
        out_stride = x.stride * self.stride
        km = x.manager.kernel_map(x.stride, out_stride, self.kernel_size, self.dilation)
        out = _scatter_max(x.feats.index_select(0, km.in_idx), km.out_idx, km.n_out)
        return SparseTensor(out, stride=out_stride, manager=x.manager)


def segment_max(feats: torch.Tensor, segment: torch.Tensor, num_segments: int) -> torch.Tensor:
    """Max of the rows of ``feats`` (M, C) sharing a segment id (M,) -> (num_segments, C);
    empty segments are 0."""
    return _scatter_max(feats, segment.long(), num_segments)


def coordinate_max_pool(coords: torch.Tensor, feats: torch.Tensor, stride: int = 1,
                        manager=None) -> tuple[SparseTensor, torch.Tensor]:
    """Reduce rows sharing a coordinate by max (e.g. DoT: max over views of the features that
    several views put on one voxel). ``coords`` (M, 4), ``feats`` (M, C). Returns the tensor on
    the unique coordinates (key order) and the inverse map (M,) from rows to its rows."""
    uniq, inverse = torch.unique(encode_keys(coords), sorted=True, return_inverse=True)
    pooled = segment_max(feats, inverse, uniq.numel())
    return SparseTensor(pooled, decode_keys(uniq), stride=stride, manager=manager), inverse


def max_pool_onto(target: SparseTensor, coords: torch.Tensor, feats: torch.Tensor) -> SparseTensor:
    """Max of ``feats`` (M, C) rows per coordinate, written onto ``target``'s coordinates (same
    stride, shared manager); rows whose coordinate ``target`` lacks are dropped, target voxels
    that no row reaches get 0."""
    rows = target.lookup(coords)
    keep = rows >= 0
    pooled = segment_max(feats[keep], rows[keep], len(target))
    return target.replace(pooled)


def global_max_pool(x: SparseTensor, batch_size: int | None = None) -> torch.Tensor:
    """(B, C) max over all voxels of each batch item (0 for an empty item)."""
    b = x.coords[:, 0]
    if batch_size is None:
        batch_size = int(b.max()) + 1 if len(x) else 0
    n = batch_size
    return segment_max(x.feats, b, n)


def scene_norm(feats: torch.Tensor, batch: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor,
               eps: float) -> torch.Tensor:
    """Each scene's voxels (``batch`` (N,) the scene index) normalised by their own per-channel mean
    and (biased) variance, then ``* weight + bias``: train-mode BatchNorm of one scene, per scene."""
    if len(feats) == 0:
        return feats
    if bool((batch == batch[0]).all()):  # one scene (training's batch_scenes=1, every test)
        var, mean = torch.var_mean(feats, dim=0, unbiased=False)
        return (feats - mean) * torch.rsqrt(var + eps) * weight + bias
    n = int(batch.max()) + 1
    counts = torch.bincount(batch, minlength=n).clamp_min(1).to(feats.dtype)[:, None]
    mean = feats.new_zeros((n, feats.shape[1])).index_add(0, batch, feats) / counts
    centred = feats - mean[batch]
    var = feats.new_zeros((n, feats.shape[1])).index_add(0, batch, centred * centred) / counts
    return centred * torch.rsqrt(var[batch] + eps) * weight + bias


class SparseBatchNorm(nn.BatchNorm1d):
    """BatchNorm1d over the features of all active voxels. ``per_scene`` (set by the network that
    owns the layer, ``MinkUNetConfig.norm="scene"``): every scene is normalised by its own voxels'
    statistics (``scene_norm``) in training and at test alike; the running averages are then
    neither updated nor used (the parameters and buffers are BatchNorm's, so either kind of
    checkpoint loads into either kind of layer)."""

    per_scene = False

    def __init__(self, num_features: int, *args, inplace: bool = False, **kwargs) -> None:
        super().__init__(num_features, *args, **kwargs)
        # ``inplace``: where the input is a fresh tensor nobody else reads (a convolution's
        # output), eval without autograd normalises it in place: bit for bit the same values,
        # without a new buffer to allocate and fault in (benchmarks/forward_ab.py)
        self.inplace = inplace

    def _in_place(self, feats: torch.Tensor) -> bool:
        return (self.inplace and not self.training and not torch.is_grad_enabled()
                and self.running_mean is not None and self.weight is not None
                and feats.device.type == "cpu"
                and feats.dtype == self.weight.dtype == self.running_mean.dtype
                and feats.dim() == 2 and feats.is_contiguous())

    def forward(self, x: SparseTensor) -> SparseTensor:  # type: ignore[override]
        if self.per_scene:
            return x.replace(scene_norm(x.feats, x.coords[:, 0], self.weight, self.bias, self.eps))
        if self._in_place(x.feats):
            f, none = x.feats, x.feats.new_empty(0)
            torch.ops.aten.native_batch_norm.out(f, self.weight, self.bias, self.running_mean,
                                                 self.running_var, False, 0.0, self.eps,
                                                 out=f, save_mean=none, save_invstd=none.clone())
            return x.replace(f)
        return x.replace(super().forward(x.feats))


class SparseReLU(nn.ReLU):
    """``inplace=True`` where the input is a fresh tensor nobody else reads (a norm's output, a
    sum): as ``nn.ReLU(inplace=True)``, which autograd allows after BatchNorm and additions."""

    def forward(self, x: SparseTensor) -> SparseTensor:  # type: ignore[override]
        return x.replace(super().forward(x.feats))


class SparseDropout(nn.Dropout):
    def forward(self, x: SparseTensor) -> SparseTensor:  # type: ignore[override]
        return x.replace(super().forward(x.feats))


class FeatureWise(nn.Module):
    """Apply any (N, C) -> (N, C') module to the features, keeping the coordinates."""

    def __init__(self, module: nn.Module) -> None:
        super().__init__()
        self.module = module

    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.replace(self.module(x.feats))


# weight conversion -----------------------------------------------------------------------------
def _side(kernel: torch.Tensor) -> int:
    k = round(kernel.shape[0] ** (1.0 / 3.0))
    if k ** 3 != kernel.shape[0]:
        raise ValueError(f"kernel volume {kernel.shape[0]} is not a cube")
    return k


def kernel_to_conv3d_weight(kernel: torch.Tensor) -> torch.Tensor:
    """(K**3, C_in, C_out) -> conv3d weight (C_out, C_in, K, K, K) for a grid indexed [x, y, z]."""
    k = _side(kernel)
    return kernel.reshape(k, k, k, *kernel.shape[1:]).permute(4, 3, 2, 1, 0)


def conv3d_weight_to_kernel(weight: torch.Tensor) -> torch.Tensor:
    """conv3d weight (C_out, C_in, K, K, K) on [x, y, z] -> (K**3, C_in, C_out)."""
    c_out, c_in, k = weight.shape[:3]
    return weight.permute(4, 3, 2, 1, 0).reshape(k ** 3, c_in, c_out)


def kernel_to_conv_transpose3d_weight(kernel: torch.Tensor) -> torch.Tensor:
    """(K**3, C_in, C_out) -> conv_transpose3d weight (C_in, C_out, K, K, K) on [x, y, z]."""
    k = _side(kernel)
    return kernel.reshape(k, k, k, *kernel.shape[1:]).permute(3, 4, 2, 1, 0)


def convert_minkowski_kernel(kernel: torch.Tensor) -> torch.Tensor:
    """A MinkowskiConvolution(/Transpose) ``kernel`` -> this module's ``kernel``.

    MinkowskiEngine stores (kernel_volume, in, out) in the same offset order as ours (x fastest,
    odd kernels centred, even kernels [0, K)), so 3D kernels pass through unchanged; a
    kernel-size-1 stride-1 convolution is stored there as (in, out) and gains the leading 1.
    """
    if kernel.dim() == 2:
        return kernel.unsqueeze(0).clone()
    if kernel.dim() != 3:
        raise ValueError(f"unexpected MinkowskiEngine kernel shape {tuple(kernel.shape)}")
    _side(kernel)
    return kernel.clone()


def convert_minkowski_state_dict(state: dict) -> dict:
    """Rename/reshape a MinkowskiEngine state dict for modules built from these layers:
    ``*.kernel`` via ``convert_minkowski_kernel``, a convolution's ``*.bias`` (1, C) -> (C,),
    ``MinkowskiBatchNorm``'s ``X.bn.<param>`` -> ``X.<param>``. Module paths must otherwise
    match (same attribute names in the network definition)."""
    out = {}
    for key, value in state.items():
        prefix, _, name = key.rpartition(".")
        if name == "kernel":
            value = convert_minkowski_kernel(value)
        elif name == "bias" and value.dim() == 2 and f"{prefix}.kernel" in state:
            value = value.reshape(-1)
        if prefix.endswith(".bn") or prefix == "bn":
            key = f"{prefix[:-3]}.{name}" if prefix != "bn" else name
        out[key] = value
    return out
