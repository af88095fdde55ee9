"""TSDF fusion beside the tracker: the paper's mapping thread, for the pose step of the flow.

``LiveFusion`` takes each frame as soon as the tracker has its pose (``submit``) and fuses it while
the tracker goes on with the next one; ``finish`` returns the mesh and the poses it fused with. The
flow's TSDF step adopts that result only when those poses are the ones the pose step committed
(no loop closure moved them afterwards, same TSDF parameters): the TSDF artifact is always the
fusion of the committed poses, whichever way it was computed (``flows.steps.compute_tsdf``).

Two layouts (DESIGN.md "Mapping threads" has the measurements):

* ``process``: the volume lives in a child process (its own GIL) that reads the frames the parent
  already decoded from ``slots`` shared-memory buffers (colour uint8 HxWx3, then depth float32
  HxW); only (slot, frame, pose) cross a queue. ``benchmarks/mapping.py`` measured 43.1 fps end to
  end for 1000 frames at 2 cm against 28.5 fps for the threaded layout (README).
* ``thread``: the volume in a thread of this process (the numba kernels and Open3D release the GIL,
  the Python between them does not). The fallback where a process may not start children (a
  daemonic worker, e.g. a Dask worker process).

A child outlives nothing: it polls its parent and quits when the parent has died (a killed run),
and the parent stops it on any error. Shared memory is unlinked by the parent on every path (and
by Python's resource tracker if the parent is killed).
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import queue
import resource
import threading
import time
import traceback
from dataclasses import dataclass
from typing import Optional

import numpy as np

from tasks.geometry.camera import PinholeCamera
from tasks.mapping.tsdf_mesh import FusionResult, Mesh, TSDFParams, TSDFVolume

MODES = ("process", "thread")
_POLL_S = 0.5  # how often a blocked side checks that the other is still alive


@dataclass
class LiveResult:
    """What a live fusion produced: the fusion (mesh, counts, times), the pose each frame was
    fused with (NaN where none was submitted), the TSDF parameters, and how it ran."""

    fusion: FusionResult
    poses: np.ndarray
    params: TSDFParams
    mode: str
    wait_seconds: float  # the tracker's time blocked on the fusion (it was ``slots`` frames behind)
    fusion_cpu_seconds: Optional[float] = None  # the child's CPU time (process mode)
    fusion_peak_rss_bytes: Optional[int] = None  # the child's peak resident memory (process mode)

    def matches(self, poses: np.ndarray, params: TSDFParams) -> bool:
        """True if this is the fusion of exactly ``poses`` (every finite one) with ``params``."""
        return params == self.params and self.poses.shape == poses.shape and np.array_equal(self.poses, poses, equal_nan=True)


def can_start_processes() -> bool:
    """False in a daemonic process (a process pool's or Dask's worker): it may not have children."""
    return not multiprocessing.current_process().daemon


class LiveFusion:
    """Fuse frames while they are tracked: ``submit(i, pose, color, depth)`` per frame, then
    ``finish()``. Use as a context manager: leaving it without ``finish`` (an error, an interrupt)
    stops the fusion and frees its memory."""

    def __init__(self, camera: PinholeCamera, params: TSDFParams, num_frames: int, mode: str = "process", slots: int = 8):
        if mode not in MODES:
            raise ValueError(f"live fusion mode must be one of {MODES}, got {mode!r}")
        if slots < 1:
            raise ValueError(f"live fusion needs at least one frame slot, got {slots}")
        self.camera, self.params, self.mode = camera, params, mode
        self.poses = np.full((num_frames, 4, 4), np.nan)
        self.wait_seconds = 0.0
        self._done = False
        h, w = camera.height, camera.width
        if mode == "process":
            from multiprocessing import shared_memory

            self._shms = [shared_memory.SharedMemory(create=True, size=h * w * 7) for _ in range(slots)]
            self._views = [_slot_views(m, h, w) for m in self._shms]
            ctx = multiprocessing.get_context("spawn")  # fork would copy the tracker's threads' locks
            self._work, self._free, self._out = ctx.Queue(), ctx.Queue(), ctx.Queue()
            for k in range(slots):
                self._free.put(k)
            self._child = ctx.Process(
                target=_fusion_child, name="semrecon-live-fusion", daemon=True,
                args=([m.name for m in self._shms], (h, w), camera.to_dict(), dataclasses.asdict(params),
                      self._work, self._free, self._out),
            )  # fmt: skip
            self._child.start()
        else:
            self._q: queue.Queue = queue.Queue(maxsize=slots)
            self._volume = TSDFVolume(camera, params)
            self._error: list[BaseException] = []
            self._thread = threading.Thread(target=self._fuse_in_thread, name="semrecon-live-fusion", daemon=True)
            self._thread.start()

    # -- the tracker's side ------------------------------------------------------------------------
    def submit(self, i: int, pose: np.ndarray, color: np.ndarray, depth: np.ndarray) -> None:
        """Fuse frame ``i`` with ``pose`` (camera-to-world); a pose that is not finite is skipped.
        Blocks while the fusion is ``slots`` frames behind."""
        if not np.all(np.isfinite(pose)):
            return
        self.poses[i] = pose
        t0 = time.perf_counter()
        if self.mode == "process":
            k = self._get(self._free)
            self.wait_seconds += time.perf_counter() - t0
            c, d = self._views[k]
            c[...] = color
            d[...] = depth
            self._work.put((k, i, np.array(pose, dtype=np.float64)))
        else:
            self._raise_thread_error()
            while True:
                try:
                    self._q.put((pose, color, depth), timeout=_POLL_S)
                    break
                except queue.Full:
                    self._raise_thread_error()
            self.wait_seconds += time.perf_counter() - t0

    def finish(self) -> LiveResult:
        """Wait for the last frame, mesh the volume (marching cubes) and return the result."""
        cpu = rss = None
        if self.mode == "process":
            self._work.put(None)
            out = self._get(self._out)
            self._child.join(timeout=30)
            m = out["mesh"]
            fusion = FusionResult(Mesh(**m), out["num_integrated"], out["integrate_seconds"], out["extract_seconds"])
            cpu, rss = out["cpu_seconds"], out["peak_rss_bytes"]
        else:
            self._q.put(None)
            self._thread.join()
            self._raise_thread_error()
            t0 = time.perf_counter()
            mesh = self._volume.extract_mesh()
            fusion = FusionResult(mesh, self._volume.num_integrated, self._volume.integrate_seconds, time.perf_counter() - t0)
        self._done = True
        return LiveResult(fusion, self.poses, self.params, self.mode, self.wait_seconds, cpu, rss)

    def close(self) -> None:
        """Stop the fusion (if it still runs) and free the shared memory."""
        if self.mode == "process":
            if self._child.is_alive():
                if not self._done:
                    self._child.terminate()
                self._child.join(timeout=10)
            self._views = []
            for m in self._shms:
                m.close()
                try:
                    m.unlink()
                except FileNotFoundError:
                    pass
            self._shms = []
        elif self._thread.is_alive():
            while True:  # make room for the end marker, then let the thread see it
                try:
                    self._q.put_nowait(None)
                    break
                except queue.Full:
                    try:
                        self._q.get_nowait()
                    except queue.Empty:
                        pass
            self._thread.join(timeout=30)

    def __enter__(self) -> "LiveFusion":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- internals --------------------------------------------------------------------------------
    def _get(self, q):
        """``q.get()`` that notices a dead child or an error it reported instead of waiting forever."""
        while True:
            try:
                item = q.get(timeout=_POLL_S)
            except queue.Empty:
                item = None
                if not self._child.is_alive():
                    try:
                        item = self._out.get(timeout=_POLL_S)
                    except queue.Empty:
                        raise RuntimeError(f"live fusion: the fusion process died (exit code {self._child.exitcode})") from None
                if item is None:
                    continue
            if isinstance(item, dict) and "error" in item:
                raise RuntimeError(f"live fusion: the fusion process failed:\n{item['error']}")
            return item

    def _fuse_in_thread(self) -> None:
        try:
            while True:
                item = self._q.get()
                if item is None:
                    return
                self._volume.integrate(*item)
        except BaseException as e:  # handed to the tracker's thread at its next submit / finish
            self._error.append(e)

    def _raise_thread_error(self) -> None:
        if self._error:
            raise RuntimeError("live fusion: the fusion thread failed") from self._error[0]


def _slot_views(shm, h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    return (np.ndarray((h, w, 3), np.uint8, buffer=shm.buf),
            np.ndarray((h, w), np.float32, buffer=shm.buf, offset=h * w * 3))


def _fusion_child(names: list, shape: tuple, camera: dict, params: dict, work_q, free_q, out_q) -> None:
    """The child process: fuse (slot, frame, pose) items until None, then mesh and send it back."""
    from multiprocessing import shared_memory

    parent = multiprocessing.parent_process()
    shms, views = [], []
    try:
        shms = [shared_memory.SharedMemory(name=nm) for nm in names]
        views = [_slot_views(m, *shape) for m in shms]
        volume = TSDFVolume(PinholeCamera.from_dict(camera), TSDFParams(**params))
        c0 = time.process_time()
        while True:
            try:
                item = work_q.get(timeout=_POLL_S)
            except queue.Empty:
                if parent is not None and not parent.is_alive():
                    return  # the run was killed: nothing to hand back
                continue
            if item is None:
                break
            k, _, pose = item
            volume.integrate(pose, *views[k])
            free_q.put(k)
        t0 = time.perf_counter()
        mesh = volume.extract_mesh()
        out_q.put(dict(mesh=dataclasses.asdict(mesh), num_integrated=volume.num_integrated,
                       integrate_seconds=volume.integrate_seconds, extract_seconds=time.perf_counter() - t0,
                       cpu_seconds=time.process_time() - c0,
                       peak_rss_bytes=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024))
    except BaseException:
        out_q.put(dict(error=traceback.format_exc()))
    finally:
        del views
        for m in shms:
            m.close()
