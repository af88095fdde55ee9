"""Pose estimation by coarse-to-fine point-to-plane ICP on a depth pyramid, frame to keyframe.

A CPU tracker for 640x480 RGB-D at >= 100 fps (the kernels are numba: ``tasks.tracking.icp_kernels``,
``tasks.tracking.icp_frames``). Conventions: ``tasks.geometry.camera`` (camera-to-world 4x4 poses in metres, OpenCV
axes, pixel centres at integer coordinates, z-depth in metres with 0 = invalid).

Per frame:

1. Pyramid (``tasks.tracking.icp_frames``): edge-preserving 2x2 depth averaging, 640x480 -> 320x240 ->
   160x120 -> 80x60 -> 40x30 by default; vertex and normal maps per level (normals from central
   differences). With ``refine_keyframes`` (the default) an ordinary frame is registered 40x30 ->
   160x120 only and the 320x240 vertex and normal maps are made only for frames that become
   keyframes, which are then refined at 320x240 (the keyframe chain is where drift accumulates);
   ``refine_keyframes`` False registers every frame down to the finest level.
2. Gauss-Newton on SE(3), coarse to fine, registering the frame (source) to the current keyframe
   (reference): projective data association, point-to-plane residuals, Huber x (1/z)^2 weights,
   normal-agreement gate, a 6x6 normal equation summed per image row by a numba kernel; a level
   stops once the update is below ``convergence_eps``, and a depth-only level runs its whole
   Gauss-Newton loop (sums, Cholesky solve, SE(3) update) in one compiled call. Optional
   terms: photometric (``photometric_weight``), a Manhattan rotation prior (``manhattan_weight``)
   and plane-to-plane constraints between the frame's and the keyframe's dominant planes
   (``plane_weight``; both in ``tasks.tracking.icp_structure``); all off by default because
   ``benchmarks/tracking.py`` measured them to cost time without a consistent accuracy gain.
   The initial guess is the constant-velocity prediction; once the velocity was measured, a
   frame starts one level finer (``skip_coarsest_level``).
3. Checks: a frame is lost when it has too little depth, too small an inlier share, too large a
   residual, a degenerate Hessian (a flat wall leaves the translation along it free), a result
   too far from the prediction (``max_jump_*``; tighter, ``max_deviation_*``, once the velocity
   was measured between two tracked frames) or too much of the frame in the keyframe's free
   space (``max_free_space_share``: surfaces placed where the keyframe saw through to something
   farther; this catches ICP sliding along a surface that maps onto itself, such as a sphere
   orbited about its centre, where residual, inlier share and conditioning all look good). A
   failed registration to the keyframe is retried against the
   previous frame (the nearest view), then (``refine_keyframes``) against the keyframe again from
   the prediction with the two finest levels only; if that fails too, it is relocalised against the verified
   keyframes (``tasks.tracking.relocalisation``: ORB + RANSAC PnP, then ICP, both must agree); if that
   fails, the frame keeps the predicted pose, is flagged lost (never silently wrong) and
   tracking re-anchors on it. Keyframes anchored on a lost frame are not relocalisation targets.
4. Keyframe switch after ``keyframe_translation_m`` / ``keyframe_rotation_deg`` of motion from the
   keyframe or when less than ``keyframe_min_overlap`` of the frame lands on it: drift
   accumulates only at keyframe changes, not every frame.
5. Optionally (``loop_closure.enabled``), after the last frame: loops between keyframes verified by
   ICP and a pose graph (``tasks.tracking.loop_closure``); every frame moves with its keyframe.

Threads: ``num_threads`` = 1 by default. The kernels scale to 2 cores on an idle machine
(~1.8x), but on a shared machine a fork-join kernel waits for its slowest thread and ran 5-20x
slower than single-threaded; one thread also leaves the other core to mapping (the paper runs
tracking and mapping side by side). numba's workqueue threading layer does not allow parallel
kernels to be launched from two Python threads at once.

The tracker is given colour and depth only, never ground truth. The first valid frame defines the
world frame (identity pose).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable, Iterable, Optional

import numpy as np
from numba import njit

from tasks.tracking import icp_kernels as K
from tasks.geometry.camera import PinholeCamera
from tasks.tracking.icp_frames import FramePyramid, build_pyramid
from tasks.tracking.icp_structure import (
    axis_clusters, extract_planes, manhattan_frame, manhattan_normal_equations, plane_normal_equations,
)  # fmt: skip
from tasks.tracking.loop_closure import LoopClosureParams, close_loops, correct_poses
from tasks.tracking.relocalisation import Features, RelocalisationParams
from tasks.tracking import relocalisation as reloc
from tasks.tracking.poses import TrackingResult, rotation_deg

VERSION = "8"  # 2: relocalisation of lost frames (on by default), loop closure (off by default)
# 3: old keyframes keep coarse pyramid levels only (relocalisation's ICP check runs on them);
#    free-space and measured-velocity deviation checks (frames that slid along a symmetric surface)
# 4: convergence_eps 2e-4, depth-only levels in one compiled call (icp_kernels.icp_gauss_newton),
#    finest_downsample -1 / finest_width (an optional 160x120 finest level for 640x480 input)
# 5: refine_keyframes on: 4 levels (10, 10, 6, 4); ordinary frames stop at 160x120, keyframes are
#    refined at 320x240 (the finest level's vertex map is made lazily, for keyframes only)
# 6: skip_coarsest_level (frames with a measured velocity start at 80x60); normal equations summed
#    in two passes (a different summation order); free-space share on every 2nd pixel of 160x120
# 7: keyframe ORB features made at the first relocalisation that needs them, from the grey image
#    and millimetre depth (relocalisation.lazy_features)
# 8: the parallel kernels without value-changing fast-math (icp_kernels.PAR_OPTS): cold and warm
#    numba caches give the same poses


@dataclass(frozen=True)
class ICPParams:
    """Settings of ``track_icp``; sequences are per pyramid level, coarse to fine."""

    pyramid_levels: int = 4  # ICP levels (finest first built, each half the size of the one above)
    # 2x2 halvings from the input to the finest level (1: 640x480 -> 320x240); -1 (the default): as
    # many as bring the width to finest_width or below (640x480 -> 320x240, 320x240 stays).
    finest_downsample: int = -1
    finest_width: int = 320
    # Keyframe refinement (default since v5): ordinary frames are registered down to the level
    # above the finest only (40x30 -> 160x120 for 640x480 input); a frame that becomes a keyframe is
    # then refined at the finest level (320x240; the last of iterations / max_dist_m /
    # source_stride) against the frame it was registered to, so the keyframe chain, where drift
    # accumulates, has the finest level's accuracy. benchmarks/tracking.py: 300-frame rooms 3.9-4.7
    # vs 6.5-8.2 ms of CPU per frame at the same ATE (0.28 / 0.31 / 0.74 vs 0.30 / 0.32 / 0.73 mm);
    # 1000 frames 0.93 / 0.72 mm (default / fast room) vs 0.92 / 0.76 for 320x240 on every frame,
    # and 1.99 / 1.24 for a plain 160x120 finest level (finest_downsample -1, pyramid_levels 3).
    # The 80x60 level needs its 10 steps here: with 6 the coarse pose ends in a basin the 320x240
    # refinement does not leave (1000 frames: 2.04 mm). False: every frame down to the finest level.
    refine_keyframes: bool = True
    # Frames whose constant-velocity prediction comes from a measured velocity (the previous two
    # frames tracked) start one level finer (80x60 for 640x480 input): their result must land
    # within max_deviation_m / _deg (3 cm, 3 deg) of the prediction or it fails the check, and the
    # next level's gate (max_dist_m[1], 5 cm) already covers that, so the coarsest level's wider
    # basin only adds ways to slide. benchmarks/tracking.py, 1000 frames: oblique room 0.84 mm and
    # no frame lost (1.07 mm, frame 750 lost with the coarsest level), default / fast 0.91 / 0.72
    # mm (0.93 / 0.72); and ~0.1 ms less per frame. Used only with at least two levels to register.
    skip_coarsest_level: bool = True
    iterations: tuple[int, ...] = (10, 10, 6, 4)  # Gauss-Newton steps per level, coarse to fine (upper bound)
    max_dist_m: tuple[float, ...] = (0.10, 0.05, 0.025, 0.025)  # point-to-plane gate per level, metres
    source_stride: tuple[int, ...] = (1, 1, 1, 1)  # use every n-th source row and column per level
    min_normal_cos: float = 0.8  # pairs whose normals differ by more than acos(0.8) = 37 deg are rejected
    huber_m: float = 0.01  # Huber threshold of the point-to-plane residual, metres
    depth_weight_power: float = 2.0  # weight (1/z)^p: depth noise grows with distance
    depth_min_m: float = 0.1  # nearer depth is ignored
    depth_max_m: float = 5.0  # farther depth is ignored
    edge_rel_diff: float = 0.05  # a depth step above this fraction of z is an edge (no normal, no averaging)
    photometric_weight: float = 0.0  # weight of the intensity term, ~(sigma_depth / sigma_intensity)^2 (0 = depth only)
    photometric_huber: float = 0.1  # Huber threshold of intensity residuals (intensity in [0, 1])
    photometric_min_gradient: float = 0.01  # skip pixels whose reference gradient is below (per pixel)
    photometric_max_depth_diff_m: float = 0.05  # occlusion gate of the intensity term
    convergence_eps: float = 2e-4  # stop a level when the update is below (metres and radians; 5e-5 until v4: same ATE, 1.5x the time)
    keyframe_translation_m: float = 0.20  # new keyframe after this much motion from the keyframe ...
    keyframe_rotation_deg: float = 20.0  # ... or this much rotation ...
    keyframe_min_overlap: float = 0.5  # ... or when fewer source pixels than this share land on the keyframe
    min_valid_depth_share: float = 0.05  # lost when fewer pixels than this have depth
    min_inlier_share: float = 0.3  # lost when fewer valid source pixels than this share match
    max_rms_m: float = 0.02  # lost when the finest level's point-to-plane RMS exceeds this
    min_conditioning: float = 1e-5  # lost when min/max eigenvalue of the (depth-scaled) Hessian is below
    max_jump_m: float = 0.25  # lost when the estimate is this far from the constant-velocity prediction ...
    max_jump_deg: float = 20.0  # ... or rotated this much from it
    # The same, tighter, once the velocity was measured between two tracked frames (300-frame
    # benchmark rooms: at most 1.2 cm / 0.9 deg; a velocity reversed within one frame: 2.2 cm / 1.5 deg)
    max_deviation_m: float = 0.03
    max_deviation_deg: float = 3.0
    # Lost when more of the source (level 1) than this lands in front of the reference surface ...
    # (benchmark rooms: at most 0.5%; a frame slid along the sphere of tests/scenes.py: 10.7%)
    max_free_space_share: float = 0.04
    free_space_margin_m: float = 0.03  # ... by more than this (or free_space_margin_rel of the depth, the larger)
    free_space_margin_rel: float = 0.03
    manhattan_weight: float = 0.0  # Manhattan rotation prior, relative to ICP's rotation information (0 = off)
    manhattan_angle_deg: float = 10.0  # normals within this angle of a Manhattan axis belong to it
    plane_weight: float = 0.0  # plane-to-plane (same / parallel / perpendicular) term vs ICP's information (0 = off)
    plane_angle_deg: float = 10.0  # planes within this angle are parallel (or perpendicular within it)
    plane_offset_m: float = 0.05  # parallel planes whose offsets agree this well are the same plane
    num_threads: int = 1  # numba threads per kernel (0: all cores); see the module docstring
    relocalisation: RelocalisationParams = RelocalisationParams()  # lost frames (a mapping in configs)
    loop_closure: LoopClosureParams = LoopClosureParams()  # pose graph over keyframes (a mapping in configs)

    def __post_init__(self) -> None:
        # Configs give the nested settings as mappings.
        for name, cls in (("relocalisation", RelocalisationParams), ("loop_closure", LoopClosureParams)):
            value = getattr(self, name)
            if isinstance(value, dict):
                object.__setattr__(self, name, cls(**value))
            elif isinstance(value, bool):  # `loop_closure: true` is short for enabled
                object.__setattr__(self, name, cls(enabled=value))
        n = self.pyramid_levels
        if n < 1 or self.finest_downsample < -1 or self.finest_width < 1:
            raise ValueError("pyramid_levels must be >= 1, finest_downsample >= -1 (-1: auto) and finest_width >= 1")
        if self.refine_keyframes and n < 2:
            raise ValueError("refine_keyframes needs pyramid_levels >= 2 (the finest level is the refinement's)")
        for name in ("iterations", "max_dist_m", "source_stride"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"ICPParams.{name} needs one value per pyramid level ({n}), got {getattr(self, name)}")
        if any(s < 1 for s in self.source_stride):
            raise ValueError("source_stride values must be >= 1")


def _se3_exp(xi: np.ndarray) -> np.ndarray:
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


def _inv(T: np.ndarray) -> np.ndarray:
    return K.se3_inverse(np.ascontiguousarray(T, dtype=np.float64))


def _motion(T: np.ndarray) -> tuple[float, float]:
    """(translation in metres, rotation angle in degrees) of a 4x4 transform; the angle as
    ``tasks.tracking.poses.rotation_deg`` (atan2 of the skew part and the trace), in scalar Python:
    it runs a few times per frame, and numpy's small-array calls cost a few us each."""
    (a, b, c, x), (d, e, f, y), (g, h, i, z) = T[:3].tolist()
    sin = 0.5 * math.sqrt((h - f) ** 2 + (c - g) ** 2 + (d - b) ** 2)
    return math.sqrt(x * x + y * y + z * z), math.degrees(math.atan2(sin, 0.5 * (a + e + i - 1.0)))


