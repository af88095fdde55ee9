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
2. Registration (``tasks.tracking.icp_registration``, which describes it): Gauss-Newton on SE(3),
   coarse to fine, of the frame (source) to the current keyframe (reference), point to plane, from
   the constant-velocity prediction; once the velocity was measured, a frame starts one level
   finer (``skip_coarsest_level``). Optional terms, all off by default: photometric, a Manhattan
   rotation prior and plane-to-plane constraints.
3. Checks (``icp_registration.check``): a frame is lost when it has too little depth, too small an
   inlier share, too large a residual, a degenerate Hessian, a result too far from the prediction
   or too much of the frame in the keyframe's free space (ICP sliding along a surface that maps
   onto itself, such as a sphere orbited about its centre). A failed registration to the keyframe
   is retried against the previous frame (the nearest view), then (``refine_keyframes``) against
   the keyframe again from the prediction with the two finest levels only; if that fails too, it
   is relocalised against the verified keyframes (``tasks.tracking.relocalisation``: ORB + RANSAC
   PnP, then ICP, both must agree); if that fails, the frame keeps the predicted pose, is flagged
   lost (never silently wrong) and tracking re-anchors on it. Keyframes anchored on a lost frame
   are not relocalisation targets.
4. Keyframe switch after ``keyframe_translation_m`` / ``keyframe_rotation_deg`` of motion from the
   keyframe or when less than ``keyframe_min_overlap`` of the frame lands on it: drift
   accumulates only at keyframe changes, not every frame.
5. Optionally (``loop_closure.enabled``), after the last frame: loops between keyframes verified by
   ICP and a pose graph (``tasks.tracking.loop_closure``); every frame moves with its keyframe.

The tracker is given colour and depth only, never ground truth. The first valid frame defines the
world frame (identity pose).

This module is the tracker loop; the settings are in ``tasks.tracking.icp_params`` (threads: see
``ICPParams.num_threads``), the keyframes and relocalisation against them in
``tasks.tracking.icp_keyframes``, the kernels in ``tasks.tracking.icp_kernels`` and ``icp_photometric``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Iterable, Optional

import numpy as np

