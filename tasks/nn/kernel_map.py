"""Voxel keys, kernel offsets and neighbour (kernel) maps for sparse convolution.

Conventions, used by every sparse layer in ``tasks.nn``:

* Coordinates are int64 rows ``(batch, x, y, z)`` in units of the finest voxel. A tensor at
  tensor stride ``s`` only holds coordinates that are multiples of ``s`` (``floor(c / s) * s``,
  so negative coordinates round towards -inf).
* Key encoding (``encode_keys``): ``key = b << 51 | (x + 2**16) << 34 | (y + 2**16) << 17 |
  (z + 2**16)``: 12 bits of batch, 17 bits per spatial axis. Valid ranges: batch in [0, 4095],
  x, y, z in [-65536, 65535] (655 m either side of the origin at 1 cm voxels). Keys are
  non-negative and sort lexicographically by (b, x, y, z). The range is checked where
  coordinates enter a ``CoordinateManager`` and again for the reach of every kernel, so a
  neighbour query can never wrap into another voxel's key.
* Kernel offsets (``kernel_offsets``) follow MinkowskiEngine's ``HYPER_CUBE`` region
  (src/kernel_region.hpp, ``coordinate_at``): offset index ``k = ix + K*iy + K*K*iz``, x varying
  fastest; per axis the offset is ``(i - K//2) * dilation * tensor_stride`` for odd ``K`` and
  ``i * dilation * tensor_stride`` (i in [0, K)) for even ``K``. ``tensor_stride`` is the input's
  for a convolution, the output's (the finer one) for a transposed convolution.
* A kernel map from coordinate set A (input) to B (output) lists pairs ``(in_row, out_row, k)``
  with ``coord_A[in_row] = coord_B[out_row] + offset_k``; the convolution is
  ``out[out_row] += in[in_row] @ W[k]``. A transposed convolution from coarse B to fine A uses
  the same pairs with the roles swapped (as MinkowskiEngine does), so one map serves both.
* Neighbour search (``build_kernel_map``): a dense grid of input rows over the bounding box
  when it has at most ``GRID_CELLS_PER_QUERY`` cells per query (a room at 2-5 cm: ~1 cell per
  query), else the sorted keys and ``searchsorted``; the same pairs in the same order either way.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

BATCH_BITS = 12
COORD_BITS = 17
COORD_MIN = -(1 << (COORD_BITS - 1))
COORD_MAX = (1 << (COORD_BITS - 1)) - 1
BATCH_MAX = (1 << BATCH_BITS) - 1
_SHIFT_Z = 0
_SHIFT_Y = COORD_BITS
_SHIFT_X = 2 * COORD_BITS
_SHIFT_B = 3 * COORD_BITS
_MASK = (1 << COORD_BITS) - 1


def encode_keys(coords: torch.Tensor) -> torch.Tensor:
    """(N, 4) int64 (b, x, y, z) -> (N,) int64 keys; no range check (see ``check_coord_range``)."""
    c = coords.long()
    return ((c[:, 0] << _SHIFT_B) | ((c[:, 1] - COORD_MIN) << _SHIFT_X)
            | ((c[:, 2] - COORD_MIN) << _SHIFT_Y) | (c[:, 3] - COORD_MIN))


def decode_keys(keys: torch.Tensor) -> torch.Tensor:
    """(N,) int64 keys -> (N, 4) int64 coordinates (inverse of ``encode_keys``)."""
    return torch.stack([keys >> _SHIFT_B,
                        ((keys >> _SHIFT_X) & _MASK) + COORD_MIN,
                        ((keys >> _SHIFT_Y) & _MASK) + COORD_MIN,
                        (keys & _MASK) + COORD_MIN], dim=1)


def offset_keys(offsets: torch.Tensor) -> torch.Tensor:
    """(K, 3) spatial offsets -> (K,) key deltas: key(c + d) = key(c) + delta while in range."""
    o = offsets.long()
    return (o[:, 0] << _SHIFT_X) + (o[:, 1] << _SHIFT_Y) + o[:, 2]


def coord_bounds(coords: torch.Tensor) -> tuple[int, int, int]:
    """(max batch, min spatial, max spatial) as Python ints; one device sync."""
    if coords.shape[0] == 0:
        return 0, 0, 0
    b = coords[:, 0]
    s = coords[:, 1:]
    vals = torch.stack([b.min(), b.max(), s.min(), s.max()]).tolist()
    if vals[0] < 0:
        raise ValueError(f"batch indices must be >= 0, got {vals[0]}")
    return vals[1], vals[2], vals[3]


def check_coord_range(bounds: tuple[int, int, int], reach: int = 0) -> None:
    """Raise if coordinates (grown by ``reach`` voxels either side) leave the key's range."""
    bmax, cmin, cmax = bounds
    if bmax > BATCH_MAX:
        raise ValueError(f"batch index {bmax} exceeds {BATCH_MAX}")
    if cmin - reach < COORD_MIN or cmax + reach > COORD_MAX:
        raise ValueError(f"coordinates [{cmin}, {cmax}] +- {reach} leave the key range "
                         f"[{COORD_MIN}, {COORD_MAX}]")


