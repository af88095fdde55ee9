"""Pose estimation step: a camera pose for every frame, from an RGB-D tracker, ground truth or a file.

Trackers never see ground-truth fields: ``track_rgbd_odometry`` gets colour, depth and the camera
only. The paper uses Manhattan-SLAM; any tracker may stand in. The default here is Open3D's tensor
multi-scale hybrid (photometric + geometric) RGB-D odometry run frame-to-keyframe: each frame is
registered to the current reference frame (not the previous frame), so drift accumulates only when
the reference changes. Its iteration counts default to (20, 10, 5), which DESIGN.md measured to
halve the ATE of Open3D's defaults (10, 5, 3).
"""

from __future__ import annotations

import contextlib
import ctypes
import time
from dataclasses import dataclass, field
from typing import Callable, Iterable, Iterator, Optional

import numpy as np

from tasks.geometry.camera import PinholeCamera
from tasks.metrics.trajectory import associate, rotation_angle

VERSION = "2"


@dataclass(frozen=True)
class OdometryParams:
    scale: float = 0.5  # track at this fraction of the input resolution (0.5: 640x480 -> 320x240)
    iterations: tuple[int, ...] = (20, 10, 5)  # coarse to fine
    depth_max: float = 4.0  # metres; farther depth is ignored
    depth_outlier_trunc: float = 0.07  # metres: correspondence gate of the geometric term
    method: str = "hybrid"  # hybrid | point_to_plane | intensity
    keyframe_translation_m: float = 0.10  # re-anchor the reference after this much motion ...
    keyframe_rotation_deg: float = 10.0  # ... or this much rotation
    min_fitness: float = 0.3  # below: the frame is lost (too few inlier correspondences)
    max_jump_m: float = 0.25  # a correction this far from the constant-velocity prediction is lost too
    reanchor_after: int = 3  # lost this many frames in a row: restart tracking from the current frame
    # Open3D's OpenMP threads while it tracks (0: all cores). Unset, OpenMP takes every core, and
    # on a loaded 2-core machine that ran at 0.8 fps; one thread leaves the other core to mapping,
    # as tracker.icp.num_threads does.
    num_threads: int = 1


@dataclass
class TrackingResult:
    """poses: (N, 4, 4) camera-to-world (NaN for frames not tracked); lost: (N,) bool; seconds:
    (N,) per-frame tracking time; fitness: (N,) odometry inlier share (1 for the first frame)."""

    poses: np.ndarray
    lost: np.ndarray
    seconds: np.ndarray
    fitness: np.ndarray
    notes: list[str] = field(default_factory=list)


def rotation_deg(T: np.ndarray) -> float:
    """Rotation angle in degrees of a 4x4 pose or its 3x3 rotation block."""
    return float(np.degrees(rotation_angle(T[:3, :3])))


@contextlib.contextmanager
def openmp_threads(n: int) -> Iterator[None]:
    """OpenMP's thread count for parallel regions started from this thread (Open3D's kernels:
    ``omp_get_max_threads`` sizes them) set to ``n`` (0: all cores), and restored after. The
    setting is per calling thread. Nothing happens where no libgomp is loaded."""
    if n < 0:
        raise ValueError(f"tracker.odometry.num_threads must be >= 0 (0: all cores), got {n}")
    try:
        gomp = ctypes.CDLL("libgomp.so.1")  # the soname Open3D links: the copy already loaded
    except OSError:
        yield
        return
    before = gomp.omp_get_max_threads()
    gomp.omp_set_num_threads(n if n > 0 else gomp.omp_get_num_procs())
    try:
        yield
    finally:
        gomp.omp_set_num_threads(before)


class _Odometry:
    """Open3D's tensor multi-scale RGB-D odometry at ``params.scale`` of the input resolution."""

    def __init__(self, camera: PinholeCamera, params: OdometryParams):
        import open3d as o3d

        self.o3d = o3d
        odo = o3d.t.pipelines.odometry
        self.method = {"hybrid": odo.Method.Hybrid, "point_to_plane": odo.Method.PointToPlane,
                       "intensity": odo.Method.Intensity}[params.method]  # fmt: skip
        self.criteria = [odo.OdometryConvergenceCriteria(int(n)) for n in params.iterations]
        self.camera = camera
        self.size = int(round(camera.width * params.scale)), int(round(camera.height * params.scale))
        self.K = o3d.core.Tensor(camera.scaled(*self.size).K)
        self.loss = odo.OdometryLossParams(depth_outlier_trunc=float(params.depth_outlier_trunc))
        self.params = params

    def image(self, color: np.ndarray, depth: np.ndarray):
        """The frame as Open3D's RGBD image at the odometry's resolution."""
        import cv2

        o3d = self.o3d
        if self.size != (self.camera.width, self.camera.height):
            color = cv2.resize(color, self.size, interpolation=cv2.INTER_AREA)
            depth = cv2.resize(depth, self.size, interpolation=cv2.INTER_NEAREST)
        # Native byte order: Open3D rejects the explicit '<f' buffers that Zarr returns.
        return o3d.t.geometry.RGBDImage(
            o3d.t.geometry.Image(np.ascontiguousarray(color, dtype=np.uint8)),
            o3d.t.geometry.Image(np.ascontiguousarray(depth, dtype=np.float32)),
        )

    def register(self, img, ref_img, ref_pose: np.ndarray, predicted: np.ndarray) -> tuple[np.ndarray, float]:
        """(pose camera-to-world, fitness) of ``img`` registered to the reference from the
        ``predicted`` pose; a NaN pose and fitness 0 where Open3D finds nothing to register."""
        o3d = self.o3d
        init = np.linalg.inv(ref_pose) @ predicted  # current -> reference
        try:
            res = o3d.t.pipelines.odometry.rgbd_odometry_multi_scale(
                img, ref_img, self.K, o3d.core.Tensor(np.ascontiguousarray(init, dtype=np.float64)), 1.0,
                self.params.depth_max, self.criteria, self.method, self.loss,
            )  # fmt: skip
        except RuntimeError:  # Open3D raises on a singular system (nothing to register)
            return np.full((4, 4), np.nan), 0.0
        T_ref_cur = res.transformation.numpy().astype(np.float64)
        return ref_pose @ T_ref_cur, float(res.fitness)


