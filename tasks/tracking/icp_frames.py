"""The frame pyramid of the ICP tracker: edge-preserving depth downsampling, vertex and normal maps,
and (for the photometric term) intensity and gradient images, per level.

Conventions: ``tasks.geometry.camera`` (pixel centres at integer coordinates, z-depth in metres, 0 =
invalid); map layouts as in ``tasks.tracking.icp_kernels``. A 2x2 halving keeps the pixel-centre
convention: output pixel u' covers input pixels 2u' and 2u' + 1, so fx' = fx / 2 and
cx' = (cx + 0.5) / 2 - 0.5.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

from tasks.tracking.icp_kernels import OPTS, PAR_OPTS  # first: it points numba's cache into the project

import numpy as np  # noqa: E402
from numba import njit, prange  # noqa: E402

from tasks.geometry.camera import PinholeCamera  # noqa: E402


@dataclass
class PyramidLevel:
    """One level: intrinsics, vertex map V and normal map N (h, w, 3) float32, and for the
    photometric term the intensity I in [0, 1] and its central-difference gradients Gx, Gy.
    ``depth`` is the level's depth (h, w) float32. V and N may be None until made
    (``FramePyramid.level_maps``)."""

    fx: float
    fy: float
    cx: float
    cy: float
    V: Optional[np.ndarray]
    N: Optional[np.ndarray]
    I: Optional[np.ndarray] = None
    Gx: Optional[np.ndarray] = None
    Gy: Optional[np.ndarray] = None
    depth: Optional[np.ndarray] = None
    mean_z: float = -1.0  # of the valid depth, once asked for (FramePyramid.mean_depth)


@dataclass
class FramePyramid:
    """A frame ready for registration: ``levels`` finest first; ``valid_share`` is the share of
    finest-level pixels with depth. The finest level's maps are made on demand (``level_maps``,
    ``with_finest_normals``): its normals are the biggest part of building a pyramid, and a frame
    needs them only once it becomes a reference (a keyframe, or the previous frame in the
    tracker's fallback); in the keyframe-refinement mode an ordinary frame needs no finest
    vertex map either."""

    levels: list[PyramidLevel]
    valid_share: float
    depth0: Optional[np.ndarray]  # the finest level's depth
    edge_rel_diff: float
    planes: Optional[list] = None  # dominant planes (tasks.tracking.icp_structure.extract_planes), made on demand

    def level_maps(self, li: int) -> PyramidLevel:
        """Level ``li`` with its vertex and normal maps (made now if they were left for later)."""
        lvl = self.levels[li]
        if lvl.N is None:
            if lvl.V is None:
                lvl.V = np.empty(lvl.depth.shape + (3,), np.float32)
            lvl.N = np.empty_like(lvl.V)
            vertex_normal_maps(lvl.depth, float(lvl.fx), float(lvl.fy), float(lvl.cx), float(lvl.cy),
                               self.edge_rel_diff, True, lvl.V, lvl.N)
        return lvl

    def mean_depth(self, li: int) -> float:
        """Mean valid depth of level ``li`` (0 when it has none), metres."""
        lvl = self.levels[li]
        if lvl.mean_z < 0:
            lvl.mean_z = float(_mean_positive(lvl.depth))
        return lvl.mean_z

    def with_finest_normals(self) -> "FramePyramid":
        """The pyramid with every map made (those left for later are the finest levels')."""
        for li, lvl in enumerate(self.levels):
            if lvl is not None and lvl.N is None:
                self.level_maps(li)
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
    than one level, the finest level's normals are left to ``level_maps``; with ``lazy_finest``
    (and more than one level, no intensity) its vertex map too (the keyframe-refinement mode of
    the tracker registers most frames without the finest level)."""
    camera.check_image(depth, "icp tracker depth")
    depth = np.ascontiguousarray(depth, dtype=np.float32)
    gray = None
    if with_intensity:
        import cv2

        if color is None:
            raise ValueError("icp tracker: the photometric term needs colour images")
        camera.check_image(color, "icp tracker colour")
        gray = cv2.cvtColor(np.ascontiguousarray(color), cv2.COLOR_RGB2GRAY).astype(np.float32) * (1.0 / 255.0)
    edge = float(edge_rel_diff)
    levels, valid = _depth_levels(depth, camera, num_levels, finest_downsample, float(depth_min_m),
                                  float(depth_max_m), edge)
    if gray is not None:
        for lvl, g in zip(levels, _gray_levels(gray, finest_downsample, num_levels)):
            lvl.I, lvl.Gx, lvl.Gy = g, np.empty_like(g), np.empty_like(g)
            gradient_maps(g, lvl.Gx, lvl.Gy)
    lazy = lazy_finest and num_levels > 1 and gray is None
    for i, lvl in enumerate(levels):
        if i == 0 and lazy:
            continue  # V and N made by level_maps, for keyframes only
        V = np.empty(lvl.depth.shape + (3,), np.float32)
        # Without normals the kernel does not touch N. Level 0's normals are left for later
        # (registration gates level 0 with level 1's normals). Level 1's are needed: gating it with
        # level 2's instead saved 0.2 ms per frame but made ATE worse (tests/tracking/test_icp_tracker.py's
        # refine_keyframes test: 1.06 against 0.95 mm; fast room 0.76 against 0.74 mm).
        normals = num_levels == 1 or i > 0
        N = np.empty_like(V) if normals else _NO_NORMALS
        vertex_normal_maps(lvl.depth, float(lvl.fx), float(lvl.fy), float(lvl.cx), float(lvl.cy), edge, normals, V, N)
        lvl.V, lvl.N = V, (N if normals else None)
    d0 = levels[0].depth
    return FramePyramid(levels, valid / d0.size, d0, edge)


def _depth_levels(depth, camera, num_levels, finest_downsample, dmin, dmax, edge):
    """(levels finest first with their depth and intrinsics, valid pixels of the finest level)."""
    fx, fy, cx, cy = camera.fx, camera.fy, camera.cx, camera.cy
    levels, valid = [], 0
    d = depth
    if finest_downsample == 0:
        d = np.where((depth >= dmin) & (depth <= dmax), depth, 0).astype(np.float32)  # NaN compares False
        levels.append(PyramidLevel(fx, fy, cx, cy, None, None, depth=d))
        valid = int(np.count_nonzero(d))
    for k in range(1, finest_downsample + num_levels):
        out = np.empty((d.shape[0] // 2, d.shape[1] // 2), np.float32)
        n, _ = downsample_depth(d, out, dmin, dmax, edge)
        d = out
        fx, fy, cx, cy = fx / 2, fy / 2, (cx + 0.5) / 2 - 0.5, (cy + 0.5) / 2 - 0.5
        if k >= finest_downsample:
            if k == finest_downsample:
                valid = n
            levels.append(PyramidLevel(fx, fy, cx, cy, None, None, depth=d))
    return levels, valid


def _gray_levels(gray, finest_downsample, num_levels):
    out = [gray] if finest_downsample == 0 else []
    for k in range(1, finest_downsample + num_levels):
        g = np.empty((gray.shape[0] // 2, gray.shape[1] // 2), np.float32)
        downsample_gray(gray, g)
        gray = g
        if k >= finest_downsample:
            out.append(g)
    return out


_NO_NORMALS = np.zeros((1, 1, 3), np.float32)

# --------------------------------------------------------------------------- kernels
@njit(parallel=True, cache=True, nogil=True)  # no fastmath: NaN and inf input depth must compare as invalid
def downsample_depth(depth, out, depth_min, depth_max, max_rel_diff):
    """2x2 block average of ``depth`` into ``out`` (H//2, W//2), edge-preserving; returns the
    number of valid (nonzero) output pixels (and a number to ignore, see the end).

    Of the valid samples of a block (``depth_min <= z <= depth_max``; NaN and inf are not) only
    those within ``max_rel_diff * z_near`` of the nearest one are averaged, so a block across a
    depth edge keeps its front surface instead of a flying pixel between the two. With pixel
    centres at integer coordinates, output pixel u' covers input pixels 2u', 2u'+1: fx' = fx / 2,
    cx' = (cx + 0.5) / 2 - 0.5.
    """
    h, w = out.shape
    H, W = depth.shape
    touched = np.zeros(h, np.float32)
    for v in prange(h):
        # Read ahead: one load per cache line of the input rows 4 output rows further on. A new
        # frame is not in the cache, and these independent loads overlap their memory latency,
        # which the averaging loop alone leaves exposed: 640x480, 0.46 -> 0.27 ms per frame.
        t = np.float32(0.0)
        ra = min(2 * v + 8, H - 2)
        for u in range(0, W, 16):
            t += depth[ra, u] + depth[ra + 1, u]
        touched[v] = t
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
    return _count_positive(out), touched.sum()  # the sum keeps the compiler from dropping the reads ahead


@njit(cache=True, nogil=True)
def _count_positive(a):
    """Pixels of a 2-D image above 0, in a loop of its own: counted inside the averaging loop,
    the count made that loop 1.4x slower."""
    n = 0
    for v in range(a.shape[0]):
        for u in range(a.shape[1]):
            n += a[v, u] > 0.0
    return n


@njit(cache=True, nogil=True)
def _mean_positive(a):
    """Mean of the values of a 2-D depth image above 0 (0 when there are none); the others are 0
    (a pyramid level), so the plain sum is the sum of the valid ones: no branch in the loop."""
    s = 0.0
    n = 0
    for v in range(a.shape[0]):
        for u in range(a.shape[1]):
            s += a[v, u]
            n += a[v, u] > 0.0
    return s / n if n > 0 else 0.0


@njit(parallel=True, **PAR_OPTS)
def downsample_gray(gray, out):
    """2x2 block mean of a float32 intensity image into ``out`` (H//2, W//2)."""
    h, w = out.shape
    for v in prange(h):
        for u in range(w):
            a = gray[2 * v, 2 * u] + gray[2 * v, 2 * u + 1]
            out[v, u] = 0.25 * (a + gray[2 * v + 1, 2 * u] + gray[2 * v + 1, 2 * u + 1])



@njit(parallel=True, **PAR_OPTS)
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



@njit(parallel=True, **PAR_OPTS)
def vertex_normal_maps(depth, fx, fy, cx, cy, max_rel_jump, with_normals, V, N):
    """Back-projected points ``V`` and (``with_normals``) camera-facing unit normals ``N`` of a
    depth image; without normals, ``N`` is not touched.

    Normals are the cross product of central differences; a pixel whose four neighbours are not
    all valid, or differ from it in depth by more than ``max_rel_jump * z``, gets no normal (a
    normal across a depth edge would point sideways and attract wrong correspondences).
    Arithmetic in float32, like the maps: 1.4x faster than in float64, and the normals differ by
    < 1e-5 (points by 1 ulp).
    """
    h, w = depth.shape
    f0, f1 = np.float32(0.0), np.float32(1.0)
    ifx, ify = np.float32(1.0 / fx), np.float32(1.0 / fy)
    cx, cy, rel = np.float32(cx), np.float32(cy), np.float32(max_rel_jump)
    for v in prange(h):
        yv = (np.float32(v) - cy) * ify
        for u in range(w):
            z = depth[v, u]
            V[v, u, 0] = (np.float32(u) - cx) * ifx * z
            V[v, u, 1] = yv * z
            V[v, u, 2] = z
        if not with_normals:
            continue
        for u in range(w):
            N[v, u, 0] = f0
            N[v, u, 1] = f0
            N[v, u, 2] = f0
        if v == 0 or v == h - 1:
            continue
        yu = (np.float32(v - 1) - cy) * ify
        yd = (np.float32(v + 1) - cy) * ify
        for u in range(1, w - 1):
            z = depth[v, u]
            if z <= f0:
                continue
            zl = depth[v, u - 1]
            zr = depth[v, u + 1]
            zu = depth[v - 1, u]
            zd = depth[v + 1, u]
            lim = rel * z
            if zl <= f0 or zr <= f0 or zu <= f0 or zd <= f0:
                continue
            if abs(zl - z) > lim or abs(zr - z) > lim or abs(zu - z) > lim or abs(zd - z) > lim:
                continue
            # neighbours back-projected here (rows v - 1 and v + 1 may belong to another thread)
            xu = (np.float32(u) - cx) * ifx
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
            if nn <= f0:
                continue
            if (nx * xu + ny * yv + nz) > f0:  # n . V > 0 (V = z (xu, yv, 1), z > 0)
                nn = -nn
            inn = f1 / nn
            N[v, u, 0] = nx * inn
            N[v, u, 1] = ny * inn
            N[v, u, 2] = nz * inn
