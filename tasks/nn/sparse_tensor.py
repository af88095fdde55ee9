"""SparseTensor, its coordinate manager (the cache of coordinate sets and kernel maps), sparse
concatenation and point voxelisation.

Coordinates are int64 ``(batch, x, y, z)`` in units of the finest voxel (see
``tasks.nn.kernel_map`` for the key encoding and its ranges); features are ``(N, C)`` floats; a
tensor at tensor stride ``s`` holds coordinates that are multiples of ``s``. Every tensor derived
from one input shares that input's ``CoordinateManager``: the coordinate set of each stride, the
fine-to-coarse parent maps and every kernel map (keyed by in stride, out stride, kernel size and
dilation) are built once and reused by all layers of that level, the transposed convolution
going back up included. Tensors follow the device of their coordinates; nothing here is CPU-only.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import torch

from tasks.nn.kernel_map import (BATCH_MAX, COORD_MAX, COORD_MIN, KernelMap, build_child_map,
                                 build_kernel_map, check_coord_range, coord_bounds, decode_keys,
                                 encode_keys, kernel_offsets)


class CoordinateManager:
    """Coordinate sets per tensor stride and the maps between them, each built once.

    ``stats`` counts ``kernel_map_builds``, ``kernel_map_hits``, ``downsample_builds`` (coarse
    coordinate sets made by ``downsample``) so tests and profiles can see the reuse.
    """

    def __init__(self) -> None:
        self._coords: dict[int, torch.Tensor] = {}
        self._keys: dict[int, torch.Tensor] = {}
        self._sorted: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}
        self._bounds: dict[int, tuple[int, int, int]] = {}
        self._parents: dict[tuple[int, int], torch.Tensor] = {}
        self._kernel_maps: dict[tuple[int, int, int, int], KernelMap] = {}
        self.stats: Counter = Counter()

    # coordinate sets -------------------------------------------------------------------------
    def strides(self) -> list[int]:
        return sorted(self._coords)

    def has(self, stride: int) -> bool:
        return stride in self._coords

    def coords(self, stride: int) -> torch.Tensor:
        if stride not in self._coords:
            raise KeyError(f"no coordinates at tensor stride {stride}; have {self.strides()}")
        return self._coords[stride]

    def insert(self, stride: int, coords: torch.Tensor) -> None:
        """Register unique coordinates at ``stride`` (the same set again is a no-op)."""
        if stride in self._coords:
            old = self._coords[stride]
            if coords is old or (coords.shape == old.shape and torch.equal(coords.to(old.device),
                                                                             old)):
                return
            raise ValueError(f"a different coordinate set already exists at stride {stride}; "
                             "use a new CoordinateManager for it")
        if coords.dim() != 2 or coords.shape[1] != 4:
            raise ValueError("coordinates must be (N, 4) (batch, x, y, z), "
                             f"got {tuple(coords.shape)}")
        if coords.dtype.is_floating_point:
            raise TypeError("coordinates must be integers (quantise points with voxelize)")
        coords = coords.long().contiguous()
        bounds = coord_bounds(coords)
        check_coord_range(bounds)
        if stride > 1 and bool((coords[:, 1:] % stride).any()):
            raise ValueError(f"coordinates at tensor stride {stride} must be multiples of it")
        keys = encode_keys(coords)
        sorted_keys, order = torch.sort(keys)
        if sorted_keys.numel() > 1 and bool((sorted_keys[1:] == sorted_keys[:-1]).any()):
            raise ValueError("duplicate coordinates; merge them first (voxelize, "
                             "coordinate_max_pool)")
        self._set(stride, coords, keys, sorted_keys, order, bounds)

    def _set(self, stride, coords, keys, sorted_keys, order, bounds) -> None:
        self._coords[stride], self._keys[stride] = coords, keys
        self._sorted[stride], self._bounds[stride] = (sorted_keys, order), bounds

    def lookup(self, stride: int, coords: torch.Tensor) -> torch.Tensor:
        """Row of each query coordinate in the set at ``stride``, -1 where absent."""
        sorted_keys, order = self._sorted[stride]
        c = coords.long()
        ok = ((c[:, 0] >= 0) & (c[:, 0] <= BATCH_MAX)
              & (c[:, 1:] >= COORD_MIN).all(1) & (c[:, 1:] <= COORD_MAX).all(1))
        q = encode_keys(torch.where(ok.unsqueeze(1), c, torch.zeros_like(c)))
        if sorted_keys.numel() == 0:
            return torch.full_like(q, -1)
        pos = torch.searchsorted(sorted_keys, q).clamp_(max=sorted_keys.numel() - 1)
        hit = ok & (sorted_keys[pos] == q)
        return torch.where(hit, order[pos], torch.full_like(q, -1))

    def downsample(self, stride: int, factor: int) -> int:
        """Make (once) the coordinates at ``stride * factor``: ``floor(c / S) * S``, unique, in
        key order, with the parent row of every finer row. Returns the new stride."""
        out = stride * factor
        if (stride, out) in self._parents:
            return out
        fine = self.coords(stride)
        s = torch.div(fine[:, 1:], out, rounding_mode="floor") * out
        parent_coords = torch.cat([fine[:, :1], s], dim=1)
        keys = encode_keys(parent_coords)
        if out in self._coords:
            parents = self.lookup(out, parent_coords)
            if bool((parents < 0).any()):
                raise ValueError(f"coordinates at stride {out} do not cover those at {stride}")
        else:
            uniq, parents = torch.unique(keys, sorted=True, return_inverse=True)
            coarse = decode_keys(uniq)
            order = torch.arange(uniq.numel(), device=uniq.device)
            bmax, cmin, cmax = self._bounds[stride]
            self._set(out, coarse, uniq, uniq, order, (bmax, cmin // out * out, cmax // out * out))
            self.stats["downsample_builds"] += 1
        self._parents[(stride, out)] = parents
        return out

    def parents(self, fine: int, coarse: int) -> torch.Tensor:
        """Row in the ``coarse`` set of each row of the ``fine`` set (built on demand)."""
        self.downsample(fine, coarse // fine)
        return self._parents[(fine, coarse)]

    # kernel maps -----------------------------------------------------------------------------
    def kernel_map(self, in_stride: int, out_stride: int, kernel_size: int,
                   dilation: int = 1) -> KernelMap:
        """Kernel map between the sets at ``in_stride`` and ``out_stride`` (built once).

        ``in == out``: submanifold (output = input coordinates). ``in < out``: strided
        (``out`` made by ``downsample`` if missing). ``in > out``: transposed; the strided map
        ``out -> in`` read backwards, so down- and up-sampling of a level share one map.
        """
        key = (in_stride, out_stride, kernel_size, dilation)
        if key in self._kernel_maps:
            self.stats["kernel_map_hits"] += 1
            return self._kernel_maps[key]
        if in_stride > out_stride:
            km = self.kernel_map(out_stride, in_stride, kernel_size, dilation).transposed()
            self._kernel_maps[key] = km
            return km
        if out_stride % in_stride:
            raise ValueError(f"out stride {out_stride} is not a multiple of in stride {in_stride}")
        factor = out_stride // in_stride
        if factor > 1:
            self.downsample(in_stride, factor)
        reach = dilation * in_stride * (kernel_size // 2 if kernel_size % 2 else kernel_size - 1)
        check_coord_range(self._bounds[out_stride], reach)
        if factor > 1 and kernel_size == factor and kernel_size % 2 == 0 and dilation == 1:
            km = build_child_map(self._coords[in_stride], self._parents[(in_stride, out_stride)],
                                 self._coords[out_stride], in_stride, kernel_size)
        else:
            offsets = kernel_offsets(kernel_size, in_stride, dilation,
                                     device=self._coords[in_stride].device)
            sorted_keys, order = self._sorted[in_stride]
            km = build_kernel_map(sorted_keys, order, self._keys[out_stride], offsets,
                                  submanifold=(factor == 1 and kernel_size % 2 == 1),
                                  in_coords=self._coords[in_stride],
                                  out_coords=self._coords[out_stride], step=in_stride)
        self.stats["kernel_map_builds"] += 1
        self._kernel_maps[key] = km
        return km


class SparseTensor:
    """Features ``feats`` (N, C) on coordinates ``coords`` (N, 4) at tensor ``stride``.

    Build one from integer coordinates (``SparseTensor(feats, coords)``) or from points
    (``voxelize``). Layers return tensors sharing ``manager``; ``replace(feats)`` makes a new
    tensor on the same coordinates (what feature-wise layers do).
    """

    __slots__ = ("feats", "stride", "manager")

    def __init__(self, feats: torch.Tensor, coords: torch.Tensor | None = None, stride: int = 1,
                 manager: CoordinateManager | None = None) -> None:
        if manager is None:
            if coords is None:
                raise ValueError("give coordinates or a manager holding them")
            manager = CoordinateManager()
        if coords is not None:
            manager.insert(stride, coords)
        n = manager.coords(stride).shape[0]
        if feats.dim() != 2 or feats.shape[0] != n:
            raise ValueError(f"feats must be ({n}, C), got {tuple(feats.shape)}")
        self.feats, self.stride, self.manager = feats, int(stride), manager

    @property
    def coords(self) -> torch.Tensor:
        return self.manager.coords(self.stride)

    @property
    def device(self) -> torch.device:
        return self.feats.device

    @property
    def num_channels(self) -> int:
        return int(self.feats.shape[1])

    def __len__(self) -> int:
        return int(self.feats.shape[0])

    def __repr__(self) -> str:
        return (f"SparseTensor(n={len(self)}, channels={self.num_channels}, stride={self.stride}, "
                f"dtype={self.feats.dtype}, device={self.device})")

    def replace(self, feats: torch.Tensor) -> "SparseTensor":
        return SparseTensor(feats, stride=self.stride, manager=self.manager)

    def same_coords(self, other: "SparseTensor") -> bool:
        if self.manager is other.manager and self.stride == other.stride:
            return True
        return self.coords.shape == other.coords.shape and torch.equal(self.coords, other.coords)

    def __add__(self, other):
        if isinstance(other, SparseTensor):
            if not self.same_coords(other):
                raise ValueError("adding sparse tensors on different coordinates")
            other = other.feats
        return self.replace(self.feats + other)

    def lookup(self, coords: torch.Tensor) -> torch.Tensor:
        """Row of each (b, x, y, z) query in this tensor, -1 where absent."""
        return self.manager.lookup(self.stride, coords)

    def to(self, device) -> "SparseTensor":
        """Copy to ``device`` (a new manager: kernel maps are per device)."""
        return SparseTensor(self.feats.to(device), self.coords.to(device), self.stride)

    def dense(self, origin, shape, batch_size: int | None = None) -> torch.Tensor:
        """(B, C, X, Y, Z) grid; cell ``i`` holds coordinate ``origin + i * stride``; empty
        cells are 0. ``origin`` (3,) in finest-voxel units, ``shape`` in cells."""
        c = self.coords
        b = int(c[:, 0].max()) + 1 if batch_size is None else batch_size
        org = torch.as_tensor(origin, dtype=torch.long, device=c.device)
        idx = torch.div(c[:, 1:] - org, self.stride, rounding_mode="floor")
        grid = self.feats.new_zeros((b, *shape, self.num_channels))
        grid[c[:, 0], idx[:, 0], idx[:, 1], idx[:, 2]] = self.feats
        return grid.permute(0, 4, 1, 2, 3)


def sparse_cat(*tensors: SparseTensor) -> SparseTensor:
    """Concatenate features (dim 1) of tensors on the same coordinates (UNet skips, the
    SP-Block's F_3D (+) F_3D^V)."""
    first = tensors[0]
    for t in tensors[1:]:
        if not first.same_coords(t):
            raise ValueError("sparse_cat needs tensors on the same coordinates")
    return first.replace(torch.cat([t.feats for t in tensors], dim=1))


@dataclass
class Voxelization:
    """``tensor``: one row per occupied voxel (features averaged over its points);
    ``inverse`` (P,): each point's voxel row; ``counts`` (N,): points per voxel."""

    tensor: SparseTensor
    inverse: torch.Tensor
    counts: torch.Tensor

    def to_points(self, voxel_values: torch.Tensor) -> torch.Tensor:
        """Carry per-voxel values (N, ...) back to the points (P, ...)."""
        return voxel_values[self.inverse]


def voxelize(xyz: torch.Tensor, voxel_size: float, feats: torch.Tensor | None = None,
             batch: torch.Tensor | None = None,
             manager: CoordinateManager | None = None) -> Voxelization:
    """Quantise points to voxels: coordinate ``floor(xyz / voxel_size)`` (metres -> voxels,
    origin at 0), features averaged per voxel (ones (P, 1) when ``feats`` is None), ``batch``
    (P,) item index (0 when None). Voxels come in key order (batch, x, y, z)."""
    p = xyz.shape[0]
    grid = torch.floor(xyz / voxel_size).long()
    b = (torch.zeros(p, dtype=torch.long, device=xyz.device) if batch is None
         else batch.long().to(xyz.device))
    coords = torch.cat([b.unsqueeze(1), grid], dim=1)
    check_coord_range(coord_bounds(coords))
    uniq, inverse = torch.unique(encode_keys(coords), sorted=True, return_inverse=True)
    counts = torch.bincount(inverse, minlength=uniq.numel())
    if feats is None:
        feats = torch.ones(p, 1, dtype=xyz.dtype if xyz.dtype.is_floating_point else torch.float32,
                           device=xyz.device)
    sums = feats.new_zeros((uniq.numel(), feats.shape[1])).index_add_(0, inverse, feats)
    mean = sums / counts.unsqueeze(1).to(feats.dtype)
    tensor = SparseTensor(mean, decode_keys(uniq), stride=1, manager=manager)
    return Voxelization(tensor, inverse, counts)