def kernel_offsets(kernel_size: int, tensor_stride: int = 1, dilation: int = 1,
                   device=None) -> torch.Tensor:
    """(K**3, 3) int64 offsets in MinkowskiEngine's order (x fastest), in finest-voxel units."""
    i = torch.arange(kernel_size, dtype=torch.long, device=device)
    if kernel_size % 2 == 1:
        i = i - kernel_size // 2
    step = i * (dilation * tensor_stride)
    gz, gy, gx = torch.meshgrid(step, step, step, indexing="ij")
    return torch.stack([gx.reshape(-1), gy.reshape(-1), gz.reshape(-1)], dim=1)


@dataclass
class KernelMap:
    """Pairs grouped by kernel offset: rows ``splits[j] = (k, start, stop)`` index
    ``in_idx[start:stop]`` / ``out_idx[start:stop]``; empty offsets are absent.

    ``identity_k`` is the offset whose pairs are exactly ``(r, r)`` for every row (the centre of a
    submanifold kernel), which the convolution applies as one dense matmul with no gather.
    """

    in_idx: torch.Tensor
    out_idx: torch.Tensor
    splits: list[tuple[int, int, int]]
    kernel_volume: int
    n_in: int
    n_out: int
    identity_k: int | None = None

    def transposed(self) -> "KernelMap":
        """The same pairs read from output to input (the transposed convolution's map)."""
        return KernelMap(self.out_idx, self.in_idx, self.splits, self.kernel_volume,
                         self.n_out, self.n_in, self.identity_k)

    @property
    def num_pairs(self) -> int:
        return int(self.in_idx.shape[0])


def _group_by_offset(k_ids: torch.Tensor, in_idx: torch.Tensor, out_idx: torch.Tensor,
                     kernel_volume: int, presorted: bool) -> tuple:
    if not presorted:
        order = torch.sort(k_ids, stable=True).indices
        k_ids, in_idx, out_idx = k_ids[order], in_idx[order], out_idx[order]
    counts = torch.bincount(k_ids, minlength=kernel_volume).tolist()
    splits, start = [], 0
    for k, n in enumerate(counts):
        if n:
            splits.append((k, start, start + n))
        start += n
    return in_idx, out_idx, splits


# The dense lookup grid is used while it has at most this many cells per query (and at most
# GRID_MAX_CELLS): a grid read is one gather per query against searchsorted's ~log2(N) scattered
# reads (the paper preset's 5x5x5 stem searches 62 offsets per voxel).
GRID_CELLS_PER_QUERY = 8
GRID_MAX_CELLS = 1 << 25  # 128 MB of int32


