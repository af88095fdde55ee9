"""Tracking and TSDF fusion running concurrently over a long synthetic sequence: end-to-end fps, TSDF
cost against bare Open3D ``VoxelBlockGrid`` integration of the same frames, and peak memory.

The frames (640x480 synthetic room, seed 0 by default) are rendered once, one at a time, into a
Zarr store under ``artifacts/bench/`` (the renderer costs ~0.3 s of CPU per frame, far from real
time, so it is not part of the timed run); every pass then streams them from Zarr one frame at a
time, as the cached flow does: no pass holds the sequence in memory.

Passes, on the same frames:

1. ``mapping``: three threads. A reader (``tasks.frames.prefetch``) reads and decodes frames from
   Zarr up to ``--prefetch`` frames ahead; a tracker thread (``tasks.icp_tracker.ICPTracker``,
   default settings, one numba thread, ``nogil`` kernels) tracks each frame and puts (pose, colour,
   depth) into a bounded queue (``--queue`` frames); an integration thread fuses them into
   semrecon's ``tasks.tsdf_mesh.TSDFVolume`` (what the TSDF step function runs). End-to-end fps =
   frames / wall time from the first read to the last integration; the mesh is extracted after
   that (timed separately). ``--fast`` adds passes with the faster tracker settings (stride-2 finest
   level; 160x120 finest level).
   GIL: the numba kernels are ``nogil`` and Open3D 0.19's ``VoxelBlockGrid.integrate`` lets other
   threads run, but ``compute_unique_block_coordinates`` holds the GIL for its whole call (a probe
   thread never ran during 23 of 39 calls, against 1-3 of 39 for a ``nogil`` numba loop of the
   same length), as do the Python parts of the tracker and of Zarr's reads.
   ``--process``: the fusion in a child process that decodes the frames again (only poses cross);
   ``--shm``: the fusion in a child process fed the frames this process decoded through
   ``--queue`` shared-memory slots (``multiprocessing.shared_memory``; decoded once, no common GIL).
2. TSDF alone on the tracked poses, three volumes fed frame by frame in turn (so the machine's
   load hits them alike): semrecon's ``TSDFVolume.integrate`` (conversions included) and bare
   Open3D ``compute_unique_block_coordinates`` + ``integrate`` on a ``VoxelBlockGrid`` of the same
   settings, its inputs converted outside the timer (Open3D's own cost only), once with float
   depth (m) + float colour and once with uint16 depth (mm) + uint8 colour, the other input pair
   Open3D accepts.

Peak RSS is sampled every 20 ms per pass (VmRSS of this process, so it includes the interpreter,
numba and Open3D: ~0.4 GB before any frame). The machine has 2 cores shared with other jobs:
wall times are noisy, so CPU time per frame (thread time) is printed beside them.

Run from the repository root:
    .venv/bin/python benchmarks/mapping.py                 # 1000 frames (renders them first once)
    .venv/bin/python benchmarks/mapping.py --frames 200
    .venv/bin/python benchmarks/mapping.py --frames 1000 --no-compare --fast   # the mapping passes only
    .venv/bin/python benchmarks/mapping.py --frames 1000 --no-compare --process   # + fusion in a child process
    .venv/bin/python benchmarks/mapping.py --frames 1000 --no-compare --shm       # + child fed through shared memory
"""

from __future__ import annotations

import argparse
import os
import queue
import sys
import threading
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core for Open3D, one for the tracker (DESIGN.md)

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tasks.camera import PinholeCamera  # noqa: E402
from tasks.tsdf_mesh import TSDFParams, TSDFVolume  # noqa: E402