def track_rgbd_odometry(
    frames: Iterable[tuple[bool, np.ndarray, np.ndarray]],
    num_frames: int,
    camera: PinholeCamera,
    params: OdometryParams = OdometryParams(),
    progress: Optional[Callable[[int], None]] = None,
    on_frame: Optional[Callable[[int, np.ndarray, np.ndarray, np.ndarray], None]] = None,
) -> TrackingResult:
    """Track ``frames`` = iterable of (valid, color uint8 HxWx3, depth float32 metres).

    The first valid frame defines the world frame (identity pose). Invalid frames get NaN poses.
    ``on_frame(i, pose, color, depth)`` (optional) gets each tracked frame as soon as its pose is
    known (the live mapping of ``tasks.mapping.live_fusion``).
    """
    odometry = _Odometry(camera, params)
    poses = np.full((num_frames, 4, 4), np.nan)
    lost = np.zeros(num_frames, bool)
    seconds = np.zeros(num_frames)
    fitness = np.zeros(num_frames)
    ref_img, ref_pose = None, None
    prev_pose, velocity = None, np.eye(4)  # velocity: last frame-to-frame motion (camera frame)
    streak = 0  # frames lost in a row
    with openmp_threads(params.num_threads):
        for i, (valid, color, depth) in enumerate(frames):
            t0 = time.perf_counter()
            if valid:
                img = odometry.image(color, depth)
                if ref_img is None:
                    pose, fit = np.eye(4), 1.0
                else:
                    predicted = prev_pose @ velocity
                    pose, fit = odometry.register(img, ref_img, ref_pose, predicted)
                    jump = np.linalg.norm(pose[:3, 3] - predicted[:3, 3]) if np.all(np.isfinite(pose)) else np.inf
                    if fit < params.min_fitness or jump > params.max_jump_m:
                        # Lost: keep the prediction and flag it (never silently wrong: the flag reaches
                        # metrics.json). The next frames are tried against the last good reference;
                        # after `reanchor_after` lost frames in a row tracking restarts from here.
                        pose, lost[i] = predicted, True
                streak = streak + 1 if lost[i] else 0
                if prev_pose is not None and not lost[i]:
                    velocity = np.linalg.inv(prev_pose) @ pose
                elif lost[i]:
                    velocity = np.eye(4)
                if _new_reference(ref_pose, pose, bool(lost[i]), streak, params):
                    ref_img, ref_pose = img, pose
                poses[i], fitness[i], prev_pose = pose, fit, pose
            seconds[i] = time.perf_counter() - t0
            if on_frame is not None and valid:
                on_frame(i, poses[i], color, depth)
            if progress:
                progress(1)
    if ref_img is None:
        raise ValueError("tracking: the sequence has no valid frame to start from")
    return TrackingResult(poses, lost, seconds, fitness)


def _new_reference(ref_pose: Optional[np.ndarray], pose: np.ndarray, lost: bool, streak: int,
                   params: OdometryParams) -> bool:
    """Whether the frame at ``pose`` becomes the reference: the first one, after ``reanchor_after``
    lost frames in a row, or a tracked frame that moved or turned far enough from the reference."""
    if ref_pose is None or streak >= params.reanchor_after:
        return True
    rel = np.linalg.inv(ref_pose) @ pose
    return not lost and (np.linalg.norm(rel[:3, 3]) > params.keyframe_translation_m
                         or rotation_deg(rel) > params.keyframe_rotation_deg)


def poses_from_trajectory(
    frame_stamps: np.ndarray,
    file_stamps: Optional[np.ndarray],
    file_poses: np.ndarray,
    max_difference_s: float = 0.02,
    source: str = "trajectory",
) -> tuple[np.ndarray, int]:
    """Poses per frame from an imported trajectory (TUM text, ScanNet ``pose/``, Redwood ``.log``).

    With timestamps, frames are associated as TUM does (within ``max_difference_s``); without, the
    file must have exactly one pose per frame. Returns (N, 4, 4) poses (NaN where none) and the
    number of frames left without a pose.
    """
    n = len(frame_stamps)
    poses = np.full((n, 4, 4), np.nan)
    if file_stamps is None:
        if len(file_poses) != n:
            raise ValueError(f"{source}: has {len(file_poses)} poses but the sequence has {n} frames (and no timestamps to associate)")
        poses[:] = file_poses
    else:
        ia, ib = associate(frame_stamps, file_stamps, max_difference=max_difference_s)
        poses[ia] = file_poses[ib]
    missing = int(np.sum(~np.all(np.isfinite(poses.reshape(n, -1)), axis=1)))
    if missing == n:
        raise ValueError(f"{source}: no pose could be associated with any of the {n} frames")
    return poses, missing
