"""The arithmetic floor of a sparse network's forward pass: its sparse-convolution GEMMs alone.

``record_convs()`` patches ``tasks.nn.sparse_layers.sparse_conv`` (every 3D convolution with a
kernel map: submanifold, strided, transposed, the DoT's) and 1x1 ``SubMConv3d`` (a plain matmul)
for the duration of a ``with`` block and logs, per call, C_in, C_out and the pair count of every
non-empty kernel offset (the submanifold centre offset is one dense (N, C_in) @ (C_in, C_out)).
``floor_seconds(records)`` then runs exactly those GEMMs as ``torch.matmul(a, w, out=y)`` on
pre-made inputs (no gather, no scatter, no kernel map): the forward pass minus its floor is what
indexing, maps, the 2D pyramid, the projection and the feature-wise layers cost.
"""

from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import dataclass

import torch

from tasks.nn import sparse_layers


@dataclass
class ConvRecord:
    c_in: int
    c_out: int
    pairs: list[int]  # pair count per GEMM (non-empty kernel offset), centre offset included
    dtype: torch.dtype

    @property
    def flops(self) -> int:
        return 2 * sum(self.pairs) * self.c_in * self.c_out


@contextmanager
def record_convs():
    """Yield a list that fills with one ``ConvRecord`` per sparse convolution run inside."""
    records: list[ConvRecord] = []
    real_conv = sparse_layers.sparse_conv
    real_subm = sparse_layers.SubMConv3d.forward

    def conv(feats, kernel, km, bias=None):
        pairs = [b - a for k, a, b in km.splits if k != km.identity_k]
        if km.identity_k is not None:
            pairs.insert(0, km.n_out)
        records.append(ConvRecord(kernel.shape[1], kernel.shape[2], pairs, feats.dtype))
        return real_conv(feats, kernel, km, bias)

    def subm(self, x):
        if self.kernel_size == 1:
            records.append(ConvRecord(self.in_channels, self.out_channels, [len(x)],
                                      x.feats.dtype))
        return real_subm(self, x)

    sparse_layers.sparse_conv = conv
    sparse_layers.SubMConv3d.forward = subm
    try:
        yield records
    finally:
        sparse_layers.sparse_conv = real_conv
        sparse_layers.SubMConv3d.forward = real_subm


def floor_seconds(records: list[ConvRecord], clock=time.process_time) -> float:
    """Seconds (``clock``) of the recorded GEMMs as ``torch.matmul(..., out=)``, inputs and
    outputs allocated outside the timed loop (one conv's buffers at a time)."""
    total = 0.0
    gen = torch.Generator().manual_seed(0)
    for r in records:
        n = sum(r.pairs)
        a = torch.rand(n, r.c_in, generator=gen).to(r.dtype)
        y = torch.zeros(n, r.c_out, dtype=r.dtype)  # touched: no page faults in the loop
        w = torch.rand(len(r.pairs), r.c_in, r.c_out, generator=gen).to(r.dtype) - 0.5
        bounds, start = [], 0
        for p in r.pairs:
            bounds.append((start, start + p))
            start += p
        views = [(a[s:e], w[j], y[s:e]) for j, (s, e) in enumerate(bounds)]
        t0 = clock()
        for ai, wi, yi in views:
            torch.matmul(ai, wi, out=yi)
        total += clock() - t0
    return total


def summary(records: list[ConvRecord]) -> dict:
    return dict(convs=len(records), gemms=sum(len(r.pairs) for r in records),
                pairs=sum(sum(r.pairs) for r in records),
                gflop=sum(r.flops for r in records) / 1e9)