# --------------------------------------------------------------------------- frames
def frames_store(num_frames: int, seed: int):
    """The Zarr group of the rendered frames, rendered (one at a time) when missing."""
    import zarr

    from tasks.synthetic import SyntheticConfig, open_synthetic_sequence

    path = ROOT / "artifacts" / "bench" / f"mapping_seed{seed}_{num_frames}.zarr"
    if path.exists():
        g = zarr.open_group(str(path), mode="r")
        if g.attrs.get("complete"):
            return g
    seq = open_synthetic_sequence(SyntheticConfig(seed=seed, num_frames=num_frames))
    cam = seq.depth_camera
    g = zarr.open_group(str(path), mode="w")
    h, w = cam.height, cam.width
    color = g.create_array("color", shape=(num_frames, h, w, 3), chunks=(1, h, w, 3), dtype="uint8")
    depth = g.create_array("depth", shape=(num_frames, h, w), chunks=(1, h, w), dtype="float32")
    poses = np.zeros((num_frames, 4, 4))
    t0 = time.perf_counter()
    for i in range(num_frames):
        f = seq[i]
        color[i] = f.color
        depth[i] = f.depth
        poses[i] = f.pose
        if i % 50 == 0:
            print(f"  rendered {i}/{num_frames} frames ({time.perf_counter() - t0:.0f} s)", flush=True)
    g.create_array("gt_poses", data=poses)
    g.attrs.update(camera=[cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy], complete=True)
    return g


def camera_of(g) -> PinholeCamera:
    w, h, fx, fy, cx, cy = g.attrs["camera"]
    return PinholeCamera(int(w), int(h), fx, fy, cx, cy)


def read(g, i: int):
    # native byte order: Zarr returns explicit '<f4', which Open3D's Image rejects
    return np.ascontiguousarray(g["color"][i], dtype=np.uint8), np.ascontiguousarray(g["depth"][i], dtype=np.float32)


# --------------------------------------------------------------------------- memory
class PeakRSS:
    """Samples this process's resident set size every ``period`` seconds while active."""

    def __init__(self, period: float = 0.02):
        self.period, self.peak, self._stop = period, 0, threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    @staticmethod
    def now() -> int:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) * 1024
        return 0

    def _run(self):
        while not self._stop.is_set():
            self.peak = max(self.peak, self.now())
            time.sleep(self.period)

    def __enter__(self):
        self.peak = self.now()
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, self.now())


