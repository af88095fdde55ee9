"""Frames step (ingest): checks each frame of a sequence and brings colour and labels into the depth
camera, so every later step reads registered RGB-D pairs of one camera from the store.

Why the depth camera: tracking and TSDF fusion need depth at full fidelity; colour is resampled
(bilinear) and labels (nearest) onto depth pixels. ScanNet's 1296x968 colour thus becomes 640x480.
"""

from __future__ import annotations

import collections
import queue
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Iterable, Iterator, Optional, TypeVar

import numpy as np

from tasks.geometry.camera import is_rigid
from tasks.geometry.sequence import Frame, RGBDSequence

VERSION = "1"

T = TypeVar("T")


@dataclass
class CheckedFrame:
    """A frame in the depth camera. ``problem`` is None for a usable frame, else why it is not."""

    color: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32 metres, 0 = invalid
    gt_pose: np.ndarray  # (4, 4) float64, NaN when unknown or invalid
    labels: Optional[np.ndarray]
    instances: Optional[np.ndarray]
    problem: Optional[str] = None
    gt_pose_problem: Optional[str] = None


def _warp_maps(seq: RGBDSequence, depth: np.ndarray) -> Optional[tuple[np.ndarray, np.ndarray]]:
    """Colour-image sample coordinates for every depth pixel (None when the cameras are the same)."""
    dc, cc = seq.depth_camera, seq.color_camera
    if seq.depth_to_color is None and dc == cc:
        return None
    v, u = np.mgrid[0 : dc.height, 0 : dc.width].astype(np.float64)
    if seq.depth_to_color is None:
        # Registered cameras that differ only in intrinsics: a pure homography K_c K_d^-1.
        xs, ys = (u - dc.cx) / dc.fx, (v - dc.cy) / dc.fy
        return (xs * cc.fx + cc.cx).astype(np.float32), (ys * cc.fy + cc.cy).astype(np.float32)
    z = np.where(depth > 0, depth, 1.0).astype(np.float64)
    p = np.stack([(u - dc.cx) / dc.fx * z, (v - dc.cy) / dc.fy * z, z], -1).reshape(-1, 3)
    T = seq.depth_to_color
    q = p @ T[:3, :3].T + T[:3, 3]
    mu = (cc.fx * q[:, 0] / q[:, 2] + cc.cx).reshape(depth.shape)
    mv = (cc.fy * q[:, 1] / q[:, 2] + cc.cy).reshape(depth.shape)
    return mu.astype(np.float32), mv.astype(np.float32)


def register_to_depth(seq: RGBDSequence, frame: Frame) -> tuple[np.ndarray, Optional[np.ndarray], Optional[np.ndarray]]:
    """Colour, labels and instances of ``frame`` resampled onto the depth camera's pixels."""
    import cv2

    maps = _warp_maps(seq, frame.depth)
    if maps is None:
        return frame.color, frame.labels, frame.instances
    mu, mv = maps
    color = cv2.remap(frame.color, mu, mv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)

    def nearest(img: Optional[np.ndarray]) -> Optional[np.ndarray]:
        if img is None:
            return None
        # remap has no int32 nearest for all dtypes: index directly.
        ui = np.clip(np.rint(mu).astype(np.int64), 0, img.shape[1] - 1)
        vi = np.clip(np.rint(mv).astype(np.int64), 0, img.shape[0] - 1)
        out = img[vi, ui]
        outside = (mu < -0.5) | (mv < -0.5) | (mu > img.shape[1] - 0.5) | (mv > img.shape[0] - 0.5)
        out[outside] = 0
        return out

    return color, nearest(frame.labels), nearest(frame.instances)


def check_frame(seq: RGBDSequence, frame: Frame) -> CheckedFrame:
    """Validate one frame and register it to the depth camera.

    Hard errors (wrong image sizes or dtypes) raise ``ValueError`` naming the frame's source.
    Unusable but well-formed frames (an all-zero depth) come back with ``problem`` set, so the
    caller can skip them with a warning and count them. An invalid ground-truth pose (non-finite,
    as ScanNet marks it with -inf, or non-rigid) is set to NaN with ``gt_pose_problem`` set.
    """
    where = f"{seq.dataset}/{seq.name} frame {frame.index} ({frame.source or 'no file'})"
    if frame.color.dtype != np.uint8 or frame.color.ndim != 3 or frame.color.shape[2] != 3:
        raise ValueError(f"{where}: colour must be HxWx3 uint8, got {frame.color.dtype} {frame.color.shape}")
    seq.color_camera.check_image(frame.color, f"{where}: colour")
    seq.depth_camera.check_image(frame.depth, f"{where}: depth")
    depth = np.asarray(frame.depth, dtype=np.float32)
    bad = ~np.isfinite(depth) | (depth < 0)
    if bad.any():
        depth = np.where(bad, 0.0, depth).astype(np.float32)  # NaN / inf / negative = invalid
    gt_pose, pose_problem = np.full((4, 4), np.nan), None
    if frame.pose is not None:
        if not np.all(np.isfinite(frame.pose)):
            pose_problem = "ground-truth pose is not finite (invalid in the dataset)"
        elif not is_rigid(frame.pose):
            pose_problem = "ground-truth pose is not rigid"
        else:
            gt_pose = np.asarray(frame.pose, dtype=np.float64)
    color, labels, instances = register_to_depth(seq, frame)
    problem = None if np.any(depth > 0) else "depth has no valid pixel (all zero)"
    return CheckedFrame(color, depth, gt_pose, labels, instances, problem, pose_problem)


