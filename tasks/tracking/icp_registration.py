"""Registration of one frame to another by the ICP tracker (``tasks.tracking.icp_tracker``):
coarse-to-fine Gauss-Newton on SE(3) over the two frames' pyramids (``register``), and the checks
that decide whether its result is a pose or a lost frame (``check``).

Registering the frame (source) to the current keyframe (reference): projective data association,
point-to-plane residuals, Huber x (1/z)^2 weights, normal-agreement gate, a 6x6 normal equation
summed per image row by a numba kernel (``tasks.tracking.icp_kernels``); a level stops once the
update is below ``convergence_eps``, and a depth-only level runs its whole Gauss-Newton loop
(sums, Cholesky solve, SE(3) update) in one compiled call. Optional terms: photometric
(``photometric_weight``; ``tasks.tracking.icp_photometric``), a Manhattan rotation prior
(``manhattan_weight``) and plane-to-plane constraints between the frame's and the keyframe's
dominant planes (``plane_weight``; both in ``tasks.tracking.icp_structure``); a level with one of
them runs its Gauss-Newton loop in Python. All are off by default because ``benchmarks/tracking.py``
measured them to cost time without a consistent accuracy gain.

The kernels are called through their modules (``K.icp_gauss_newton``), so that a benchmark or a
test can wrap them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import numpy as np
from numba import njit

from tasks.tracking import icp_kernels as K
from tasks.tracking import icp_photometric as P
from tasks.tracking.icp_frames import FramePyramid
from tasks.tracking.icp_params import ICPParams
from tasks.tracking.icp_structure import axis_clusters, extract_planes, manhattan_normal_equations, plane_normal_equations

# The free-space share is a ratio over the frame: every 2nd row and column of 160x120 (4800 points)
# estimates it as well as all of them (the fast orbit of tests/tracking/test_icp_tracker.py: 11.5% against
# 11.2% from every point, the limit is 4%), at a quarter of the ~0.15 ms per frame.
_FREE_SPACE_STRIDE = 2
_MIN_PAIRS = 12  # fewer ICP pairs at a level: the registration failed


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """4x4 exp of a twist (translation, rotation) in the left-update convention of the kernels."""
    v, w = xi[:3], xi[3:]
    th = math.sqrt(float(w @ w))
    Wx = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if th < 1e-10:
        A, B, C = 1.0, 0.5, 1.0 / 6.0
    else:
        A = math.sin(th) / th
        B = (1.0 - math.cos(th)) / th**2
        C = (th - math.sin(th)) / th**3
    W2 = Wx @ Wx
    T = np.eye(4)
    T[:3, :3] = np.eye(3) + A * Wx + B * W2
    T[:3, 3] = (np.eye(3) + B * Wx + C * W2) @ v
    return T


def rigid_inverse(T: np.ndarray) -> np.ndarray:
    return K.se3_inverse(np.ascontiguousarray(T, dtype=np.float64))


def motion(T: np.ndarray) -> tuple[float, float]:
    """(translation in metres, rotation angle in degrees) of a 4x4 transform; the angle as
    ``tasks.tracking.poses.rotation_deg`` (atan2 of the skew part and the trace), in scalar Python:
    it runs a few times per frame, and numpy's small-array calls cost a few us each."""
    (a, b, c, x), (d, e, f, y), (g, h, i, z) = T[:3].tolist()
    sin = 0.5 * math.sqrt((h - f) ** 2 + (c - g) ** 2 + (d - b) ** 2)
    return math.sqrt(x * x + y * y + z * z), math.degrees(math.atan2(sin, 0.5 * (a + e + i - 1.0)))


@dataclass
class Registration:
    T: np.ndarray  # source -> reference
    inlier_share: float  # source pixels with depth that pass the residual and normal gates
    overlap: float  # source pixels with depth that land on a keyframe pixel with a normal
    rms_m: float
    conditioning: float
    ok: bool
    why: str = ""
    free_space_share: float = 0.0  # source points seen in front of the reference surface (see check)



def _rows_buffer(buffers: dict, key, n: int) -> np.ndarray:
    """A reused (n, NSUM) buffer of per-row sums (one per level and stride: no allocation per call)."""
    buf = buffers.get(key)
    if buf is None or buf.shape[0] != n:
        buf = buffers[key] = np.empty((n, K.NSUM))
    return buf


def _failed(T: np.ndarray, why: str) -> Registration:
    return Registration(T, 0.0, 0.0, float("inf"), 0.0, False, why)


