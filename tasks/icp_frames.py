"""The frame pyramid of the ICP tracker: edge-preserving depth downsampling, vertex and normal maps,
and (for the photometric term) intensity and gradient images, per level.

Conventions: ``tasks.camera`` (pixel centres at integer coordinates, z-depth in metres, 0 =
invalid); map layouts as in ``tasks.icp_kernels``. A 2x2 halving keeps the pixel-centre
convention: output pixel u' covers input pixels 2u' and 2u' + 1, so fx' = fx / 2 and
cx' = (cx + 0.5) / 2 - 0.5.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

from tasks.icp_kernels import OPTS  # first: it points numba's cache into the project

import numpy as np  # noqa: E402
from numba import njit, prange  # noqa: E402

from tasks.camera import PinholeCamera  # noqa: E402


@dataclass
class PyramidLevel:
    """One level: intrinsics, vertex map V and normal map N (h, w, 3) float32, and for the
    photometric term the intensity I in [0, 1] and its central-difference gradients Gx, Gy."""

    fx: float
    fy: float
    cx: float
    cy: float
    V: Optional[np.ndarray]  # None until made only on a lazy finest level (build_pyramid's lazy_finest)
    N: Optional[np.ndarray]  # None until made (finest level, see FramePyramid)
    I: Optional[np.ndarray] = None
    Gx: Optional[np.ndarray] = None
    Gy: Optional[np.ndarray] = None


@dataclass
class FramePyramid:
    """A frame ready for registration: ``levels`` finest first; ``valid_share`` is the share of
    finest-level pixels with depth. The finest level's normals are made on demand
    (``with_finest_normals``): a frame needs them only once it becomes a keyframe, and they are
    the biggest part of building a pyramid."""

    levels: list[PyramidLevel]
    valid_share: float
    depth0: np.ndarray  # the finest level's depth
    edge_rel_diff: float
    planes: Optional[list] = None  # dominant planes (tasks.icp_structure.extract_planes), made on demand

    def with_finest_normals(self) -> "FramePyramid":
        lvl = self.levels[0]
        if lvl.N is None:
            if lvl.V is None:  # a lazy finest level (build_pyramid's lazy_finest)
                lvl.V = np.empty(self.depth0.shape + (3,), np.float32)
            lvl.N = np.empty_like(lvl.V)
            vertex_normal_maps(self.depth0, float(lvl.fx), float(lvl.fy), float(lvl.cx), float(lvl.cy),
                               self.edge_rel_diff, True, lvl.V, lvl.N)
        return self


def build_pyramid(
    color: Optional[np.ndarray],
    depth: np.ndarray,
    camera: PinholeCamera,
    num_levels: int,
    finest_downsample: int,
    depth_min_m: float,
    depth_max_m: float,
    edge_rel_diff: float,
    with_intensity: bool,
    lazy_finest: bool = False,
) -> FramePyramid:
    """The pyramid of one frame: ``finest_downsample`` 2x2 halvings from the input to the finest
    level, then ``num_levels`` levels in all. Depth outside [depth_min_m, depth_max_m] is ignored;
    non-finite depth counts as invalid. ``with_intensity`` needs ``color`` (uint8 RGB). With more
    than one level, the finest level's normals are left to ``with_finest_normals``; with
    ``lazy_finest`` (and more than one level, no intensity) its vertex map too (``V`` None: the
    keyframe-refinement mode of the tracker registers most frames without the finest level)."""
    camera.check_image(depth, "icp tracker depth")
    depth = np.ascontiguousarray(depth, dtype=np.float32)
    if not np.isfinite(depth.sum(dtype=np.float64)):
        depth = np.where(np.isfinite(depth), depth, 0).astype(np.float32)
    gray = None
    if with_intensity:
        import cv2

        if color is None:
            raise ValueError("icp tracker: the photometric term needs colour images")
        camera.check_image(color, "icp tracker colour")
        gray = cv2.cvtColor(np.ascontiguousarray(color), cv2.COLOR_RGB2GRAY).astype(np.float32) * (1.0 / 255.0)
    dmin, dmax, edge = float(depth_min_m), float(depth_max_m), float(edge_rel_diff)
    fx, fy, cx, cy = camera.fx, camera.fy, camera.cx, camera.cy
    d = depth
    depths, grays, cams = [], [], []
    if finest_downsample == 0:
        d = np.where((depth >= dmin) & (depth <= dmax), depth, 0).astype(np.float32)
        depths, grays, cams = [d], [gray], [(fx, fy, cx, cy)]
    for k in range(1, finest_downsample + num_levels):
        h, w = d.shape[0] // 2, d.shape[1] // 2
        out = np.empty((h, w), np.float32)
        downsample_depth(d, out, dmin, dmax, edge)
        d = out
        fx, fy, cx, cy = fx / 2, fy / 2, (cx + 0.5) / 2 - 0.5, (cy + 0.5) / 2 - 0.5
        if gray is not None:
            g = np.empty((h, w), np.float32)
            downsample_gray(gray, g)
            gray = g
        if k >= finest_downsample:
            depths.append(d)
            grays.append(gray)
            cams.append((fx, fy, cx, cy))
    levels = []
    for i, (d, g, (fx, fy, cx, cy)) in enumerate(zip(depths, grays, cams)):
        h, w = d.shape
        if i == 0 and lazy_finest and num_levels > 1 and g is None:
            levels.append(PyramidLevel(fx, fy, cx, cy, None, None))
            continue
        V = np.empty((h, w, 3), np.float32)
        normals = i > 0 or num_levels == 1
        N = np.empty((h, w, 3), np.float32) if normals else _NO_NORMALS
        vertex_normal_maps(d, float(fx), float(fy), float(cx), float(cy), edge, normals, V, N)
        lvl = PyramidLevel(fx, fy, cx, cy, V, N if normals else None)
        if g is not None:
            lvl.I, lvl.Gx, lvl.Gy = g, np.empty_like(g), np.empty_like(g)
            gradient_maps(g, lvl.Gx, lvl.Gy)
        levels.append(lvl)
    return FramePyramid(levels, float(np.count_nonzero(depths[0])) / depths[0].size, depths[0], edge)


_NO_NORMALS = np.zeros((1, 1, 3), np.float32)

# --------------------------------------------------------------------------- kernels
@njit(parallel=True, **OPTS)
def downsample_depth(depth, out, depth_min, depth_max, max_rel_diff):
    """2x2 block average of ``depth`` into ``out`` (H//2, W//2), edge-preserving.

    Of the valid samples of a block (``depth_min <= z <= depth_max``) only those within
    ``max_rel_diff * z_near`` of the nearest one are averaged, so a block across a depth edge keeps
    its front surface instead of a flying pixel between the two. With pixel centres at integer
    coordinates, output pixel u' covers input pixels 2u', 2u'+1: fx' = fx / 2, cx' = (cx + 0.5) / 2
    - 0.5.
    """
    h, w = out.shape
    for v in prange(h):
        for u in range(w):
            znear = 1e30
            for dv in range(2):
                for du in range(2):
                    z = depth[2 * v + dv, 2 * u + du]
                    if z >= depth_min and z <= depth_max and z < znear:
                        znear = z
            if znear > 1e29:
                out[v, u] = 0.0
                continue
            s = 0.0
            n = 0
            lim = znear * (1.0 + max_rel_diff)
            for dv in range(2):
                for du in range(2):
                    z = depth[2 * v + dv, 2 * u + du]
                    if z >= depth_min and z <= lim:
                        s += z
                        n += 1
            out[v, u] = s / n



@njit(parallel=True, **OPTS)
def downsample_gray(gray, out):
    """2x2 block mean of a float32 intensity image into ``out`` (H//2, W//2)."""
    h, w = out.shape
    for v in prange(h):
        for u in range(w):
            a = gray[2 * v, 2 * u] + gray[2 * v, 2 * u + 1]
            out[v, u] = 0.25 * (a + gray[2 * v + 1, 2 * u] + gray[2 * v + 1, 2 * u + 1])



@njit(parallel=True, **OPTS)
def gradient_maps(gray, gx, gy):
    """Central-difference intensity gradients per pixel (0 on the border)."""
    h, w = gray.shape
    for v in prange(h):
        for u in range(w):
            if u == 0 or v == 0 or u == w - 1 or v == h - 1:
                gx[v, u] = 0.0
                gy[v, u] = 0.0
            else:
                gx[v, u] = 0.5 * (gray[v, u + 1] - gray[v, u - 1])
                gy[v, u] = 0.5 * (gray[v + 1, u] - gray[v - 1, u])



@njit(parallel=True, **OPTS)
def vertex_normal_maps(depth, fx, fy, cx, cy, max_rel_jump, with_normals, V, N):
    """Back-projected points ``V`` and (``with_normals``) camera-facing unit normals ``N`` of a
    depth image; without normals, ``N`` is not touched.

    Normals are the cross product of central differences; a pixel whose four neighbours are not
    all valid, or differ from it in depth by more than ``max_rel_jump * z``, gets no normal (a
    normal across a depth edge would point sideways and attract wrong correspondences).
    """
    h, w = depth.shape
    ifx, ify = 1.0 / fx, 1.0 / fy
    for v in prange(h):
        yv = (v - cy) * ify
        for u in range(w):
            z = depth[v, u]
            V[v, u, 0] = (u - cx) * ifx * z
            V[v, u, 1] = yv * z
            V[v, u, 2] = z
        if not with_normals:
            continue
        for u in range(w):
            N[v, u, 0] = 0.0
            N[v, u, 1] = 0.0
            N[v, u, 2] = 0.0
        if v == 0 or v == h - 1:
            continue
        yu = (v - 1 - cy) * ify
        yd = (v + 1 - cy) * ify
        for u in range(1, w - 1):
            z = depth[v, u]
            if z <= 0.0:
                continue
            zl = depth[v, u - 1]
            zr = depth[v, u + 1]
            zu = depth[v - 1, u]
            zd = depth[v + 1, u]
            lim = max_rel_jump * z
            if zl <= 0.0 or zr <= 0.0 or zu <= 0.0 or zd <= 0.0:
                continue
            if abs(zl - z) > lim or abs(zr - z) > lim or abs(zu - z) > lim or abs(zd - z) > lim:
                continue
            # neighbours back-projected here (rows v - 1 and v + 1 may belong to another thread)
            xu = (u - cx) * ifx
            ax = (xu + ifx) * zr - (xu - ifx) * zl
            ay = yv * (zr - zl)
            az = zr - zl
            bx = xu * (zd - zu)
            by = yd * zd - yu * zu
            bz = zd - zu
            # n = b x a faces the camera (-z for a fronto-parallel plane)
            nx = by * az - bz * ay
            ny = bz * ax - bx * az
            nz = bx * ay - by * ax
            nn = np.sqrt(nx * nx + ny * ny + nz * nz)
            if nn <= 0.0:
                continue
            if (nx * xu + ny * yv + nz) > 0.0:  # n . V > 0 (V = z (xu, yv, 1), z > 0)
                nn = -nn
            inn = 1.0 / nn
            N[v, u, 0] = nx * inn
            N[v, u, 1] = ny * inn
            N[v, u, 2] = nz * inn