# --------------------------------------------------------------------------- passes
def mapping_pass(g, cam, tsdf: TSDFParams, queue_size: int, prefetch_size: int, params=None):
    """Three threads: a reader (``tasks.frames.prefetch``: Zarr read + zstd decode, up to
    ``prefetch_size`` frames ahead), the tracker, and the fusion (``queue_size`` frames behind the
    tracker at most). Everything heavy releases the GIL: the numba kernels are ``nogil``, Open3D's
    integration and numcodecs' zstd release it; what holds it is the Python between them."""
    from tasks.frames import prefetch
    from tasks.icp_tracker import ICPParams, ICPTracker

    params = params or ICPParams()
    n = g["depth"].shape[0]
    q: queue.Queue = queue.Queue(maxsize=queue_size)
    poses = np.full((n, 4, 4), np.nan)
    lost = np.zeros(n, bool)
    stats: dict = {}
    read_stats: dict = {}
    tracker = ICPTracker(cam, params)
    c, d = read(g, 0)
    ICPTracker(cam, params).track(c, d)  # numba loads its cache here, not in the timed run

    def track_all():
        t_cpu, t_track, t_put = time.thread_time(), 0.0, 0.0
        for i, (c, d) in enumerate(prefetch((read(g, i) for i in range(n)), prefetch_size, read_stats)):
            t1 = time.perf_counter()
            poses[i], lost[i], _, _ = tracker.track(c, d)
            t2 = time.perf_counter()
            t_track += t2 - t1
            q.put((poses[i], c, d))
            t_put += time.perf_counter() - t2
        q.put(None)
        stats.update(track_s=t_track, put_s=t_put, track_cpu_s=time.thread_time() - t_cpu)

    volume = TSDFVolume(cam, tsdf)
    fused: dict = {}

    def integrate_all():
        t_cpu, t_wait = time.thread_time(), 0.0
        while True:
            t0 = time.perf_counter()
            item = q.get()
            t_wait += time.perf_counter() - t0
            if item is None:
                break
            volume.integrate(*item)
        fused.update(cpu_s=time.thread_time() - t_cpu, wait_s=t_wait)

    with PeakRSS() as rss:
        load0 = os.getloadavg()[0]
        t0, p0 = time.perf_counter(), time.process_time()
        threads = [threading.Thread(target=track_all), threading.Thread(target=integrate_all)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        wall, process_cpu = time.perf_counter() - t0, time.process_time() - p0
        t1 = time.perf_counter()
        mesh = volume.extract_mesh()
        extract_s = time.perf_counter() - t1
    return dict(wall_s=wall, process_cpu_s=process_cpu, extract_s=extract_s, rss=rss.peak, poses=poses, lost=int(lost.sum()),
                relocalised=tracker.num_relocalised, keyframes=tracker.num_keyframes, res=volume, mesh=mesh,
                integrate_cpu_s=fused["cpu_s"], integrate_wait_s=fused["wait_s"], load=(load0, os.getloadavg()[0]),
                read=read_stats, **stats)


def _fusion_process(store: str, camera: tuple, tsdf: dict, prefetch_size: int, poses_q, out_q) -> None:
    """The fusion in a process of its own (its own GIL): reads and decodes the frames itself from
    the Zarr store, in order, and fuses each with the pose the tracker sends ((i, pose); None ends)."""
    import zarr

    from tasks.frames import prefetch

    g = zarr.open_group(store, mode="r")
    n = g["depth"].shape[0]
    volume = TSDFVolume(PinholeCamera(*camera), TSDFParams(**tsdf))
    out_q.put("ready")
    wait = 0.0
    with PeakRSS() as rss:
        c0, p0 = time.thread_time(), time.process_time()
        for i, (c, d) in enumerate(prefetch((read(g, i) for i in range(n)), prefetch_size)):
            t0 = time.perf_counter()
            item = poses_q.get()
            wait += time.perf_counter() - t0
            if item is None:
                break
            volume.integrate(item[1], c, d)
        cpu, pcpu = time.thread_time() - c0, time.process_time() - p0
        mesh = volume.extract_mesh()
    out_q.put(dict(cpu_s=cpu, process_cpu_s=pcpu, wait_s=wait, integrate_s=volume.integrate_seconds,
                   num=volume.num_integrated, vertices=len(mesh.vertices), rss=rss.peak))


def mapping_process_pass(g, cam, tsdf: TSDFParams, queue_size: int, prefetch_size: int, store: str):
    """As ``mapping_pass`` with the fusion in a child process (``_fusion_process``): only poses cross
    the process boundary; the child decodes the frames a second time (CPU) to hold no GIL in common."""
    import dataclasses
    import multiprocessing as mp

    from tasks.frames import prefetch
    from tasks.icp_tracker import ICPTracker

    ctx = mp.get_context("spawn")
    poses_q, out_q = ctx.Queue(maxsize=queue_size), ctx.Queue()
    camera = (cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy)
    child = ctx.Process(target=_fusion_process, args=(store, camera, dataclasses.asdict(tsdf), prefetch_size, poses_q, out_q))
    child.start()
    assert out_q.get(timeout=120) == "ready"
    n = g["depth"].shape[0]
    poses = np.full((n, 4, 4), np.nan)
    tracker = ICPTracker(cam)
    c, d = read(g, 0)
    ICPTracker(cam).track(c, d)
    read_stats: dict = {}
    with PeakRSS() as rss:
        t0, p0, c0 = time.perf_counter(), time.process_time(), time.thread_time()
        for i, (c, d) in enumerate(prefetch((read(g, i) for i in range(n)), prefetch_size, read_stats)):
            poses[i] = tracker.track(c, d)[0]
            poses_q.put((i, poses[i]))
        poses_q.put(None)
        track_cpu, parent_cpu = time.thread_time() - c0, time.process_time() - p0
        res = out_q.get()
        wall = time.perf_counter() - t0
    child.join()
    return dict(wall_s=wall, parent_cpu_s=parent_cpu, track_cpu_s=track_cpu, child=res, rss=rss.peak, poses=poses,
                read=read_stats)


def _fusion_shm_process(names: list, shape: tuple, camera: tuple, tsdf: dict, work_q, free_q, out_q) -> None:
    """The fusion in a process of its own fed through shared memory: ``names`` are the slots
    (``multiprocessing.shared_memory``, colour uint8 HxWx3 then depth float32 HxW each) the parent
    writes the decoded frames into; ``work_q`` brings (slot, pose) (None ends), ``free_q`` gives the
    slot back once fused. The frames are decoded once, in the parent."""
    from multiprocessing import shared_memory

    h, w = shape
    shms = [shared_memory.SharedMemory(name=nm) for nm in names]
    views = [(np.ndarray((h, w, 3), np.uint8, buffer=m.buf), np.ndarray((h, w), np.float32, buffer=m.buf, offset=h * w * 3))
             for m in shms]
    volume = TSDFVolume(PinholeCamera(*camera), TSDFParams(**tsdf))
    out_q.put("ready")
    wait = 0.0
    with PeakRSS() as rss:
        c0, p0 = time.thread_time(), time.process_time()
        while True:
            t0 = time.perf_counter()
            item = work_q.get()
            wait += time.perf_counter() - t0
            if item is None:
                break
            slot, pose = item
            volume.integrate(pose, *views[slot])
            free_q.put(slot)
        cpu, pcpu = time.thread_time() - c0, time.process_time() - p0
        mesh = volume.extract_mesh()
    del views
    for m in shms:
        m.close()
    out_q.put(dict(cpu_s=cpu, process_cpu_s=pcpu, wait_s=wait, integrate_s=volume.integrate_seconds,
                   num=volume.num_integrated, vertices=len(mesh.vertices), rss=rss.peak))


def mapping_shm_pass(g, cam, tsdf: TSDFParams, queue_size: int, prefetch_size: int):
    """As ``mapping_pass`` with the fusion in a child process (``_fusion_shm_process``) that gets the
    frames this process decoded through ``queue_size`` shared-memory slots (decoded once; a copy of
    ~1.2 MB per frame into the slot), so fusion and tracking hold no GIL in common."""
    import dataclasses
    import multiprocessing as mp
    from multiprocessing import shared_memory

    from tasks.frames import prefetch
    from tasks.icp_tracker import ICPTracker

    h, w = cam.height, cam.width
    slots = [shared_memory.SharedMemory(create=True, size=h * w * 7) for _ in range(queue_size)]
    try:
        views = [(np.ndarray((h, w, 3), np.uint8, buffer=m.buf), np.ndarray((h, w), np.float32, buffer=m.buf, offset=h * w * 3))
                 for m in slots]
        ctx = mp.get_context("spawn")
        work_q, free_q, out_q = ctx.Queue(), ctx.Queue(), ctx.Queue()
        for k in range(queue_size):
            free_q.put(k)
        camera = (cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy)
        child = ctx.Process(target=_fusion_shm_process, args=([m.name for m in slots], (h, w), camera,
                                                               dataclasses.asdict(tsdf), work_q, free_q, out_q))
        child.start()
        assert out_q.get(timeout=120) == "ready"
        n = g["depth"].shape[0]
        poses = np.full((n, 4, 4), np.nan)
        tracker = ICPTracker(cam)
        c, d = read(g, 0)
        ICPTracker(cam).track(c, d)  # numba loads its cache here, not in the timed run
        read_stats: dict = {}
        t_track = t_slot = 0.0
        with PeakRSS() as rss:
            load0 = os.getloadavg()[0]
            t0, p0, c0 = time.perf_counter(), time.process_time(), time.thread_time()
            for i, (c, d) in enumerate(prefetch((read(g, i) for i in range(n)), prefetch_size, read_stats)):
                t1 = time.perf_counter()
                poses[i] = tracker.track(c, d)[0]
                t2 = time.perf_counter()
                k = free_q.get()  # blocks while the fusion is queue_size frames behind
                views[k][0][...] = c
                views[k][1][...] = d
                work_q.put((k, poses[i]))
                t_track, t_slot = t_track + t2 - t1, t_slot + time.perf_counter() - t2
            work_q.put(None)
            track_cpu, parent_cpu = time.thread_time() - c0, time.process_time() - p0
            res = out_q.get()
            wall = time.perf_counter() - t0
        child.join()
        del views
    finally:
        for m in slots:
            m.close()
            m.unlink()
    return dict(wall_s=wall, parent_cpu_s=parent_cpu, track_cpu_s=track_cpu, track_s=t_track, slot_s=t_slot, child=res,
                rss=rss.peak, poses=poses, read=read_stats, load=(load0, os.getloadavg()[0]),
                keyframes=tracker.num_keyframes)


def tsdf_comparison_pass(g, cam, poses, tsdf: TSDFParams):
    """semrecon's ``TSDFVolume.integrate`` and bare Open3D integration (float inputs; uint16/uint8
    inputs) into three volumes, interleaved frame by frame, so that the load of the shared machine
    hits all three alike. Bare Open3D's inputs are converted outside its timer."""
    import open3d as o3d

    def grid():
        return o3d.t.geometry.VoxelBlockGrid(
            attr_names=("tsdf", "weight", "color"), attr_dtypes=(o3d.core.float32,) * 3,
            attr_channels=((1), (1), (3)), voxel_size=tsdf.voxel_size, block_resolution=tsdf.block_resolution,
            block_count=tsdf.block_count, device=o3d.core.Device("CPU:0"),
        )

    ours, bare_f, bare_i = TSDFVolume(cam, tsdf), grid(), grid()
    K = o3d.core.Tensor(cam.K + np.array([[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]]))
    wall = {"semrecon": 0.0, "bare float": 0.0, "bare uint16/uint8": 0.0}
    cpu = dict.fromkeys(wall, 0.0)

    def timed(name, f):
        t0, c0 = time.perf_counter(), time.thread_time()
        f()
        wall[name] += time.perf_counter() - t0
        cpu[name] += time.thread_time() - c0

    def bare(vbg, depth, color, E, scale):
        blocks = vbg.compute_unique_block_coordinates(depth, K, E, scale, tsdf.depth_max, tsdf.trunc_voxels)
        vbg.integrate(blocks, depth, color, K, K, E, scale, tsdf.depth_max, tsdf.trunc_voxels)

    n = len(poses)
    with PeakRSS() as rss:
        for i in range(n):
            c, d = read(g, i)
            timed("semrecon", lambda: ours.integrate(poses[i], c, d))
            E = o3d.core.Tensor(np.linalg.inv(poses[i]))
            df, cf = o3d.t.geometry.Image(d), o3d.t.geometry.Image(c.astype(np.float32) / 255.0)
            timed("bare float", lambda: bare(bare_f, df, cf, E, 1.0))
            di, ci = o3d.t.geometry.Image(np.round(d * 1000).astype(np.uint16)), o3d.t.geometry.Image(c)
            timed("bare uint16/uint8", lambda: bare(bare_i, di, ci, E, 1000.0))
    return dict(wall=wall, cpu=cpu, n=n, rss=rss.peak, blocks=int(bare_f.hashmap().size()))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--voxel", type=float, default=0.02)
    ap.add_argument("--queue", type=int, default=8, help="frames the tracker may run ahead of the fusion")
    ap.add_argument("--prefetch", type=int, default=8, help="frames the reader may decode ahead of the tracker (0: "
                    "the tracker thread reads)")
    ap.add_argument("--fast", action="store_true", help="also run the passes with the faster tracker settings")
    ap.add_argument("--process", action="store_true", help="also run the pass with the fusion in a child process")
    ap.add_argument("--shm", action="store_true", help="also run the pass with the fusion in a child process fed "
                    "the decoded frames through shared memory")
    ap.add_argument("--only-shm", action="store_true", help="only the shared-memory pass (implies --no-compare)")
    ap.add_argument("--no-compare", action="store_true", help="skip the TSDF-alone comparison with bare Open3D")
    args = ap.parse_args()
    from tasks.trajectory_metrics import absolute_trajectory_error

    g = frames_store(args.frames, args.seed)
    cam = camera_of(g)
    n = g["depth"].shape[0]
    tsdf = TSDFParams(voxel_size=args.voxel)
    print(f"cores: {os.cpu_count()} shared with other jobs (timings are noisy; CPU times beside wall times), "
          f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}, load average {os.getloadavg()[0]:.2f}")
    print(f"{n} frames {cam.width}x{cam.height} from {g.store}, {args.voxel * 100:.0f} cm voxels, queue {args.queue}")
    print(f"RSS before the passes: {PeakRSS.now() / 2**30:.2f} GB")
    variants = {} if args.only_shm else {"default": None}
    args.shm, args.no_compare = args.shm or args.only_shm, args.no_compare or args.only_shm
    if args.fast:
        from tasks.icp_tracker import ICPParams
        from dataclasses import replace

        v4 = ICPParams(pyramid_levels=3, refine_keyframes=False, iterations=(10, 6, 4), max_dist_m=(0.10, 0.05, 0.025),
                       source_stride=(1, 1, 1))  # the v4 default: every frame down to 320x240
        variants["v4 (every frame at 320x240)"] = v4
        variants["v4 finest stride 2"] = replace(v4, source_stride=(1, 1, 2))
        variants["finest 160x120"] = replace(v4, finest_downsample=-1, finest_width=160)
    for label, params in variants.items():
        m = mapping_pass(g, cam, tsdf, args.queue, args.prefetch, params)
        ate = absolute_trajectory_error(m["poses"], g["gt_poses"][:]).rmse
        rd = m["read"]
        print(f"\nmapping, tracker {label} (reader thread -> tracker thread -> integration thread): {m['wall_s']:.1f} s "
              f"wall for {n} frames = {n / m['wall_s']:.1f} fps end to end (reading and decoding from Zarr included); "
              f"load average {m['load'][0]:.2f} -> {m['load'][1]:.2f}; mesh extraction {m['extract_s']:.1f} s after; "
              f"peak RSS {m['rss'] / 2**30:.2f} GB")
        print(f"  process CPU (all threads: reader, Zarr's decoding, tracker, fusion): {1e3 * m['process_cpu_s'] / n:.1f} "
              f"ms/frame, {m['process_cpu_s'] / m['wall_s']:.2f} cores busy on average, so two free cores could run "
              f"{2 * n / m['process_cpu_s']:.0f} fps at most")
        print(f"  reader (prefetch {args.prefetch} frames): {1e3 * rd['read_s'] / n:.2f} ms/frame wall, "
              f"{1e3 * rd['read_cpu_s'] / n:.2f} ms/frame thread CPU (Zarr decodes in its own threads too); the tracker "
              f"waited {1e3 * rd['wait_s'] / n:.2f} ms/frame for frames")
        print(f"  tracker: {1e3 * m['track_s'] / n:.2f} ms/frame wall in track(), {1e3 * m['track_cpu_s'] / n:.2f} "
              f"ms/frame thread CPU; blocked on a full fusion queue {1e3 * m['put_s'] / n:.2f} ms/frame; ATE "
              f"{1e3 * ate:.2f} mm, {m['lost']} lost, {m['relocalised']} relocalised, {m['keyframes']} keyframes")
        r = m["res"]
        print(f"  fusion: {1e3 * r.integrate_seconds / r.num_integrated:.2f} ms/frame wall inside TSDFVolume.integrate, "
              f"{1e3 * m['integrate_cpu_s'] / n:.2f} ms/frame thread CPU, waited {1e3 * m['integrate_wait_s'] / n:.2f} "
              f"ms/frame for the tracker; mesh {len(m['mesh'].vertices)} vertices")
        if label == "default":
            tracked = m["poses"]
    if args.process:
        m = mapping_process_pass(g, cam, tsdf, args.queue, args.prefetch, str(g.store.root))
        ate = absolute_trajectory_error(m["poses"], g["gt_poses"][:]).rmse
        ch = m["child"]
        cpu = m["parent_cpu_s"] + ch["process_cpu_s"]
        print(f"\nmapping with the fusion in a child process (reader + tracker in this one; the child reads and decodes "
              f"the frames again): {m['wall_s']:.1f} s wall = {n / m['wall_s']:.1f} fps end to end (extraction in the "
              f"child included); load average at the end {os.getloadavg()[0]:.2f}")
        print(f"  CPU: this process {1e3 * m['parent_cpu_s'] / n:.1f} ms/frame (tracker thread {1e3 * m['track_cpu_s'] / n:.1f}), "
              f"child {1e3 * ch['process_cpu_s'] / n:.1f} ms/frame (fusion thread {1e3 * ch['cpu_s'] / n:.1f}); "
              f"{cpu / m['wall_s']:.2f} cores busy; the tracker waited {1e3 * m['read']['wait_s'] / n:.2f} ms/frame for frames, "
              f"the fusion {1e3 * ch['wait_s'] / n:.2f} ms/frame for poses")
        print(f"  ATE {1e3 * ate:.2f} mm; mesh {ch['vertices']} vertices; peak RSS {m['rss'] / 2**30:.2f} GB + child "
              f"{ch['rss'] / 2**30:.2f} GB")
    if args.shm:
        m = mapping_shm_pass(g, cam, tsdf, args.queue, args.prefetch)
        ate = absolute_trajectory_error(m["poses"], g["gt_poses"][:]).rmse
        ch = m["child"]
        cpu = m["parent_cpu_s"] + ch["process_cpu_s"]
        print(f"\nmapping with the fusion in a child process fed through shared memory (reader + tracker here, frames "
              f"decoded once): {m['wall_s']:.1f} s wall = {n / m['wall_s']:.1f} fps end to end (extraction in the child "
              f"included); load average {m['load'][0]:.2f} -> {m['load'][1]:.2f}")
        print(f"  CPU: this process {1e3 * m['parent_cpu_s'] / n:.1f} ms/frame (tracker thread {1e3 * m['track_cpu_s'] / n:.1f}, "
              f"{1e3 * m['track_s'] / n:.2f} wall in track()), child {1e3 * ch['process_cpu_s'] / n:.1f} ms/frame (fusion "
              f"{1e3 * ch['integrate_s'] / max(ch['num'], 1):.2f} ms/frame wall in integrate); {cpu / m['wall_s']:.2f} "
              f"cores busy; {1e3 * cpu / n:.1f} ms/frame CPU in all; the tracker waited "
              f"{1e3 * m['read']['wait_s'] / n:.2f} ms/frame for frames and {1e3 * m['slot_s'] / n:.2f} for a free slot "
              f"(+ copy), the fusion {1e3 * ch['wait_s'] / n:.2f} ms/frame for frames")
        print(f"  ATE {1e3 * ate:.2f} mm, {m['keyframes']} keyframes; mesh {ch['vertices']} vertices; peak RSS "
              f"{m['rss'] / 2**30:.2f} GB + child {ch['rss'] / 2**30:.2f} GB")
    if args.no_compare:
        print(f"\nload average at the end: {os.getloadavg()[0]:.2f}")
        return
    t = tsdf_comparison_pass(g, cam, tracked, tsdf)
    print(f"\nTSDF integration alone, same frames and poses, the three interleaved frame by frame (ms per frame; "
          f"peak RSS with all three volumes {t['rss'] / 2**30:.2f} GB, {t['blocks']} blocks of {tsdf.block_resolution}^3):")
    for k in t["wall"]:
        print(f"  {k:<20s} {1e3 * t['wall'][k] / n:7.2f} wall {1e3 * t['cpu'][k] / n:7.2f} CPU")
    for k in ("bare float", "bare uint16/uint8"):
        print(f"  semrecon / {k}: {t['wall']['semrecon'] / t['wall'][k]:.2f}x wall, "
              f"{t['cpu']['semrecon'] / t['cpu'][k]:.2f}x CPU")
    print(f"\nload average at the end: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