@dataclass
class _Registration:
    T: np.ndarray  # source -> reference
    inlier_share: float  # source pixels with depth that pass the residual and normal gates
    overlap: float  # source pixels with depth that land on a keyframe pixel with a normal
    rms_m: float
    conditioning: float
    ok: bool
    why: str = ""
    free_space_share: float = 0.0  # source points seen in front of the reference surface (see _check)


@dataclass
class Keyframe:
    """A keyframe of the tracker: the frame it is, its pose (camera-to-world), the keyframe its
    pose was measured against (``parent``; -1 when anchored on a lost frame's prediction) and
    whether its pose traces back to the first frame through verified registrations only. The
    pyramid and features are kept only when loop closure or relocalisation needs them: with loop
    closure on, every keyframe's full pyramid (its ICP verification and information matrices use
    them, after the last frame); with relocalisation only, the full pyramid of the current keyframe
    and of the ``relocalisation.full_keyframes`` most recently made or used ones, and for older
    verified keyframes their features (or, until a relocalisation needs them, the grey image and depth
    to make them from: ``relocalisation.lazy_features``) and a compact pyramid (``compact_pyramid``: the finest level
    dropped), at most ``relocalisation.max_keyframes`` of them when that is > 0. Unverified
    keyframes (anchored on a lost frame) are never relocalisation targets and keep nothing once
    they are not current."""

    frame: int
    pose: np.ndarray
    parent: int
    verified: bool
    pyramid: Optional[FramePyramid] = None
    features: Optional[Features] = None
    image: Optional[reloc.KeyframeImage] = None  # its features, not made yet (relocalisation.lazy_features)
    last_used: int = -1  # frame index of its creation or last relocalisation (LRU of full pyramids)

    @property
    def target(self) -> bool:
        """Whether relocalisation may try it: it has features, or the image to make them from."""
        return self.features is not None or self.image is not None


