"""TSDF mesh step: incremental TSDF fusion on the CPU (Open3D ``VoxelBlockGrid``) + marching cubes.

Frames are fused one at a time with their final poses (camera-to-world), so memory is bounded by
the hash map, not the sequence length. ``block_count`` is only the initial hash-map size: the CPU
map grows by itself, and DESIGN.md measured that a large pre-allocation costs memory (20000 blocks
at 1 cm: 1.9 GB RSS) for the same mesh as 400-2000 blocks.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable, Iterable, Optional

import numpy as np

from tasks.camera import PinholeCamera

VERSION = "1"


@dataclass(frozen=True)
class TSDFParams:
    voxel_size: float = 0.02
    trunc_voxels: float = 4.0  # truncation distance in voxels (sdf_trunc = trunc_voxels * voxel_size)
    depth_max: float = 4.0
    block_resolution: int = 8
    block_count: int = 2000
    weight_threshold: float = 1.0  # marching cubes only where a voxel was seen at least this often


@dataclass
class Mesh:
    """A triangle mesh in world coordinates (metres): vertices (V, 3) float32, faces (F, 3) int32,
    vertex colours (V, 3) uint8, vertex normals (V, 3) float32."""

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray
    normals: np.ndarray


@dataclass
class FusionResult:
    mesh: Mesh
    num_integrated: int
    integrate_seconds: float
    extract_seconds: float


def fuse_tsdf(
    frames: Iterable[tuple[np.ndarray, np.ndarray, np.ndarray]],
    camera: PinholeCamera,
    params: TSDFParams = TSDFParams(),
    progress: Optional[Callable[[int], None]] = None,
) -> FusionResult:
    """Fuse ``frames`` = iterable of (pose camera-to-world 4x4, color uint8, depth float32 m) and mesh.

    Frames whose pose is not finite are skipped (counted by the caller).
    """
    import open3d as o3d

    if params.voxel_size <= 0:
        raise ValueError(f"tsdf.voxel_size must be positive, got {params.voxel_size}")
    vbg = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight", "color"),
        attr_dtypes=(o3d.core.float32, o3d.core.float32, o3d.core.float32),
        attr_channels=((1), (1), (3)),
        voxel_size=float(params.voxel_size),
        block_resolution=int(params.block_resolution),
        block_count=int(params.block_count),
        device=o3d.core.Device("CPU:0"),
    )
    # VoxelBlockGrid.integrate reads the depth pixel at int(u) (truncation), i.e. it puts pixel
    # centres at u + 0.5. Shifting cx, cy by +0.5 makes its lookup round(u) in semrecon's
    # integer-centre convention. Measured (box room + sphere, exact depth, 2 cm voxels): mean
    # surface error 0.12 voxel without the shift, 0.06 voxel with it.
    K = o3d.core.Tensor(camera.K + np.array([[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]]))
    n, t_integrate = 0, 0.0
    for pose, color, depth in frames:
        if progress:
            progress(1)
        if not np.all(np.isfinite(pose)):
            continue
        t0 = time.perf_counter()
        # np.float64 / np.float32 (native byte order): Open3D rejects Zarr's explicit '<d' buffers.
        extrinsic = o3d.core.Tensor(np.ascontiguousarray(np.linalg.inv(pose), dtype=np.float64))  # world -> camera
        depth_img = o3d.t.geometry.Image(np.ascontiguousarray(depth, dtype=np.float32))
        color_img = o3d.t.geometry.Image(np.ascontiguousarray(color.astype(np.float32) / 255.0))
        blocks = vbg.compute_unique_block_coordinates(depth_img, K, extrinsic, 1.0, params.depth_max, params.trunc_voxels)
        vbg.integrate(blocks, depth_img, color_img, K, K, extrinsic, 1.0, params.depth_max, params.trunc_voxels)
        t_integrate += time.perf_counter() - t0
        n += 1
    if n == 0:
        raise ValueError("tsdf: no frame has a pose: nothing to fuse")
    t0 = time.perf_counter()
    tm = vbg.extract_triangle_mesh(weight_threshold=float(params.weight_threshold))
    legacy = tm.to_legacy()
    legacy.compute_vertex_normals()
    v = np.asarray(legacy.vertices, dtype=np.float32)
    mesh = Mesh(
        vertices=v,
        faces=np.asarray(legacy.triangles, dtype=np.int32),
        colors=(np.clip(np.asarray(legacy.vertex_colors), 0, 1) * 255 + 0.5).astype(np.uint8)
        if legacy.has_vertex_colors()
        else np.zeros((len(v), 3), np.uint8),
        normals=np.asarray(legacy.vertex_normals, dtype=np.float32),
    )
    return FusionResult(mesh, n, t_integrate, time.perf_counter() - t0)