def _grid_neighbours(in_coords: torch.Tensor, out_coords: torch.Tensor, offsets: torch.Tensor,
                     step: int) -> tuple[torch.Tensor, torch.Tensor] | None:
    """(found (S, n_out) bool, input row of each found pair in row-major order) by a dense grid
    of input rows over the bounding box of the inputs and of every query; None when that grid
    would be too large. ``step`` divides every coordinate and offset (the input's stride)."""
    n_q = offsets.shape[0] * out_coords.shape[0]
    lo = torch.minimum(in_coords.min(0).values, out_coords.min(0).values)
    hi = torch.maximum(in_coords.max(0).values, out_coords.max(0).values)
    lo[1:] += offsets.min(0).values.clamp(max=0)
    hi[1:] += offsets.max(0).values.clamp(min=0)
    lo[0] = 0
    dims = ((hi - lo) // torch.tensor([1, step, step, step], device=lo.device) + 1).tolist()
    cells = dims[0] * dims[1] * dims[2] * dims[3]
    if cells > min(GRID_MAX_CELLS, GRID_CELLS_PER_QUERY * n_q) or in_coords.shape[0] >= 2**31:
        return None
    scale = torch.tensor([1, step, step, step], device=lo.device)
    place = torch.tensor([dims[1] * dims[2] * dims[3], dims[2] * dims[3], dims[3], 1],
                         device=lo.device)
    lin_in = (((in_coords - lo) // scale) * place).sum(1)
    lin_out = (((out_coords - lo) // scale) * place).sum(1)
    grid = torch.full((cells,), -1, dtype=torch.int32, device=lo.device)
    grid[lin_in] = torch.arange(in_coords.shape[0], dtype=torch.int32, device=lo.device)
    deltas = ((offsets // step) * place[1:]).sum(1)
    q = lin_out.unsqueeze(0) + deltas.unsqueeze(1)  # (S, n_out), inside the grid by the box
    rows = grid.index_select(0, q.reshape(-1)).view(q.shape)
    found = rows >= 0
    return found, rows[found].long()


def _search_neighbours(in_sorted_keys: torch.Tensor, in_order: torch.Tensor,
                       out_keys: torch.Tensor, offsets: torch.Tensor
                       ) -> tuple[torch.Tensor, torch.Tensor]:
    """``_grid_neighbours``'s result by sorted keys + searchsorted (any extent)."""
    n_in = in_sorted_keys.shape[0]
    q = out_keys.unsqueeze(0) + offset_keys(offsets).unsqueeze(1)  # (S, n_out)
    if n_in == 0 or out_keys.shape[0] == 0:
        return torch.zeros_like(q, dtype=torch.bool), q.new_zeros(0)
    pos = torch.searchsorted(in_sorted_keys, q).clamp_(max=n_in - 1)
    found = in_sorted_keys[pos] == q
    return found, in_order[pos[found]]


def build_kernel_map(in_sorted_keys: torch.Tensor, in_order: torch.Tensor,
                     out_keys: torch.Tensor, offsets: torch.Tensor,
                     submanifold: bool = False, in_coords: torch.Tensor | None = None,
                     out_coords: torch.Tensor | None = None, step: int = 1) -> KernelMap:
    """Neighbour map: for every output row and offset, the input row at ``out + offset``.

    With ``in_coords`` / ``out_coords`` (the sets behind the keys; ``step`` divides every
    coordinate and offset) a dense grid of input rows answers the queries while it stays small
    (``GRID_CELLS_PER_QUERY``); otherwise ``key(out) + delta(offset)`` is looked up among the
    sorted input keys. Both give the same pairs in the same order.
    ``in_sorted_keys`` / ``in_order``: the input keys sorted and the permutation that sorts them.
    ``submanifold``: input and output sets are the same and the offsets symmetric, so only half
    the offsets are searched; offset ``K-1-k`` (= -offset_k) gets the swapped pairs of ``k``.
    Pairs are grouped by offset, each offset's in the order of its output rows (mirrored
    offsets: of their input rows), with no sort.
    """
    kv = offsets.shape[0]
    n_in, n_out = in_sorted_keys.shape[0], out_keys.shape[0]
    centre = kv // 2
    search = torch.arange(centre if submanifold else kv, device=out_keys.device)
    hit = None
    if in_coords is not None and n_in and n_out:
        hit = _grid_neighbours(in_coords, out_coords, offsets[search], step)
    if hit is None:
        hit = _search_neighbours(in_sorted_keys, in_order, out_keys, offsets[search])
    found, i_rows = hit
    o_rows = found.nonzero(as_tuple=True)[1]  # sorted by offset, then output row
    counts = found.sum(1).tolist()
    if not submanifold:
        return KernelMap(i_rows, o_rows, _splits(range(kv), counts), kv, n_in, n_out)
    rows = torch.arange(n_out, device=out_keys.device)
    ends = torch.tensor(counts).cumsum(0).tolist()
    block = [(e - c, e) for c, e in zip(counts, ends)]  # each searched offset's pairs
    mirrored = [(i_rows[a:b], o_rows[a:b]) for a, b in reversed(block)]  # k = centre+1 ..
    in_idx = torch.cat([i_rows, rows, *(o for _, o in mirrored)])
    out_idx = torch.cat([o_rows, rows, *(i for i, _ in mirrored)])
    splits = _splits(range(kv), counts + [n_out] + counts[::-1])
    return KernelMap(in_idx, out_idx, splits, kv, n_in, n_out, identity_k=centre)


def _splits(ks, counts) -> list[tuple[int, int, int]]:
    """(k, start, stop) of the non-empty offsets, pairs stored offset after offset."""
    splits, start = [], 0
    for k, n in zip(ks, counts):
        if n:
            splits.append((k, start, start + n))
        start += n
    return splits


def build_child_map(in_coords: torch.Tensor, parent_idx: torch.Tensor, out_coords: torch.Tensor,
                    in_stride: int, kernel_size: int) -> KernelMap:
    """Kernel map for an even kernel equal to the stride (e.g. kernel 2, stride 2) with
    dilation 1: each input has exactly one pair, to its parent, with no search needed."""
    rel = torch.div(in_coords[:, 1:] - out_coords[parent_idx, 1:], in_stride,
                    rounding_mode="floor")
    k_ids = rel[:, 0] + kernel_size * (rel[:, 1] + kernel_size * rel[:, 2])
    rows = torch.arange(in_coords.shape[0], device=in_coords.device)
    kv = kernel_size ** 3
    in_idx, out_idx, splits = _group_by_offset(k_ids, rows, parent_idx, kv, presorted=False)
    return KernelMap(in_idx, out_idx, splits, kv, in_coords.shape[0], out_coords.shape[0])