def compact_pyramid(pyr: FramePyramid) -> FramePyramid:
    """The pyramid without its finest level (``levels[0]`` None, no finest depth): what an old
    keyframe keeps for relocalisation's ICP check (``ICPTracker.register`` then stops at level 1)."""
    if pyr.levels[0] is None or len(pyr.levels) < 2:
        return pyr
    return FramePyramid([None] + pyr.levels[1:], pyr.valid_share, None, pyr.edge_rel_diff, None)


class ICPTracker:
    """Stateful tracker: feed frames with ``track(color, depth)``; see ``track_icp``."""

    def __init__(self, camera: PinholeCamera, params: ICPParams = ICPParams()):
        import numba

        self.camera = camera
        self.params = params
        n = params.num_threads if params.num_threads > 0 else numba.config.NUMBA_NUM_THREADS
        self._threads = min(n, numba.config.NUMBA_NUM_THREADS)
        self.ref: Optional[FramePyramid] = None
        self.ref_pose: Optional[np.ndarray] = None
        self.prev_pose: Optional[np.ndarray] = None
        self.velocity = np.eye(4)  # last frame-to-frame motion, in the previous camera's frame
        self.gap = 1  # frames since the last tracked one (constant velocity per frame index)
        self.velocity_measured = False  # velocity from two consecutive tracked frames (tight jump check)
        self.prev_relocalised = False
        self.num_keyframes = 0
        self.prev: Optional[FramePyramid] = None  # the last frame with depth, and whether it was lost
        self.prev_lost = False
        self.keyframe_reasons: dict[str, int] = {}  # why keyframes changed (diagnostics)
        self.last_registration: Optional[_Registration] = None  # for diagnostics
        self.manhattan: Optional[np.ndarray] = None  # world Manhattan axes (columns), once found
        self._rows: dict = {}
        self.keyframes: list[Keyframe] = []
        self.frame_index = -1  # of the frame being tracked (track and skip calls so far - 1)
        self.anchor = -1  # keyframe the last frame's pose is relative to (index into keyframes)
        self.relocalised = False  # whether the last frame was relocalised
        self.num_relocalised = 0
        self._keep = params.loop_closure.enabled or params.relocalisation.enabled
        self.finest_downsample = params.finest_downsample
        if self.finest_downsample < 0:  # auto: halve until the width is at most finest_width
            self.finest_downsample, w = 0, camera.width
            while w > params.finest_width and w // 2 >= 8:
                w, self.finest_downsample = w // 2, self.finest_downsample + 1
        self._stop = 1 if params.refine_keyframes else 0  # finest level of ordinary frames
        # First level of frames with a measured velocity (skip_coarsest_level), None: the coarsest.
        n = params.pyramid_levels
        self._start_tight = n - 2 if params.skip_coarsest_level and n - 2 >= self._stop + 1 else None
        self.num_refined = 0  # keyframes refined at the finest level (refine_keyframes)
        self.refine_failed = 0  # ... whose refinement failed the checks (the coarse pose kept)
        self.num_retried = 0  # failed ordinary frames registered again at the finest levels (refine_keyframes)
        self.num_rescued = 0  # ... whose retry passed the checks
        self._compiled_levels = True  # depth-only levels in one numba call (False: the Python loop, for comparisons)

    def prepare(self, color: Optional[np.ndarray], depth: np.ndarray) -> FramePyramid:
        """The pyramid (vertex, normal and, for the photometric term, intensity maps) of a frame."""
        p = self.params
        return build_pyramid(
            color, depth, self.camera, p.pyramid_levels, self.finest_downsample, p.depth_min_m, p.depth_max_m,
            p.edge_rel_diff, p.photometric_weight > 0, p.refine_keyframes,
        )

    # ------------------------------------------------------------------ registration
    def _rows_buffer(self, key, n):
        buf = self._rows.get(key)
        if buf is None or buf.shape[0] != n:
            buf = self._rows[key] = np.empty((n, K.NSUM))
        return buf

    def register(
        self, src: FramePyramid, ref: FramePyramid, T_init: np.ndarray, R_wr: Optional[np.ndarray] = None,
        stop: int = 0, start: Optional[int] = None,
    ) -> _Registration:
        """Source -> reference transform by coarse-to-fine Gauss-Newton from ``T_init``, levels
        ``start`` (default: the coarsest) down to ``stop``; with the reference's rotation ``R_wr``
        and a Manhattan frame known, the finest level adds the Manhattan rotation prior. A compact
        reference (``compact_pyramid``) stops at level 1: the statistics are then those of the
        last level run."""
        p = self.params
        clusters = None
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
            rows = self._rows_buffer(("g", li, stride), (s.V.shape[0] + stride - 1) // stride)
            rows_p = self._rows_buffer(("p", li, stride), rows.shape[0]) if p.photometric_weight > 0 else None
            manhattan_on = R_wr is not None and self.manhattan is not None and p.manhattan_weight > 0
            if self._compiled_levels and rows_p is None and not (li == finest and (manhattan_on or (src_planes and ref_planes))):
                # Depth-only level: the whole Gauss-Newton loop in one compiled call.
                T, Hm, g, stats, _, status = K.icp_gauss_newton(
                    s.V, sN, shift, r.V, r.N, r.fx, r.fy, r.cx, r.cy, T, float(p.max_dist_m[k]),
                    float(p.min_normal_cos), float(p.huber_m), float(p.depth_weight_power), stride, rows,
                    int(p.iterations[k]), float(p.convergence_eps), 12.0,
                )
                if status == 1:
                    why = f"only {int(stats[1])} ICP pairs at level {li}"
                    return _Registration(T, 0.0, 0.0, float("inf"), 0.0, False, why)
                if status == 2:
                    return _Registration(T, 0.0, 0.0, float("inf"), 0.0, False, "singular normal equations")
                continue
            for it in range(p.iterations[k]):
                K.icp_normal_equations(
                    s.V, sN, shift, r.V, r.N, r.fx, r.fy, r.cx, r.cy, T, float(p.max_dist_m[k]),
                    float(p.min_normal_cos), float(p.huber_m), float(p.depth_weight_power), stride, rows,
                )
                Hm, g, stats = K.unpack_normal_equations(rows)
                if stats[1] < 12:
                    why = f"only {int(stats[1])} ICP pairs at level {li}"
                    return _Registration(T, 0.0, 0.0, float("inf"), 0.0, False, why)
                if li == finest and R_wr is not None and self.manhattan is not None and p.manhattan_weight > 0:
                    if clusters is None:
                        R_wc = R_wr @ T[:3, :3]
                        clusters = axis_clusters(src.levels[-1].N, R_wc, self.manhattan, p.manhattan_angle_deg)
                    if clusters:
                        Hs, gs = manhattan_normal_equations(clusters, T, R_wr)
                        lam = p.manhattan_weight * np.trace(Hm[3:, 3:]) / 3.0
                        Hm = Hm + lam * Hs
                        g = g + lam * gs
                if li == finest and src_planes and ref_planes:  # last level only: ~0.4 ms per iteration in Python
                    Hs, gs, _ = plane_normal_equations(src_planes, ref_planes, T, p.plane_angle_deg, p.plane_offset_m)
                    # Relative to ICP's own information per block (metres vs radians differ).
                    lt = p.plane_weight * np.trace(Hm[:3, :3]) / 3.0
                    lr = p.plane_weight * np.trace(Hm[3:, 3:]) / 3.0
                    Hm = Hm.copy()
                    Hm[:3, :3] += lt * Hs[:3, :3]
                    Hm[3:, 3:] += lr * Hs[3:, 3:]
                    g = g + np.r_[lt * gs[:3], lr * gs[3:]]
                if rows_p is not None:
                    K.photometric_normal_equations(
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
                    return _Registration(T, 0.0, 0.0, float("inf"), 0.0, False, "singular normal equations")
                T = _se3_exp(xi) @ T
                if np.max(np.abs(xi)) < p.convergence_eps:
                    break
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
        return _Registration(T, inlier_share, overlap, rms, cond, bool(np.all(np.isfinite(T))), "", fs)

    # ------------------------------------------------------------------ tracking
    def _check(
        self, reg: _Registration, base_pose: np.ndarray, predicted: np.ndarray, tight: bool = False
    ) -> tuple[np.ndarray, str]:
        """(pose, why it is lost or "") of a registration to a frame at ``base_pose``; ``tight``:
        the prediction comes from a measured velocity over one frame (``max_deviation_*``)."""
        p = self.params
        pose = base_pose @ reg.T
        if not reg.ok:
            return pose, reg.why
        if reg.inlier_share < p.min_inlier_share:
            return pose, f"inlier share {reg.inlier_share:.2f} < {p.min_inlier_share}"
        if reg.rms_m > p.max_rms_m:
            return pose, f"ICP rms {reg.rms_m * 1e3:.1f} mm > {p.max_rms_m * 1e3:.1f} mm"
        if reg.conditioning < p.min_conditioning:
            return pose, f"degenerate geometry (conditioning {reg.conditioning:.1e} < {p.min_conditioning:.0e})"
        dt, dr = _motion(_inv(predicted) @ pose)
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

    def _find_manhattan(self, frame: FramePyramid, pose: np.ndarray) -> None:
        if self.params.manhattan_weight > 0 and self.manhattan is None:
            n = frame.levels[-1].N.reshape(-1, 3) @ pose[:3, :3].T.astype(np.float32)
            self.manhattan = manhattan_frame(n, self.params.manhattan_angle_deg)

    def _new_keyframe(
        self, frame: FramePyramid, color: Optional[np.ndarray], depth: np.ndarray, pose: np.ndarray, why: str,
        parent: int,
    ) -> None:
        """``parent``: the keyframe the pose was measured against (-1: unverified, a lost frame)."""
        self.ref, self.ref_pose = frame, pose
        self._find_manhattan(frame, pose)
        self.num_keyframes += 1
        self.keyframe_reasons[why] = self.keyframe_reasons.get(why, 0) + 1
        verified = parent < 0 and not self.keyframes or parent >= 0 and self.keyframes[parent].verified
        kf = Keyframe(self.frame_index, pose, parent, verified, last_used=self.frame_index)
        if self._keep:
            kf.pyramid = frame.with_finest_normals() if self.params.loop_closure.enabled else frame
            rp = self.params.relocalisation
            if rp.enabled and color is not None and verified:
                kf.image = reloc.KeyframeImage.of(color, depth)
                if not rp.lazy_features:
                    self._features(kf)
        self.keyframes.append(kf)
        self.anchor = len(self.keyframes) - 1
        self._trim_keyframes()

    def _trim_keyframes(self) -> None:
        """Bound the keyframe memory (see ``Keyframe``); nothing is dropped with loop closure on."""
        rp = self.params.relocalisation
        if self.params.loop_closure.enabled:
            return
        old = [k for k in range(len(self.keyframes)) if k != self.anchor and self.keyframes[k].pyramid is not None]
        for k in old:
            if not self.keyframes[k].target:  # never a relocalisation target
                self.keyframes[k].pyramid = None
        old = [k for k in old if self.keyframes[k].target]
        old.sort(key=lambda k: -self.keyframes[k].last_used)
        for k in old[max(rp.full_keyframes, 0):]:
            self.keyframes[k].pyramid = compact_pyramid(self.keyframes[k].pyramid)
        if rp.max_keyframes > 0:
            kept = [k for k, kf in enumerate(self.keyframes) if kf.target]
            while len(kept) > rp.max_keyframes:
                drop = self._most_redundant([k for k in kept if k != self.anchor], kept)
                self.keyframes[drop].features = self.keyframes[drop].pyramid = self.keyframes[drop].image = None
                kept.remove(drop)

    def _most_redundant(self, candidates: list[int], kept: list[int]) -> int:
        """Of ``candidates``, the keyframe nearest to another kept one (distance: translation
        over ``keyframe_translation_m`` plus rotation over ``keyframe_rotation_deg``); the older
        of the two goes."""
        p = self.params
        best, drop = float("inf"), candidates[0]
        for a in candidates:
            for b in kept:
                if b == a:
                    continue
                d = _inv(self.keyframes[a].pose) @ self.keyframes[b].pose
                dist = np.linalg.norm(d[:3, 3]) / p.keyframe_translation_m + rotation_deg(d) / p.keyframe_rotation_deg
                older = a if self.keyframes[a].last_used <= self.keyframes[b].last_used or b not in candidates else b
                if dist < best:
                    best, drop = dist, older
        return drop

    def _features(self, kf: Keyframe) -> Features:
        """The keyframe's ORB features, made from its kept image on first need."""
        if kf.features is None:
            kf.features = kf.image.features(self.camera, self.params.relocalisation, self.params.depth_min_m,
                                            self.params.depth_max_m)
            kf.image = None
        return kf.features

    def _relocalise(self, frame: FramePyramid, color: Optional[np.ndarray]) -> Optional[tuple[np.ndarray, int, str]]:
        """(pose, keyframe index, note) of a lost frame by ORB + PnP against the verified keyframes,
        refined by ICP against the best one; None when no keyframe gives a pose that PnP and ICP
        agree on and ICP's checks pass."""
        rp = self.params.relocalisation
        if color is None:
            return None
        cands = [(k, kf) for k, kf in enumerate(self.keyframes) if kf.target and kf.pyramid is not None]
        if not cands:
            return None
        query = reloc.frame_features(color, rp)
        ranked = reloc.rank_keyframes(query, [self._features(kf) for _, kf in cands], rp)
        for c, matches in ranked:
            k, kf = cands[c]
            T_q_k, inliers, _ = reloc.absolute_pose(query, kf.features, matches, self.camera, rp)
            if T_q_k is None:
                continue
            T_init = _inv(T_q_k)  # query -> keyframe: source -> reference
            reg = self.register(frame, kf.pyramid, T_init)
            _, why = self._check(reg, kf.pose, kf.pose @ reg.T)  # no motion prior after a jump
            d = _inv(T_init) @ reg.T
            if why or np.linalg.norm(d[:3, 3]) > rp.max_icp_disagreement_m or rotation_deg(d) > rp.max_icp_disagreement_deg:
                continue
            self.last_registration = reg
            kf.last_used = self.frame_index
            level = " (its coarse levels)" if kf.pyramid.levels[0] is None else ""
            note = f"{inliers} PnP inliers of {len(matches)} matches, keyframe of frame {kf.frame}{level}"
            return kf.pose @ reg.T, k, note
        return None

    def track(self, color: Optional[np.ndarray], depth: np.ndarray) -> tuple[np.ndarray, bool, float, str]:
        """(pose camera-to-world, lost, inlier share, note) of the next frame."""
        import numba

        # numba's thread count is per calling thread: set it for our kernels only.
        before = numba.get_num_threads()
        if before == self._threads:  # setting it costs ~30 us a call
            return self._track(color, depth)
        numba.set_num_threads(self._threads)
        try:
            return self._track(color, depth)
        finally:
            numba.set_num_threads(before)

    def _track(self, color: Optional[np.ndarray], depth: np.ndarray) -> tuple[np.ndarray, bool, float, str]:
        p = self.params
        self.frame_index += 1
        self.relocalised = False
        frame = self.prepare(color, depth)
        if self.ref is None:
            if frame.valid_share < p.min_valid_depth_share:
                raise _NoStart()
            self.prev_pose, self.prev = np.eye(4), frame
            self.gap, self.num_keyframes, self.prev_lost = 1, 0, False
            self._new_keyframe(frame, color, depth, np.eye(4), "first", -1)
            return np.eye(4), False, 1.0, ""
        step = self.velocity if self.gap == 1 else np.linalg.matrix_power(self.velocity, self.gap)
        predicted = self.prev_pose @ step
        if frame.valid_share < p.min_valid_depth_share:
            # Nothing to register; the keyframe stays (this frame could not anchor anything).
            self.prev_pose, self.gap, self.prev, self.prev_lost = predicted, 1, None, True
            return predicted, True, 0.0, f"only {frame.valid_share:.1%} of pixels have depth"
        tight = self.velocity_measured and self.gap == 1
        start = self._start_tight if tight else None
        reg = self.last_registration = self.register(
            frame, self.ref, _inv(self.ref_pose) @ predicted, self.ref_pose[:3, :3], self._stop, start
        )
        pose, why = self._check(reg, self.ref_pose, predicted, tight)
        kf_why = ""
        if why and self.prev is not None and self.prev is not self.ref and not self.prev_lost:
            # The keyframe may be too far by now: the previous frame is the nearest view.
            reg2 = self.register(frame, self.prev, _inv(self.prev_pose) @ predicted, self.prev_pose[:3, :3],
                                 self._stop, start)
            pose2, why2 = self._check(reg2, self.prev_pose, predicted, tight)
            if not why2:
                reg, pose, why, kf_why = reg2, pose2, "", "fallback"
                self.last_registration = reg2
        at_finest = False  # pose already from the finest level (no keyframe refinement needed)
        if why and self._stop > 0 and reg.ok:  # a registration that ran but failed a check
            # refine_keyframes: the coarse registration may have slid where the finest level
            # holds (oblique room, 1000 frames, frame 750: 12 cm along a wall at 160x120). Retry
            # once against the keyframe from the prediction with the two finest levels only: their
            # narrow gates (max_dist_m) keep them near the prediction.
            reg3 = self.register(frame, self.ref, _inv(self.ref_pose) @ predicted, self.ref_pose[:3, :3], 0, 1)
            pose3, why3 = self._check(reg3, self.ref_pose, predicted, tight)
            self.num_retried += 1
            if not why3:
                reg, pose, why, at_finest = reg3, pose3, "", True
                self.last_registration = reg3
                self.num_rescued += 1
        if why and self.params.relocalisation.enabled:
            found = self._relocalise(frame, color)
            if found is not None:
                # Back on a verified keyframe; the velocity of the last good frame is kept.
                pose, k, note = found
                self._new_keyframe(frame, color, depth, pose, "relocalised", k)
                self.prev_pose, self.gap, self.prev, self.prev_lost = pose, 1, frame, False
                self.relocalised, self.num_relocalised = True, self.num_relocalised + 1
                self.prev_relocalised = True
                return pose, False, self.last_registration.inlier_share, f"relocalised ({note}) after: {why}"
        if why:
            # Lost: keep the prediction (flagged, never silently wrong) and re-anchor on this
            # frame, so tracking goes on from here; the velocity of the last good frame is kept.
            self._new_keyframe(frame, color, depth, predicted, "lost", -1)
            self.prev_pose, self.gap, self.prev, self.prev_lost = predicted, 1, frame, True
            self.velocity_measured = False
            return predicted, True, reg.inlier_share, why
        rel_t, rel_r = _motion(_inv(self.ref_pose) @ pose)
        kf_why = kf_why or (
            "translation" if rel_t > p.keyframe_translation_m
            else "rotation" if rel_r > p.keyframe_rotation_deg
            else "overlap" if reg.overlap < p.keyframe_min_overlap
            else ""
        )
        if kf_why and self._stop > 0 and not at_finest:
            # refine_keyframes: the new keyframe's pose at the finest level, from the coarse one,
            # against the frame it was registered to (the keyframe, or the previous frame).
            base, base_pose = (self.prev, self.prev_pose) if kf_why == "fallback" else (self.ref, self.ref_pose)
            reg_f = self.register(frame, base, _inv(base_pose) @ pose, base_pose[:3, :3], 0, 0)
            pose_f, why_f = self._check(reg_f, base_pose, predicted, tight)
            if why_f:
                self.refine_failed += 1  # the coarse pose stays
            else:
                pose, reg = pose_f, reg_f
                self.last_registration = reg_f
                self.num_refined += 1
        if self.gap == 1:  # after skipped frames the last velocity is kept
            self.velocity = _inv(self.prev_pose) @ pose
            self.velocity_measured = not self.prev_lost and not self.prev_relocalised
        self.prev_relocalised = False
        if kf_why:
            self._new_keyframe(frame, color, depth, pose, kf_why, self.anchor)
        self.prev_pose, self.gap, self.prev, self.prev_lost = pose, 1, frame, False
        return pose, False, reg.inlier_share, ""

    def skip(self) -> None:
        """An invalid frame: the constant-velocity prediction spans one more frame."""
        self.frame_index += 1
        if self.prev_pose is not None:
            self.gap += 1


# The free-space share is a ratio over the frame: every 2nd row and column of 160x120 (4800 points)
# estimates it as well as all of them (the fast orbit of tests/test_icp_tracker.py: 11.5% against
# 11.2% from every point, the limit is 4%), at a quarter of the ~0.15 ms per frame.
_FREE_SPACE_STRIDE = 2


class _NoStart(Exception):
    pass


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


@dataclass
class ICPTrackingResult(TrackingResult):
    """``TrackingResult`` plus: ``relocalised`` (N,) frames recovered by relocalisation (not lost);
    ``keyframes`` the frame index of each keyframe; ``loops`` the keyframe pairs (earlier, later)
    that loop closure kept in the pose graph (empty when it is off or found none)."""

    relocalised: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    keyframes: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    loops: list = field(default_factory=list)


def track_icp(
    frames: Iterable[tuple[bool, np.ndarray, np.ndarray]],
    num_frames: int,
    camera: PinholeCamera,
    params: ICPParams = ICPParams(),
    progress: Optional[Callable[[int], None]] = None,
    prefetch: int = 4,
    on_frame: Optional[Callable[[int, np.ndarray, np.ndarray, np.ndarray], None]] = None,
) -> TrackingResult:
    """Track ``frames`` = iterable of (valid, color uint8 HxWx3, depth float32 metres) by ICP.

    ``on_frame(i, pose, color, depth)`` (optional) is called for each tracked frame as soon as its
    pose is known (the live mapping of ``tasks.mapping.live_fusion``); with loop closure on, the poses
    returned differ from those handed to it.

    ``frames`` is read ``prefetch`` frames ahead in a background thread (``tasks.geometry.frames.prefetch``:
    decoding off the tracker's critical path; 0 = read in this thread).

    Returns a ``tasks.tracking.poses.TrackingResult``: poses (N, 4, 4) camera-to-world with the first
    usable frame at identity, NaN for invalid frames (and frames before the first usable one);
    ``lost`` flags frames whose pose is the constant-velocity prediction because registration
    failed (``notes`` say why); ``seconds`` is the tracking time per frame (decoding excluded);
    ``fitness`` is the inlier share of the finest ICP level. A lost frame is first relocalised
    against the keyframes (``params.relocalisation``); with ``params.loop_closure.enabled`` the
    keyframe poses are optimised over loop edges at the end and every frame moves with the
    keyframe it was tracked against (the poses returned are the corrected ones).
    """
    tracker = ICPTracker(camera, params)
    poses = np.full((num_frames, 4, 4), np.nan)
    lost = np.zeros(num_frames, bool)
    relocalised = np.zeros(num_frames, bool)
    anchors = np.full(num_frames, -1)
    seconds = np.zeros(num_frames)
    fitness = np.zeros(num_frames)
    notes: list[str] = []
    started = False
    seen = [np.inf, -np.inf]  # valid depth (metres) of the frames read before tracking could start
    from tasks.geometry.frames import prefetch as read_ahead

    for i, (valid, color, depth) in enumerate(read_ahead(frames, prefetch)):
        if i >= num_frames:
            raise ValueError(f"icp tracker: more frames than num_frames={num_frames}")
        t0 = time.perf_counter()
        if valid:
            try:
                pose, lost[i], fitness[i], why = tracker.track(color, depth)
                poses[i], anchors[i], relocalised[i] = pose, tracker.anchor, tracker.relocalised
                started = True
                if why:
                    notes.append(f"frame {i} {'relocalised' if relocalised[i] else 'lost'}: {why}")
            except _NoStart:
                notes.append(f"frame {i}: too little depth to start tracking on")
                z = depth[np.isfinite(depth) & (depth > 0)]
                if z.size:
                    seen = [min(seen[0], float(z.min())), max(seen[1], float(z.max()))]
        else:
            tracker.skip()
        seconds[i] = time.perf_counter() - t0
        if on_frame is not None and valid and np.isfinite(poses[i, 0, 0]):
            on_frame(i, poses[i], color, depth)
        if progress:
            progress(1)
    if not started:
        why = (f"the depths it read lie in [{seen[0]:.3g}, {seen[1]:.3g}] m, and fewer than "
               f"{params.min_valid_depth_share:.0%} of a frame's pixels within [{params.depth_min_m:g}, "
               f"{params.depth_max_m:g}] m (tracker.icp.depth_min_m / depth_max_m)"
               if np.isfinite(seen[0]) else "no frame has a valid depth pixel")
        raise ValueError(f"icp tracker: the sequence has no valid frame with depth to start from: {why}; "
                         "check dataset.depth_scale (raw depth units per metre; null = the format's own)")
    loops: list = []
    if params.loop_closure.enabled:
        t0 = time.perf_counter()
        kfs = tracker.keyframes
        old = np.stack([kf.pose for kf in kfs])
        import numba

        before = numba.get_num_threads()
        numba.set_num_threads(tracker._threads)  # as in track(): the tracker's thread count
        try:
            lc = close_loops(old, [kf.pyramid for kf in kfs], [kf.parent for kf in kfs], tracker.register,
                             params.loop_closure)
        finally:
            numba.set_num_threads(before)
        poses = correct_poses(poses, anchors, old, lc.keyframe_poses)
        loops = [(int(kfs[a].frame), int(kfs[b].frame)) for a, b in lc.kept]
        seconds[-1] += time.perf_counter() - t0  # the optimisation runs once, after the last frame
        notes.append(f"loop closure: {len(lc.candidates)} candidates, {len(lc.verified)} verified by ICP, "
                     f"{len(lc.kept)} kept by the pose graph ({time.perf_counter() - t0:.2f} s)")
    why = ", ".join(f"{k} {v}" for k, v in sorted(tracker.keyframe_reasons.items()))
    refined = (f"; {tracker.num_refined} keyframes refined at the finest level ({tracker.refine_failed} refinements "
               f"failed the checks: coarse pose kept); {tracker.num_rescued} of {tracker.num_retried} failed frames "
               "passed when registered again at the finest levels") if params.refine_keyframes else ""
    notes.append(f"{tracker.num_keyframes} keyframes ({why or 'first only'}), {int(lost.sum())} frames lost, "
                 f"{int(relocalised.sum())} relocalised{refined}")
    return ICPTrackingResult(poses, lost, seconds, fitness, notes, relocalised,
                             np.array([kf.frame for kf in tracker.keyframes], int), loops)