READ_ERRORS = (ValueError, FileNotFoundError, OSError)


def _read_checked(seq: RGBDSequence, i: int) -> tuple[int, Optional[Frame], Optional[CheckedFrame], Optional[Exception]]:
    try:
        frame = seq[i]
        return i, frame, check_frame(seq, frame), None
    except READ_ERRORS as e:
        return i, None, None, e


def read_checked_frames(seq: RGBDSequence, workers: int = 1) -> Iterator[tuple[int, Optional[Frame], Optional[CheckedFrame], Optional[Exception]]]:
    """``(i, frame, check_frame(seq, frame), None)`` for every frame of ``seq`` in order, or
    ``(i, None, None, error)`` where reading or checking frame i raised one of ``READ_ERRORS``
    (the caller decides whether that ends the run or skips the frame). Made to run inside
    ``prefetch``: a frame is read, rendered and checked in its thread while the caller stores
    the previous one. ``workers`` > 1 reads that many frames at once on threads (at most
    ``workers`` ahead of the one yielded), for sequences whose frames may be read concurrently."""
    if workers <= 1:
        for i in range(len(seq)):
            yield _read_checked(seq, i)
        return
    with ThreadPoolExecutor(workers, thread_name_prefix="frames") as pool:
        pending: collections.deque = collections.deque()
        for i in range(len(seq)):
            pending.append(pool.submit(_read_checked, seq, i))
            if len(pending) >= workers:
                yield pending.popleft().result()
        while pending:
            yield pending.popleft().result()


def prefetch(items: Iterable[T], size: int = 4, stats: Optional[dict] = None) -> Iterator[T]:
    """``items`` read ahead in a background thread, at most ``size`` items ahead (bounded memory).

    Takes frame reading and decoding (Zarr's zstd, PNG/JPEG) off the consumer's critical path:
    the consumer (a tracker, a fusion loop) gets each item when it asks for it if the reader kept
    up. ``size`` <= 0 iterates ``items`` in the caller's thread. An exception of the reader is
    raised in the consumer at the item where it happened; closing the returned iterator early
    stops the reader. ``items`` is consumed from one other thread only, so a plain generator over
    a store is fine. ``stats`` (optional) gets ``read_s`` / ``read_cpu_s`` (the reader thread's
    wall and CPU time producing items) and ``wait_s`` (the consumer's time blocked on the reader:
    what the reading still costs the critical path).
    """
    if size <= 0:
        yield from items
        return
    q: queue.Queue = queue.Queue(maxsize=size)
    stop = threading.Event()
    st = stats if stats is not None else {}
    st.update(read_s=0.0, read_cpu_s=0.0, wait_s=0.0)

    def put(x) -> bool:
        while not stop.is_set():
            try:
                q.put(x, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def run() -> None:
        c0, t0 = time.thread_time(), time.perf_counter()
        try:
            it = iter(items)
            while True:
                t1 = time.perf_counter()
                try:
                    x = next(it)
                except StopIteration:
                    break
                st["read_s"] += time.perf_counter() - t1
                if not put((0, x)):
                    return
            put((1, None))
        except BaseException as e:  # handed to the consumer
            put((2, e))
        finally:
            st["read_cpu_s"] = time.thread_time() - c0
            st["reader_wall_s"] = time.perf_counter() - t0

    th = threading.Thread(target=run, name="prefetch", daemon=True)
    th.start()
    try:
        while True:
            t0 = time.perf_counter()
            kind, x = q.get()
            st["wait_s"] += time.perf_counter() - t0
            if kind == 1:
                break
            if kind == 2:
                raise x
            yield x
    finally:
        stop.set()
        th.join()
