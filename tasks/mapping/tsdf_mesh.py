"""TSDF mesh step: incremental TSDF fusion on the CPU (Open3D ``VoxelBlockGrid``) + marching cubes.

Frames are fused one at a time with their final poses (camera-to-world), so memory is bounded by
the hash map, not the sequence length; ``TSDFVolume`` is the incremental form (fused beside the
tracker by ``tasks.mapping.live_fusion``), ``fuse_tsdf`` the step function after tracking. ``block_count`` is only the initial hash-map size: the CPU
map grows by itself, and DESIGN.md measured that a large pre-allocation costs memory (20000 blocks
at 1 cm: 1.9 GB RSS) for the same mesh as 400-2000 blocks.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable, Iterable, Optional

import numpy as np

from tasks.geometry.camera import PinholeCamera

VERSION = "2"  # 2: depth fused as uint16 millimetres with uint8 colour (Open3D's cheaper input pair)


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


class TSDFVolume:
    """An incremental TSDF volume: ``integrate`` one frame at a time (from any thread; Open3D
    releases the GIL inside), ``extract_mesh`` at the end or on demand."""

    def __init__(self, camera: PinholeCamera, params: TSDFParams = TSDFParams()):
        import open3d as o3d

        if params.voxel_size <= 0:
            raise ValueError(f"tsdf.voxel_size must be positive, got {params.voxel_size}")
        self.params, self.camera = params, camera
        self._o3d = o3d
        self.vbg = o3d.t.geometry.VoxelBlockGrid(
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
        self.K = o3d.core.Tensor(camera.K + np.array([[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]]))
        # Open3D takes (float depth, float colour) or (uint16 depth, uint8 colour). The second is
        # cheaper inside Open3D (13.9 vs 18.6 ms of CPU per 640x480 frame at 2 cm, benchmarks/
        # mapping.py) and needs no colour conversion; depth becomes millimetres (rounding: 0.5 mm
        # at most, a fortieth of a 2 cm voxel), converted in reused buffers.
        self._depth_mm = np.empty((camera.height, camera.width), np.uint16)
        self.num_integrated = 0
        self.integrate_seconds = 0.0

    def integrate(self, pose: np.ndarray, color: np.ndarray, depth: np.ndarray) -> bool:
        """Fuse one frame (pose camera-to-world); False (nothing done) when the pose is not finite."""
        if not np.all(np.isfinite(pose)):
            return False
        o3d, p = self._o3d, self.params
        t0 = time.perf_counter()
        # np.float64 / np.float32 (native byte order): Open3D rejects Zarr's explicit '<d' buffers.
        extrinsic = o3d.core.Tensor(np.ascontiguousarray(np.linalg.inv(pose), dtype=np.float64))  # world -> camera
        depth_to_mm(np.asarray(depth, dtype=np.float32), self._depth_mm)
        depth_img = o3d.t.geometry.Image(self._depth_mm)
        color_img = o3d.t.geometry.Image(np.ascontiguousarray(color, dtype=np.uint8))
        blocks = self.vbg.compute_unique_block_coordinates(depth_img, self.K, extrinsic, 1000.0, p.depth_max, p.trunc_voxels)
        self.vbg.integrate(blocks, depth_img, color_img, self.K, self.K, extrinsic, 1000.0, p.depth_max, p.trunc_voxels)
        self.integrate_seconds += time.perf_counter() - t0
        self.num_integrated += 1
        return True

    def extract_mesh(self) -> Mesh:
        if self.num_integrated == 0:
            raise ValueError("tsdf: no frame has a pose: nothing to fuse")
        tm = self.vbg.extract_triangle_mesh(weight_threshold=float(self.params.weight_threshold))
        legacy = tm.to_legacy()
        legacy.compute_vertex_normals()
        v = np.asarray(legacy.vertices, dtype=np.float32)
        return Mesh(
            vertices=v,
            faces=np.asarray(legacy.triangles, dtype=np.int32),
            colors=(np.clip(np.asarray(legacy.vertex_colors), 0, 1) * 255 + 0.5).astype(np.uint8)
            if legacy.has_vertex_colors()
            else np.zeros((len(v), 3), np.uint8),
            normals=np.asarray(legacy.vertex_normals, dtype=np.float32),
        )


def depth_to_mm(depth: np.ndarray, out: np.ndarray) -> None:
    """``out`` (uint16) = depth (float32 metres) in millimetres, rounded half to even, clipped to
    [0, 65535]; NaN and negative depth become 0 (no measurement). One compiled pass that releases
    the GIL, where the numpy form took four passes (a thread beside the tracker,
    ``runner.live_mapping=thread``, gets the GIL back sooner); bit-identical to it (test)."""
    if depth.shape != out.shape:
        raise ValueError(f"tsdf: depth image is {depth.shape[1]}x{depth.shape[0]}, the camera {out.shape[1]}x{out.shape[0]}")
    from tasks.geometry.depth_kernels import depth_to_mm as kernel

    kernel(depth, out)


def fuse_tsdf(
    frames: Iterable[tuple[np.ndarray, np.ndarray, np.ndarray]],
    camera: PinholeCamera,
    params: TSDFParams = TSDFParams(),
    progress: Optional[Callable[[int], None]] = None,
    prefetch: int = 4,
) -> FusionResult:
    """Fuse ``frames`` = iterable of (pose camera-to-world 4x4, color uint8, depth float32 m) and mesh.

    Frames whose pose is not finite are skipped (counted by the caller). ``frames`` is read
    ``prefetch`` frames ahead in a background thread (``tasks.geometry.frames.prefetch``; 0 = in this thread).
    """
    from tasks.geometry.frames import prefetch as read_ahead

    volume = TSDFVolume(camera, params)
    for pose, color, depth in read_ahead(frames, prefetch):
        if progress:
            progress(1)
        volume.integrate(pose, color, depth)
    t0 = time.perf_counter()
    mesh = volume.extract_mesh()
    return FusionResult(mesh, volume.num_integrated, volume.integrate_seconds, time.perf_counter() - t0)
