"""Geometric depth segmentation R_d (paper section IV-A) and the filtered map R* = R_rgb . R_d.

The paper segments every depth map "according to the normal edge analysis" of Tateno et al. 2015
(Real-time and scalable incremental segmentation on dense SLAM) and keeps only the RGB instance
pixels that a geometric segment covers. Per frame, as Tateno et al. do:

1. vertex map ``v`` (camera frame, metres) and unit normals ``n`` from the depth image
   (:func:`normals_from_depth`), oriented towards the camera;
2. a pixel ``i`` is an *edge* when, for one of its 8 neighbours ``k`` at ``neighbour_px`` pixels,
   with ``d = (v_k - v_i) . n_i`` (> 0: v_k lies in front of i's tangent plane),
   * the depth is discontinuous: ``|d| > jump_abs_m + jump_k * z_i^2`` (Tateno's distance term:
     point-to-plane, so a slanted floor is no jump; z^2 as in the Kinect noise model), except
     when the pair is convex, i.e. v_i also lies behind k's tangent plane. That exception is
     ours: without it a box edge whose far face is seen at a grazing angle splits the box, while
     an occlusion is still found (the occluded point sees the occluder in front of its plane);
   * or the surface is concave there (Tateno's concavity term): ``d > concave_margin_px * z_i /
     fx`` and ``n_i . n_k < cos(concave_angle_deg)``.
   Convex edges (the neighbour behind the tangent plane: box edges, a ridge, a sphere) are never
   boundaries, so a convex object stays one segment, as in Tateno et al.; concave creases (floor
   and wall, box and floor, the seat and back of a chair) are. Pixels with invalid depth or no
   normal are edges too;
3. 4-connected components of the non-edge pixels (``cv2.connectedComponentsWithStats``);
   components smaller than ``min_segment_px`` are dropped.

Segment ids are int32, 1..N in image scan order; 0 = no segment (invalid depth, edge pixels,
small components). Edge bands are therefore 0 in R_d: that is what removes the RGB masks'
boundary noise in R* (the paper keeps "only union regions of those two maps").

Numba kernels (``cache=True``; where the cache lives: ``tasks/__init__.py``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numba
import numpy as np

from tasks.geometry.camera import PinholeCamera

VERSION = "1"


@dataclass(frozen=True)
class GeometricSegParams:
    """Thresholds of the geometric segmentation. Distances in metres, depths z in metres.

    Pixel counts (``min_segment_px``) are full-resolution pixels; pixel offsets
    (``normal_step_px``, ``neighbour_px``, ``normal_smoothing_px``) are pixels of the working
    image, i.e. after ``downsample``.
    """

    # Depth continuity threshold (metres) at depth z: jump_abs_m + jump_k * z^2. Used for the
    # point-to-plane edge test and, in inverse depth, to tell a surface from a jump when choosing
    # the differences of the normals. Defaults: 1.0 cm at 1 m, 3.0 cm at 2 m, 5.9 cm at 3 m
    # (about 3 sigma of Kinect noise 0.0019 z^2 plus a floor for quantisation).
    jump_abs_m: float = 0.005
    jump_k: float = 0.006  # 1/m
    # Concave boundary: neighbour in front of the tangent plane by more than this many pixel
    # footprints (z / fx metres; 0.1 = 1 mm at 2.5 m with fx = 262.5) ... Tateno uses 0; a little
    # keeps float noise off creases whose normals are blended (convex ones included).
    concave_margin_px: float = 0.1
    # ... and normals differing by more than this angle (degrees). Tateno: 1 - n_i . n_k > tau_c.
    concave_angle_deg: float = 20.0
    # Offset (pixels) of the 8 neighbours compared with each pixel.
    neighbour_px: int = 2
    # Half baseline (pixels) of the central differences of the normals; larger = less noise.
    normal_step_px: int = 2
    # Box-filter radius (pixels) applied to the normals before the edge test; 0 = none. 3, as
    # conf/masks/default.yaml runs it: with 0 only ~11 % of the pixels survive on Kinect-like depth.
    normal_smoothing_px: int = 3
    # Components smaller than this (full-resolution pixels) are dropped (id 0).
    min_segment_px: int = 200
    # Work on every downsample-th pixel (1 = full resolution); ids are upsampled (nearest).
    downsample: int = 1
    # Depths outside [min_depth_m, max_depth_m] are invalid; max_depth_m <= 0 = no upper limit.
    min_depth_m: float = 0.1
    max_depth_m: float = 0.0

    def __post_init__(self) -> None:
        for name in ("neighbour_px", "normal_step_px", "downsample"):
            if getattr(self, name) < 1:
                raise ValueError(f"GeometricSegParams.{name} must be >= 1, got {getattr(self, name)}")
        if self.normal_smoothing_px < 0 or self.min_segment_px < 0:
            raise ValueError("normal_smoothing_px and min_segment_px must be >= 0")
        if self.jump_abs_m < 0 or self.jump_k < 0 or not 0 < self.concave_angle_deg < 180:
            raise ValueError("jump thresholds must be >= 0 and concave_angle_deg in (0, 180)")


# ---------------------------------------------------------------------------------------------
# numba kernels: z (H, W) float32 with 0 = invalid; rx[u] = (u - cx) / fx, ry[v] = (v - cy) / fy.
# Written as flat loops: the tangents in a helper returning a tuple made the normals kernel 8x
# slower (28 ms vs 3.5 ms at 640x480).


@numba.njit(cache=True, error_model="numpy")
def _normals_kernel(z, rx, ry, s, jump_abs, jump_k, out):
    H, W = z.shape
    t = np.empty((2, 3))  # the tangents along u and v
    for v in range(H):
        for u in range(W):
            out[v, u, 0] = np.nan
            out[v, u, 1] = np.nan
            out[v, u, 2] = np.nan
            zc = np.float64(z[v, u])
            if zc <= 0.0:
                continue
            tau = jump_abs + jump_k * zc * zc
            ok = True
            for a in range(2):
                vf, uf, vb, ub = v + a * s, u + (1 - a) * s, v - a * s, u - (1 - a) * s
                zf = np.float64(z[vf, uf]) if (vf < H and uf < W) else 0.0
                zb = np.float64(z[vb, ub]) if (vb >= 0 and ub >= 0) else 0.0
                # Central difference on a smooth surface, else the flatter side. 1/z is linear
                # in pixels on a plane, so its second difference (scaled back to metres:
                # |1/zf - 2/zc + 1/zb| zc^2) tells a smooth surface from a jump or a crease at
                # any slant. The flatter side is the one whose second difference next to the
                # pixel (1/z at u, u+1, u+2) is smaller: at a crease or a jump it is the
                # pixel's own surface (the side with the smaller jump is not, at a crease).
                if zf > 0.0 and zb > 0.0 and abs(zc * (zb + zf) - 2.0 * zf * zb) * zc > tau * zf * zb:
                    cf = cb = np.inf
                    v1, u1, v2, u2 = v + a, u + 1 - a, v + 2 * a, u + 2 * (1 - a)
                    if v2 < H and u2 < W and z[v1, u1] > 0.0 and z[v2, u2] > 0.0:
                        cf = abs(1.0 / zc - 2.0 / z[v1, u1] + 1.0 / z[v2, u2])
                    v1, u1, v2, u2 = v - a, u - 1 + a, v - 2 * a, u - 2 * (1 - a)
                    if v2 >= 0 and u2 >= 0 and z[v1, u1] > 0.0 and z[v2, u2] > 0.0:
                        cb = abs(1.0 / zc - 2.0 / z[v1, u1] + 1.0 / z[v2, u2])
                    if cf < cb or (cf == cb and abs(zf - zc) < abs(zc - zb)):
                        zb = 0.0
                    else:
                        zf = 0.0
                if zf > 0.0 and zb > 0.0:
                    t[a, 0], t[a, 1], t[a, 2] = rx[uf] * zf - rx[ub] * zb, ry[vf] * zf - ry[vb] * zb, zf - zb
                elif zf > 0.0:
                    t[a, 0], t[a, 1], t[a, 2] = rx[uf] * zf - rx[u] * zc, ry[vf] * zf - ry[v] * zc, zf - zc
                elif zb > 0.0:
                    t[a, 0], t[a, 1], t[a, 2] = rx[u] * zc - rx[ub] * zb, ry[v] * zc - ry[vb] * zb, zc - zb
                else:
                    ok = False
            if not ok:
                continue
            ax, ay, az, bx, by, bz = t[0, 0], t[0, 1], t[0, 2], t[1, 0], t[1, 1], t[1, 2]
            nx, ny, nz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
            norm = math.sqrt(nx * nx + ny * ny + nz * nz)
            if norm == 0.0:
                continue
            if nx * rx[u] + ny * ry[v] + nz > 0.0:  # towards the camera: n . (rx, ry, 1) < 0
                norm = -norm
            out[v, u, 0], out[v, u, 1], out[v, u, 2] = nx / norm, ny / norm, nz / norm


@numba.njit(cache=True, error_model="numpy")
def _edges_kernel(z, rx, ry, n, s, jump_abs, jump_k, margin_per_m, cos_concave, edge):
    H, W = z.shape
    for v in range(H):
        for u in range(W):
            zi = np.float64(z[v, u])
            nix, niy, niz = np.float64(n[v, u, 0]), np.float64(n[v, u, 1]), np.float64(n[v, u, 2])
            if zi <= 0.0 or not (nix == nix):  # invalid depth or no normal (NaN)
                edge[v, u] = True
                continue
            xi, yi = rx[u] * zi, ry[v] * zi
            tau = jump_abs + jump_k * zi * zi
            concave_margin = margin_per_m * zi
            is_edge = False
            for dv in range(-1, 2):
                for du in range(-1, 2):
                    vk, uk = v + dv * s, u + du * s
                    if (dv == 0 and du == 0) or not (0 <= vk < H and 0 <= uk < W):
                        continue
                    zk = np.float64(z[vk, uk])
                    if zk <= 0.0:
                        continue  # no evidence; the invalid pixel itself is 0
                    ex, ey, ez = rx[uk] * zk - xi, ry[vk] * zk - yi, zk - zi  # v_k - v_i
                    d = ex * nix + ey * niy + ez * niz  # > 0: v_k in front of i's tangent plane
                    nkx, nky, nkz = n[vk, uk, 0], n[vk, uk, 1], n[vk, uk, 2]
                    if d > tau:
                        is_edge = True
                    elif d < -tau:
                        # v_k far behind i's plane: a jump unless v_i is behind k's plane too
                        # (a convex pair, e.g. a box edge whose far face is seen at a grazing
                        # angle). A NaN normal compares False: counted as a jump.
                        is_edge = not (ex * nkx + ey * nky + ez * nkz > 0.0)
                    elif d > concave_margin:
                        # concave when the normals differ (False for a NaN neighbour normal)
                        is_edge = nix * nkx + niy * nky + niz * nkz < cos_concave
                    if is_edge:
                        break
                if is_edge:
                    break
            edge[v, u] = is_edge


# ---------------------------------------------------------------------------------------------


def _valid_depth(depth: np.ndarray, params: GeometricSegParams) -> np.ndarray:
    """float32 depth in metres with every invalid value (0, NaN, inf, out of range) set to 0."""
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"depth must be (H, W), got shape {depth.shape}")
    if not np.issubdtype(depth.dtype, np.floating):
        raise ValueError(f"depth must be float metres, got {depth.dtype} (convert millimetres / 1000)")
    z = depth.astype(np.float32)
    bad = ~np.isfinite(z) | (z < params.min_depth_m)
    if params.max_depth_m > 0:
        bad |= z > params.max_depth_m
    z[bad] = 0.0
    return z


def _rays(camera: PinholeCamera, shape: tuple[int, int], stride: int) -> tuple[np.ndarray, np.ndarray]:
    """(u - cx) / fx and (v - cy) / fy of the working pixels (every ``stride``-th full pixel)."""
    h, w = shape
    rx = (np.arange(w) * stride - camera.cx) / camera.fx
    ry = (np.arange(h) * stride - camera.cy) / camera.fy
    return rx.astype(np.float64), ry.astype(np.float64)


def _normals(z: np.ndarray, rx: np.ndarray, ry: np.ndarray, params: GeometricSegParams) -> np.ndarray:
    n = np.empty(z.shape + (3,), np.float32)
    _normals_kernel(z, rx, ry, params.normal_step_px, params.jump_abs_m, params.jump_k, n)
    r = params.normal_smoothing_px
    if r > 0:  # masked box mean of the normals, renormalised; undefined normals stay NaN
        ok = np.isfinite(n[..., 0])
        summed = cv2.boxFilter(np.where(ok[..., None], n, 0).astype(np.float32), -1, (2 * r + 1,) * 2,
                               normalize=False, borderType=cv2.BORDER_CONSTANT)
        norm = np.linalg.norm(summed, axis=-1, keepdims=True)
        with np.errstate(invalid="ignore", divide="ignore"):
            n = np.where(ok[..., None] & (norm > 0), summed / norm, np.nan).astype(np.float32)
    return n


def normals_from_depth(depth: np.ndarray, camera: PinholeCamera,
                       params: GeometricSegParams = GeometricSegParams()) -> np.ndarray:
    """Camera-frame unit normals (H, W, 3) float32 of a depth image (float metres, 0 = invalid).

    Normals point towards the camera (``n . v < 0``) and are NaN where undefined (invalid depth,
    or no valid neighbour along a row or a column). Tangents are central differences over
    ``+-normal_step_px`` pixels, or one-sided ones (the flatter side) across a depth jump or a
    sharp crease, so normals next to an occlusion boundary or a box edge belong to their own
    surface. On exact depth of a plane they are exact (float32 rounding, ~1e-5 rad). Then a
    box mean over ``normal_smoothing_px`` if set. Ignores ``downsample``.
    """
    camera.check_image(depth, "normals_from_depth")
    z = _valid_depth(depth, params)
    rx, ry = _rays(camera, z.shape, 1)
    return _normals(z, rx, ry, params)


def segment_depth(depth: np.ndarray, camera: PinholeCamera,
                  params: GeometricSegParams = GeometricSegParams()) -> np.ndarray:
    """Geometric segments (H, W) int32 of a depth image (float metres, 0 = invalid).

    Ids 1..N in scan order of the working image; 0 = invalid depth, edge pixels (depth
    discontinuities and concave boundaries, see the module docstring) and components smaller
    than ``params.min_segment_px`` full-resolution pixels.
    """
    camera.check_image(depth, "segment_depth")
    z_full = _valid_depth(depth, params)
    f = params.downsample
    # Strided sampling keeps real depths (no averaging across jumps): working pixel u' is full
    # pixel f u', so its ray is ((f u' - cx) / fx).
    z = np.ascontiguousarray(z_full[::f, ::f]) if f > 1 else z_full
    rx, ry = _rays(camera, z.shape, f)
    n = _normals(z, rx, ry, params)
    edge = np.empty(z.shape, np.bool_)
    margin_per_m = params.concave_margin_px * f / camera.fx  # a working pixel's footprint per metre
    _edges_kernel(z, rx, ry, n, params.neighbour_px, params.jump_abs_m, params.jump_k, margin_per_m,
                  math.cos(math.radians(params.concave_angle_deg)), edge)
    count, labels, stats, _ = cv2.connectedComponentsWithStats((~edge).view(np.uint8), connectivity=4,
                                                               ltype=cv2.CV_32S)
    keep = stats[:, cv2.CC_STAT_AREA] * (f * f) >= params.min_segment_px
    keep[0] = False  # the edge / invalid background
    lut = np.zeros(count, np.int32)
    lut[keep] = np.arange(1, int(keep.sum()) + 1, dtype=np.int32)
    seg = lut[labels]
    if f > 1:  # nearest working pixel of every full pixel; full-resolution invalid depth stays 0
        H, W = z_full.shape
        rows = np.minimum((np.arange(H) + f // 2) // f, seg.shape[0] - 1)
        cols = np.minimum((np.arange(W) + f // 2) // f, seg.shape[1] - 1)
        seg = seg[rows[:, None], cols[None, :]]
        seg[z_full == 0] = 0
    return seg


def geometric_mask(segments: np.ndarray) -> np.ndarray:
    """R_d: True where a geometric segment covers the pixel (segment id > 0)."""
    return np.asarray(segments) > 0


def filter_instances(instance_map: np.ndarray, geometric_mask: np.ndarray,
                     min_support_share: float = 0.1, min_support_px: int = 1) -> np.ndarray:
    """R* = R_rgb . R_d: the instance map (H, W) int, 0 = none, with uncovered pixels set to 0.

    An instance is dropped entirely (all its pixels 0) when the geometric map does not support it:
    fewer than ``min_support_px`` of its pixels, or less than ``min_support_share`` of them, lie
    in R_d (the paper: RGB segments "will be removed if they do not exist in the geometric map").
    The default share 0.1 also drops masks that survive only as slivers, e.g. a detection on a
    region the depth camera did not see; ``min_support_share=0`` keeps any instance with support.
    Instance ids are kept (no relabelling), so they still index the detector's classes/scores;
    they are counted with ``np.bincount`` (memory grows with the largest id).
    """
    inst = np.asarray(instance_map)
    mask = np.asarray(geometric_mask, dtype=bool)
    if inst.shape != mask.shape:
        raise ValueError(f"instance map {inst.shape} and geometric mask {mask.shape} differ in shape")
    if not np.issubdtype(inst.dtype, np.integer):
        raise ValueError(f"instance_map must be integer ids, got {inst.dtype}")
    if inst.size and inst.min() < 0:
        raise ValueError("instance ids must be >= 0")
    out = np.where(mask, inst, 0).astype(inst.dtype)
    if inst.size == 0:
        return out
    total = np.bincount(inst.ravel())
    support = np.bincount(out.ravel(), minlength=len(total))
    drop = (support < min_support_px) | (support < min_support_share * total)
    drop[0] = False
    if drop[1:].any():
        out[drop[out]] = 0
    return out