from tasks.geometry.camera import PinholeCamera
from tasks.tracking.icp_frames import FramePyramid, build_pyramid
from tasks.tracking.icp_keyframes import Keyframe, KeyframeStore
from tasks.tracking.icp_params import ICPParams
from tasks.tracking.icp_registration import Registration, check, motion, register, rigid_inverse
from tasks.tracking.icp_structure import manhattan_frame
from tasks.tracking.loop_closure import close_tracked_loops
from tasks.tracking.poses import TrackingResult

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
        self.last_registration: Optional[Registration] = None  # for diagnostics
        self.manhattan: Optional[np.ndarray] = None  # world Manhattan axes (columns), once found
        self._rows: dict = {}  # per-row sum buffers of the registrations
        self.store = KeyframeStore(camera, params)
        self.frame_index = -1  # of the frame being tracked (track and skip calls so far - 1)
        self.relocalised = False  # whether the last frame was relocalised
        self.num_relocalised = 0
        self.finest_downsample = params.finest_halvings(camera.width)
        self._stop = 1 if params.refine_keyframes else 0  # finest level of ordinary frames
        # First level of frames with a measured velocity (skip_coarsest_level), None: the coarsest.
        n = params.pyramid_levels
        self._start_tight = n - 2 if params.skip_coarsest_level and n - 2 >= self._stop + 1 else None
        self.num_refined = 0  # keyframes refined at the finest level (refine_keyframes)
        self.refine_failed = 0  # ... whose refinement failed the checks (the coarse pose kept)
        self.num_retried = 0  # failed ordinary frames registered again at the finest levels (refine_keyframes)
        self.num_rescued = 0  # ... whose retry passed the checks
        self._compiled_levels = True  # depth-only levels in one numba call (False: the Python loop, for comparisons)

    @property
    def keyframes(self) -> list[Keyframe]:
        return self.store.keyframes

    @property
    def anchor(self) -> int:
        """The keyframe the last frame's pose is relative to (index into ``keyframes``)."""
        return self.store.anchor

    def prepare(self, color: Optional[np.ndarray], depth: np.ndarray) -> FramePyramid:
        """The pyramid (vertex, normal and, for the photometric term, intensity maps) of a frame."""
        p = self.params
        return build_pyramid(
            color, depth, self.camera, p.pyramid_levels, self.finest_downsample, p.depth_min_m, p.depth_max_m,
            p.edge_rel_diff, p.photometric_weight > 0, p.refine_keyframes,
        )

    def register(
        self, src: FramePyramid, ref: FramePyramid, T_init: np.ndarray, R_wr: Optional[np.ndarray] = None,
        stop: int = 0, start: Optional[int] = None,
    ) -> Registration:
        """``icp_registration.register`` with this tracker's settings, Manhattan frame and buffers."""
        return register(self.params, src, ref, T_init, R_wr, stop, start, self.manhattan, self._rows,
                        self._compiled_levels)

    def _check(
        self, reg: Registration, base_pose: np.ndarray, predicted: np.ndarray, tight: bool = False
    ) -> tuple[np.ndarray, str]:
        return check(self.params, reg, base_pose, predicted, tight)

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
        self.store.add(self.frame_index, frame, color, depth, pose, parent)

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
        reg, pose, why, kf_why, at_finest = self._register_frame(frame, predicted, tight)
        if why and self.params.relocalisation.enabled:
            found = self.store.relocalise(frame, color, self.frame_index, self.register, self._check)
            if found is not None:
                # Back on a verified keyframe; the velocity of the last good frame is kept.
                pose, k, note, self.last_registration = found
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
        return self._accept(frame, color, depth, reg, pose, predicted, tight, kf_why, at_finest)

    def _register_frame(
        self, frame: FramePyramid, predicted: np.ndarray, tight: bool
    ) -> tuple[Registration, np.ndarray, str, str, bool]:
        """(registration, pose, why it is lost or "", "fallback" when it is to the previous frame,
        whether the pose is from the finest level) of a frame: against the keyframe, else the
        previous frame, else (refine_keyframes) the keyframe again at the two finest levels."""
        start = self._start_tight if tight else None
        reg = self.last_registration = self.register(
            frame, self.ref, rigid_inverse(self.ref_pose) @ predicted, self.ref_pose[:3, :3], self._stop, start
        )
        pose, why = self._check(reg, self.ref_pose, predicted, tight)
        kf_why = ""
        if why and self.prev is not None and self.prev is not self.ref and not self.prev_lost:
            # The keyframe may be too far by now: the previous frame is the nearest view.
            reg2 = self.register(frame, self.prev, rigid_inverse(self.prev_pose) @ predicted, self.prev_pose[:3, :3],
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
            reg3 = self.register(frame, self.ref, rigid_inverse(self.ref_pose) @ predicted, self.ref_pose[:3, :3], 0, 1)
            pose3, why3 = self._check(reg3, self.ref_pose, predicted, tight)
            self.num_retried += 1
            if not why3:
                reg, pose, why, at_finest = reg3, pose3, "", True
                self.last_registration = reg3
                self.num_rescued += 1
        return reg, pose, why, kf_why, at_finest

    def _accept(
        self, frame: FramePyramid, color: Optional[np.ndarray], depth: np.ndarray, reg: Registration,
        pose: np.ndarray, predicted: np.ndarray, tight: bool, kf_why: str, at_finest: bool,
    ) -> tuple[np.ndarray, bool, float, str]:
        """A tracked frame: a new keyframe when it moved far enough from the current one (its pose
        then refined at the finest level), the velocity updated."""
        p = self.params
        rel_t, rel_r = motion(rigid_inverse(self.ref_pose) @ pose)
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
            reg_f = self.register(frame, base, rigid_inverse(base_pose) @ pose, base_pose[:3, :3], 0, 0)
            pose_f, why_f = self._check(reg_f, base_pose, predicted, tight)
            if why_f:
                self.refine_failed += 1  # the coarse pose stays
            else:
                pose, reg = pose_f, reg_f
                self.last_registration = reg_f
                self.num_refined += 1
        if self.gap == 1:  # after skipped frames the last velocity is kept
            self.velocity = rigid_inverse(self.prev_pose) @ pose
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


class _NoStart(Exception):
    """No frame to start tracking on yet (too little depth)."""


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
        raise _no_start_error(seen, params)
    loops: list = []
    if params.loop_closure.enabled:
        t0 = time.perf_counter()
        poses, loops, note = close_tracked_loops(tracker.keyframes, poses, anchors, tracker.register,
                                                 params.loop_closure, tracker._threads)
        seconds[-1] += time.perf_counter() - t0  # the optimisation runs once, after the last frame
        notes.append(note + f" ({time.perf_counter() - t0:.2f} s)")
    notes.append(_summary(tracker, lost, relocalised))
    return ICPTrackingResult(poses, lost, seconds, fitness, notes, relocalised,
                             np.array([kf.frame for kf in tracker.keyframes], int), loops)


def _no_start_error(seen: list, params: ICPParams) -> ValueError:
    """The error of a sequence without a frame to start on; ``seen``: the [min, max] valid depth read."""
    why = (f"the depths it read lie in [{seen[0]:.3g}, {seen[1]:.3g}] m, and fewer than "
           f"{params.min_valid_depth_share:.0%} of a frame's pixels within [{params.depth_min_m:g}, "
           f"{params.depth_max_m:g}] m (tracker.icp.depth_min_m / depth_max_m)"
           if np.isfinite(seen[0]) else "no frame has a valid depth pixel")
    return ValueError(f"icp tracker: the sequence has no valid frame with depth to start from: {why}; "
                      "check dataset.depth_scale (raw depth units per metre; null = the format's own)")


def _summary(tracker: ICPTracker, lost: np.ndarray, relocalised: np.ndarray) -> str:
    """The run's last note: keyframes and why they were made, frames lost, relocalised, refined."""
    why = ", ".join(f"{k} {v}" for k, v in sorted(tracker.keyframe_reasons.items()))
    refined = (f"; {tracker.num_refined} keyframes refined at the finest level ({tracker.refine_failed} refinements "
               f"failed the checks: coarse pose kept); {tracker.num_rescued} of {tracker.num_retried} failed frames "
               "passed when registered again at the finest levels") if tracker.params.refine_keyframes else ""
    return (f"{tracker.num_keyframes} keyframes ({why or 'first only'}), {int(lost.sum())} frames lost, "
            f"{int(relocalised.sum())} relocalised{refined}")
