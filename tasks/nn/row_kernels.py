"""Compiled row gather and row scatter-add of the sparse convolutions on CPU (numba, ``nogil``,
``cache=True``; where the cache lives: ``tasks/__init__.py``), and the per-thread workspace their
rows are gathered into.

``torch.index_add_`` on CPU expands the row index over the channels and runs ``scatter_add_``,
one index read per element, and ``index_select`` copies row by row through its generic path:
together they were 17 % of the ``paper`` forward, two fifths of what it adds above its GEMM floor
(``benchmarks/network_profile.py``). These loops do the same additions in the same order (row by
row, in index order, without fastmath), so their results are bit for bit those of
``index_select`` / ``index_add_`` (``tests/nn/test_row_kernels.py``); they only pay off because
the inner loop runs over one contiguous row.

Serial on purpose: ``network.threads`` is 1 by default, and a batch of scenes on threads must not
launch numba's parallel layers concurrently.
"""

from __future__ import annotations

import threading

import torch
from numba import njit

OPTS = dict(cache=True, nogil=True, boundscheck=False)
# the dtypes the kernels are compiled for; anything else (bfloat16 under CPU autocast, CUDA)
# takes torch's own ops
_DTYPES = (torch.float32, torch.float64)


@njit(**OPTS)
def _gather(out, src, idx):
    n, c = out.shape
    rows = src.shape[0]
    for i in range(n):
        s = idx[i]
        if s < 0 or s >= rows:  # torch's ops check this too; a bad map must not write anywhere
            raise IndexError("row index out of range")
        for j in range(c):
            out[i, j] = src[s, j]


@njit(**OPTS)
def _scatter_add(out, idx, src):
    n, c = src.shape
    rows = out.shape[0]
    for i in range(n):
        o = idx[i]
        if o < 0 or o >= rows:
            raise IndexError("row index out of range")
        for j in range(c):
            out[o, j] += src[i, j]


def _compiled(rows: torch.Tensor, other: torch.Tensor, idx: torch.Tensor) -> bool:
    """Whether the loops take the call: two 2-D contiguous CPU matrices of one compiled dtype and
    a contiguous int64 row index (the shapes are each wrapper's own check)."""
    return (rows.device.type == "cpu" and rows.dtype in _DTYPES and other.dtype == rows.dtype
            and other.device == rows.device == idx.device and idx.dtype == torch.long
            and rows.dim() == other.dim() == 2 and idx.dim() == 1
            and rows.is_contiguous() and other.is_contiguous() and idx.is_contiguous())


def gather_rows(src: torch.Tensor, idx: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
    """``torch.index_select(src, 0, idx, out=out)`` for 2-D ``src`` (other shapes, dtypes and
    devices go to ``index_select`` itself, which also raises their errors)."""
    if out is None:
        out = src.new_empty((idx.shape[0], src.shape[1]))
    if _compiled(src, out, idx) and out.shape == (idx.shape[0], src.shape[1]):
        _gather(out.detach().numpy(), src.detach().numpy(), idx.numpy())
        return out
    return torch.index_select(src, 0, idx, out=out)


def scatter_add_rows(out: torch.Tensor, idx: torch.Tensor, src: torch.Tensor) -> torch.Tensor:
    """``out.index_add_(0, idx, src)`` for 2-D ``out`` / ``src``, in place; returns ``out``."""
    if _compiled(out, src, idx) and src.shape == (idx.shape[0], out.shape[1]):
        _scatter_add(out.detach().numpy(), idx.numpy(), src.detach().numpy())
        return out
    return out.index_add_(0, idx, src)


_WORKSPACE = threading.local()


def workspace(like: torch.Tensor, rows: int, c_in: int, c_out: int):
    """Two scratch matrices (rows, c_in) and (rows, c_out) of ``like``'s dtype and device, cut
    from one buffer per thread that only grows: a convolution's gathers and products never leave
    it, and a fresh buffer of tens of MB per convolution is fresh memory from the kernel every
    time (glibc maps blocks over 32 MB anew on each allocation): with the in-place layers it
    cut the ``paper`` forward's minor page faults by 57-78 % (``benchmarks/forward_ab.py``)."""
    key = (like.dtype, like.device)
    cache = getattr(_WORKSPACE, "buffers", None)
    if cache is None:
        cache = _WORKSPACE.buffers = {}
    need = rows * (c_in + c_out)
    buf = cache.get(key)
    if buf is None or buf.numel() < need:
        # a normal tensor even when made under inference_mode: it is written in either mode
        with torch.inference_mode(False):
            buf = cache[key] = torch.empty(max(need, 1), dtype=like.dtype, device=like.device)
    return buf[:rows * c_in].view(rows, c_in), buf[rows * c_in:need].view(rows, c_out)


__all__ = ["gather_rows", "scatter_add_rows", "workspace"]