def register(
    params: ICPParams, src: FramePyramid, ref: FramePyramid, T_init: np.ndarray, R_wr: Optional[np.ndarray] = None,
    stop: int = 0, start: Optional[int] = None, manhattan: Optional[np.ndarray] = None,
    buffers: Optional[dict] = None, compiled_levels: bool = True,
) -> Registration:
    """Source -> reference transform by coarse-to-fine Gauss-Newton from ``T_init``, levels
    ``start`` (default: the coarsest) down to ``stop``; with the reference's rotation ``R_wr``
    and a ``manhattan`` frame known (world axes, columns), the finest level adds the Manhattan
    rotation prior. A compact reference (``icp_keyframes.compact_pyramid``) stops at level 1: the
    statistics are then those of the last level run. ``buffers``: the caller's per-row sum
    buffers, kept between calls; ``compiled_levels`` False runs depth-only levels in the Python
    loop too (for comparisons)."""
    p = params
    buffers = {} if buffers is None else buffers
    T = T_init.copy()
    n = p.pyramid_levels
    finest = max(1 if ref.levels[0] is None else 0, min(stop, n - 1))
    start = n - 1 if start is None else max(min(start, n - 1), finest)
    for li in range(start, finest - 1, -1):  # maps a pyramid left for later (FramePyramid.level_maps)
        ref.level_maps(li)
    if finest == 0 and src.levels[0].V is None:  # a lazy finest level (refine_keyframes): a keyframe-to-be
        src.level_maps(0)
    stats = None
    Hm = None
    src_planes = ref_planes = None
    if p.plane_weight > 0:
        for pyr in (src, ref):
            if pyr.planes is None:
                pyr.planes = extract_planes(pyr.levels[-1].V, pyr.levels[-1].N, p.plane_angle_deg)
        src_planes, ref_planes = src.planes, ref.planes
    manhattan_on = R_wr is not None and manhattan is not None and p.manhattan_weight > 0
    for li in range(start, finest - 1, -1):  # coarse (index n-1) to fine (0, or 1 on a compact reference)
        k = n - 1 - li  # index into the coarse-to-fine parameter tuples
        s, r = src.levels[li], ref.levels[li]
        # Source normals are only for the normal-agreement gate: the finest level (or a level
        # whose normals were not made) uses the next level's, a quarter of the cost; most
        # frames never need their own finest ones.
        if li + 1 < n and (li == 0 or s.N is None):
            sN, shift = src.level_maps(li + 1).N, 1
        else:
            sN, shift = src.level_maps(li).N, 0
        stride = int(p.source_stride[k])
        rows = _rows_buffer(buffers, ("g", li, stride), (s.V.shape[0] + stride - 1) // stride)
        rows_p = _rows_buffer(buffers, ("p", li, stride), rows.shape[0]) if p.photometric_weight > 0 else None
        structure = li == finest and (manhattan_on or (src_planes and ref_planes))
        if compiled_levels and rows_p is None and not structure:
            # Depth-only level: the whole Gauss-Newton loop in one compiled call.
            T, Hm, g, stats, _, status = K.icp_gauss_newton(
                s.V, sN, shift, r.V, r.N, r.fx, r.fy, r.cx, r.cy, T, float(p.max_dist_m[k]),
                float(p.min_normal_cos), float(p.huber_m), float(p.depth_weight_power), stride, rows,
                int(p.iterations[k]), float(p.convergence_eps), float(_MIN_PAIRS),
            )
            if status == 1:
                return _failed(T, f"only {int(stats[1])} ICP pairs at level {li}")
            if status == 2:
                return _failed(T, "singular normal equations")
            continue
        extras = dict(R_wr=R_wr, manhattan=manhattan if li == finest and manhattan_on else None,
                      planes=(src_planes, ref_planes) if li == finest and src_planes and ref_planes else None,
                      rows_p=rows_p)
        T, Hm, stats, failure = _level_in_python(p, src, ref, li, k, sN, shift, stride, T, Hm, stats, rows, **extras)
        if failure is not None:
            return failure
    return _result(p, src, ref, T, Hm, stats, finest)


def _level_in_python(
    p: ICPParams, src: FramePyramid, ref: FramePyramid, li: int, k: int, sN: np.ndarray, shift: int, stride: int,
    T: np.ndarray, Hm, stats, rows: np.ndarray, R_wr: Optional[np.ndarray], manhattan: Optional[np.ndarray],
    planes: Optional[tuple], rows_p: Optional[np.ndarray],
) -> tuple[np.ndarray, np.ndarray, np.ndarray, Optional[Registration]]:
    """Gauss-Newton at level ``li`` (``k`` into the coarse-to-fine tuples) in a Python loop: the
    compiled point-to-plane normal equations plus the optional terms given (the Manhattan prior
    with ``manhattan``, plane-to-plane with ``planes`` = (source planes, reference planes), the
    photometric term with its row buffer ``rows_p``). (T, H, stats, None) of the last step, or
    (..., the failed registration)."""
    s, r = src.levels[li], ref.levels[li]
    clusters = None
    for it in range(p.iterations[k]):
        K.icp_normal_equations(
            s.V, sN, shift, r.V, r.N, r.fx, r.fy, r.cx, r.cy, T, float(p.max_dist_m[k]),
            float(p.min_normal_cos), float(p.huber_m), float(p.depth_weight_power), stride, rows,
        )
        Hm, g, stats = K.unpack_normal_equations(rows)
        if stats[1] < _MIN_PAIRS:
            return T, Hm, stats, _failed(T, f"only {int(stats[1])} ICP pairs at level {li}")
        if manhattan is not None:
            if clusters is None:
                R_wc = R_wr @ T[:3, :3]
                clusters = axis_clusters(src.levels[-1].N, R_wc, manhattan, p.manhattan_angle_deg)
            if clusters:
                Hs, gs = manhattan_normal_equations(clusters, T, R_wr)
                lam = p.manhattan_weight * np.trace(Hm[3:, 3:]) / 3.0
                Hm = Hm + lam * Hs
                g = g + lam * gs
        if planes is not None:  # last level only: ~0.4 ms per iteration in Python
            Hs, gs, _ = plane_normal_equations(planes[0], planes[1], T, p.plane_angle_deg, p.plane_offset_m)
            # Relative to ICP's own information per block (metres vs radians differ).
            lt = p.plane_weight * np.trace(Hm[:3, :3]) / 3.0
            lr = p.plane_weight * np.trace(Hm[3:, 3:]) / 3.0
            Hm = Hm.copy()
            Hm[:3, :3] += lt * Hs[:3, :3]
            Hm[3:, 3:] += lr * Hs[3:, 3:]
            g = g + np.r_[lt * gs[:3], lr * gs[3:]]
        if rows_p is not None:
            P.photometric_normal_equations(
                s.V, s.I, r.V, r.I, r.Gx, r.Gy, r.fx, r.fy, r.cx, r.cy, T,
                float(p.photometric_max_depth_diff_m), float(p.photometric_huber),
                float(p.photometric_min_gradient), stride, rows_p,
            )
            Hp, gp, sp = K.unpack_normal_equations(rows_p)
            # One sum of squares: geometric residuals in metres (times (1/z)^p), photometric
            # ones in intensity units, so the weight is about (sigma_depth / sigma_intensity)^2.
            Hm = Hm + p.photometric_weight * Hp
            g = g + p.photometric_weight * gp
        A = Hm + np.eye(6) * (1e-9 * np.trace(Hm) + 1e-12)
        try:
            xi = np.linalg.solve(A, -g)
        except np.linalg.LinAlgError:
            return T, Hm, stats, _failed(T, "singular normal equations")
        T = se3_exp(xi) @ T
        if np.max(np.abs(xi)) < p.convergence_eps:
            break
    return T, Hm, stats, None


def _result(
    p: ICPParams, src: FramePyramid, ref: FramePyramid, T: np.ndarray, Hm: np.ndarray, stats: np.ndarray, finest: int
) -> Registration:
    """The registration ending at ``T``, with the statistics of its finest level's last step."""
    n = p.pyramid_levels
    T = K.orthonormalized(T)
    inlier_share = float(stats[1] / max(stats[3], 1.0))
    overlap = float(stats[5] / max(stats[3], 1.0))
    rms = float(math.sqrt(stats[4] / max(stats[1], 1.0)))
    # Conditioning of the finest Hessian with rotations scaled by the mean depth (so both
    # blocks are in metres): a flat wall leaves three directions nearly free.
    zm = src.mean_depth(finest) if stats[3] > 0 else 0.0
    cond = float(K.conditioning(np.ascontiguousarray(Hm), zm if zm > 0 else 1.0))
    lv = min(max(finest, 1), n - 1)  # level 1 (160x120 for 640x480 input): cheap and enough
    fs = _free_space_share(src.levels[lv].V, ref.levels[lv].V, ref.levels[lv].fx, ref.levels[lv].fy,
                           ref.levels[lv].cx, ref.levels[lv].cy, T, float(p.free_space_margin_m),
                           float(p.free_space_margin_rel), _FREE_SPACE_STRIDE)
    return Registration(T, inlier_share, overlap, rms, cond, bool(np.all(np.isfinite(T))), "", fs)


def check(
    params: ICPParams, reg: Registration, base_pose: np.ndarray, predicted: np.ndarray, tight: bool = False
) -> tuple[np.ndarray, str]:
    """(pose, why it is lost or "") of a registration to a frame at ``base_pose``; ``tight``:
    the prediction comes from a measured velocity over one frame (``max_deviation_*``).

    Lost: too small an inlier share, too large a residual, a degenerate Hessian (a flat wall
    leaves the translation along it free), a result too far from the prediction (``max_jump_*``;
    tighter, ``max_deviation_*``, once the velocity was measured between two tracked frames) or
    too much of the frame in the reference's free space (``max_free_space_share``: surfaces placed
    where the reference camera saw through to something farther; this catches ICP sliding along
    a surface that maps onto itself, where residual, inlier share and conditioning all look good)."""
    p = params
    pose = base_pose @ reg.T
    if not reg.ok:
        return pose, reg.why
    if reg.inlier_share < p.min_inlier_share:
        return pose, f"inlier share {reg.inlier_share:.2f} < {p.min_inlier_share}"
    if reg.rms_m > p.max_rms_m:
        return pose, f"ICP rms {reg.rms_m * 1e3:.1f} mm > {p.max_rms_m * 1e3:.1f} mm"
    if reg.conditioning < p.min_conditioning:
        return pose, f"degenerate geometry (conditioning {reg.conditioning:.1e} < {p.min_conditioning:.0e})"
    dt, dr = motion(rigid_inverse(predicted) @ pose)
    if dt > p.max_jump_m or dr > p.max_jump_deg:
        return pose, f"jump of {dt:.2f} m / {dr:.1f} deg from the prediction"
    if tight and (dt > p.max_deviation_m or dr > p.max_deviation_deg):
        # A camera does not change its velocity by this much in one frame; ICP slid along a
        # weakly constrained direction (a sphere orbited about its centre).
        return pose, f"deviation of {dt:.2f} m / {dr:.1f} deg from the measured constant-velocity prediction"
    if reg.free_space_share > p.max_free_space_share:
        # A surface that slides onto itself (a sphere orbited about its centre, a cylinder, a
        # corridor) keeps the point-to-plane residual, the inlier share and the Hessian good
        # at a wrong pose; what gives it away is the rest of the view: the source then puts
        # surfaces where the reference camera saw through to something farther away.
        return pose, f"{reg.free_space_share:.1%} of the frame lands in the keyframe's free space"
    return pose, ""


@njit(**K.OPTS)
def _free_space_share(Vs, Vr, fx, fy, cx, cy, T, margin, rel, stride):
    """Share of the source points (vertex map ``Vs``, every ``stride``-th row and column, moved by
    ``T`` into the reference camera) that land on a reference pixel with depth and lie in front of
    that surface by more than max(margin, rel * z): points where the reference camera saw free
    space. Disocclusions put source points behind the reference surface, not in front, so a right
    pose has almost none."""
    h, w = Vr.shape[0], Vr.shape[1]
    bad = 0
    total = 0
    for v in range(0, Vs.shape[0], stride):
        for u in range(0, Vs.shape[1], stride):
            z = Vs[v, u, 2]
            if z <= 0.0:
                continue
            x, y = Vs[v, u, 0], Vs[v, u, 1]
            qx = T[0, 0] * x + T[0, 1] * y + T[0, 2] * z + T[0, 3]
            qy = T[1, 0] * x + T[1, 1] * y + T[1, 2] * z + T[1, 3]
            qz = T[2, 0] * x + T[2, 1] * y + T[2, 2] * z + T[2, 3]
            if qz <= 1e-6:
                continue
            iz = 1.0 / qz
            fu = fx * qx * iz + cx + 0.5
            fv = fy * qy * iz + cy + 0.5
            if fu < 0.0 or fu >= w or fv < 0.0 or fv >= h:  # outside; inside, int() is floor
                continue
            ur = int(fu)
            vr = int(fv)
            zr = Vr[vr, ur, 2]
            if zr <= 0.0:
                continue
            total += 1
            if qz < zr - max(margin, rel * zr):
                bad += 1
    return bad / total if total > 0 else 0.0

