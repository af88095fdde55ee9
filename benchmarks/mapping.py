"""Tracking and TSDF fusion over a long synthetic sequence, laid out as the flow's pose step runs them:
end-to-end fps, TSDF cost against bare Open3D ``VoxelBlockGrid`` integration of the same frames,
and peak memory.

The frames (640x480 synthetic room, seed 0 by default) are rendered once, one at a time, into a
Zarr store under ``artifacts/bench/`` (the renderer costs ~0.3 s of CPU per frame, far from real
time, so it is not part of the timed run); every pass then streams them from Zarr one frame at a
time, as the cached flow does: no pass holds the sequence in memory.

Passes, on the same frames (``--passes``), each the code of ``flows.geometry_steps.compute_poses`` /
``compute_tsdf`` for that ``runner.live_mapping`` value: ``tasks.tracking.icp_tracker.track_icp`` (default
settings, one numba thread) reads the frames through its reader thread (``tasks.geometry.frames.prefetch``,
``--prefetch`` frames ahead) and hands each tracked frame to ``tasks.mapping.live_fusion.LiveFusion``:

1. ``process``: the fusion in a child process fed the decoded frames through ``--slots``
   shared-memory slots (no GIL in common; the child's start-up, importing Open3D, is timed);
2. ``thread``: the fusion in a thread of this process (the numba kernels and Open3D's integration
   release the GIL; ``compute_unique_block_coordinates`` and the Python between them do not);
3. ``after``: tracking, then ``tasks.mapping.tsdf_mesh.fuse_tsdf`` reading the frames again (``off``).

End-to-end fps = frames / wall time from the first read to the mesh (marching cubes included).

Then (unless ``--no-compare``) the TSDF alone on the tracked poses, three volumes fed frame by frame
in turn (so the machine's load hits them alike): semrecon's ``TSDFVolume.integrate`` (conversions
included) and bare Open3D ``compute_unique_block_coordinates`` + ``integrate`` on a
``VoxelBlockGrid`` of the same settings, its inputs converted outside the timer (Open3D's own cost
only), once with float depth (m) + float colour and once with uint16 depth (mm) + uint8 colour, the
other input pair Open3D accepts.

Peak RSS is sampled every 20 ms per pass (VmRSS of this process, so it includes the interpreter,
numba and Open3D: ~0.4 GB before any frame); a child's peak is its own ``ru_maxrss``. The machine
has 2 cores shared with other jobs: wall times are noisy, so CPU times are printed beside them.

Run from the repository root:
    .venv/bin/python benchmarks/mapping.py                 # 1000 frames (renders them first once)
    .venv/bin/python benchmarks/mapping.py --frames 200
    .venv/bin/python benchmarks/mapping.py --frames 1000 --no-compare --passes process   # the default layout only
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core for Open3D, one for the tracker (DESIGN.md)

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tasks.geometry.camera import PinholeCamera  # noqa: E402
from tasks.mapping.tsdf_mesh import TSDFParams, TSDFVolume  # noqa: E402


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
def mapping_pass(g, cam, tsdf: TSDFParams, mode: str, slots: int, prefetch_size: int) -> dict:
    """Track every frame with ``track_icp`` and fuse it: live (``mode`` process | thread, the
    ``LiveFusion`` of the pose step) or after tracking (``mode`` after, the tsdf step's
    ``fuse_tsdf``). Returns times, poses, the mesh size and peak memory."""
    from tasks.tracking.icp_tracker import ICPTracker, track_icp
    from tasks.mapping.live_fusion import LiveFusion
    from tasks.mapping.tsdf_mesh import fuse_tsdf

    n = g["depth"].shape[0]
    ICPTracker(cam).track(*read(g, 0))  # numba loads its cache here, not in the timed run
    frames = ((True, *read(g, i)) for i in range(n))
    child_cpu = child_rss = None
    with PeakRSS() as rss:
        load0 = os.getloadavg()[0]
        t0, p0 = time.perf_counter(), time.process_time()
        if mode == "after":
            res = track_icp(frames, n, cam, prefetch=prefetch_size)
            tracked_s = time.perf_counter() - t0
            fused = fuse_tsdf(((res.poses[i], *read(g, i)) for i in range(n)), cam, tsdf, prefetch=prefetch_size)
            wait = 0.0
        else:
            with LiveFusion(cam, tsdf, n, mode, slots) as live:
                res = track_icp(frames, n, cam, prefetch=prefetch_size, on_frame=live.submit)
                tracked_s = time.perf_counter() - t0
                out = live.finish()
            fused, wait = out.fusion, out.wait_seconds
            child_cpu, child_rss = out.fusion_cpu_seconds, out.fusion_peak_rss_bytes
        wall, process_cpu = time.perf_counter() - t0, time.process_time() - p0
    return dict(wall_s=wall, tracked_s=tracked_s, process_cpu_s=process_cpu, child_cpu_s=child_cpu, child_rss=child_rss,
                track_s=float(res.seconds.sum()), wait_s=wait, rss=rss.peak, poses=res.poses, lost=int(res.lost.sum()),
                fused=fused, load=(load0, os.getloadavg()[0]))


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
    ap.add_argument("--passes", nargs="+", default=["process", "thread", "after"], choices=["process", "thread", "after"],
                    help="the layouts to run (runner.live_mapping process | thread | off)")
    ap.add_argument("--slots", type=int, default=8, help="frames the fusion may lag behind the tracker")
    ap.add_argument("--prefetch", type=int, default=4, help="frames the reader may decode ahead of the tracker")
    ap.add_argument("--no-compare", action="store_true", help="skip the TSDF-alone comparison with bare Open3D")
    args = ap.parse_args()
    from tasks.metrics.trajectory import absolute_trajectory_error

    g = frames_store(args.frames, args.seed)
    cam = camera_of(g)
    n = g["depth"].shape[0]
    tsdf = TSDFParams(voxel_size=args.voxel)
    print(f"cores: {os.cpu_count()} shared with other jobs (timings are noisy; CPU times beside wall times), "
          f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}, load average {os.getloadavg()[0]:.2f}")
    print(f"{n} frames {cam.width}x{cam.height} from {g.store}, {args.voxel * 100:.0f} cm voxels, {args.slots} slots")
    print(f"RSS before the passes: {PeakRSS.now() / 2**30:.2f} GB")
    what = {"process": "live, fusion in a child process fed through shared memory",
            "thread": "live, fusion in a thread of this process", "after": "tracking, then fusion reading the frames again"}
    tracked = None
    for mode in args.passes:
        m = mapping_pass(g, cam, tsdf, mode, args.slots, args.prefetch)
        ate = absolute_trajectory_error(m["poses"], g["gt_poses"][:]).rmse
        f = m["fused"]
        cpu = m["process_cpu_s"] + (m["child_cpu_s"] or 0.0)
        child = "" if m["child_rss"] is None else f" + child {m['child_rss'] / 2**30:.2f} GB"
        print(f"\n{mode} ({what[mode]}): {m['wall_s']:.1f} s wall for {n} frames = {n / m['wall_s']:.1f} fps end to end "
              f"(reading, decoding and the mesh included); load average {m['load'][0]:.2f} -> {m['load'][1]:.2f}")
        print(f"  CPU {1e3 * cpu / n:.1f} ms/frame in all ({cpu / m['wall_s']:.2f} cores busy; this process "
              f"{1e3 * m['process_cpu_s'] / n:.1f}" + ("" if m["child_cpu_s"] is None else
              f", child {1e3 * m['child_cpu_s'] / n:.1f}") + ")")
        print(f"  tracker {1e3 * m['track_s'] / n:.2f} ms/frame wall in track(), all frames tracked after "
              f"{m['tracked_s']:.1f} s, {1e3 * m['wait_s'] / n:.2f} ms/frame blocked on the fusion; ATE {1e3 * ate:.2f} mm, "
              f"{m['lost']} lost")
        print(f"  fusion {1e3 * f.integrate_seconds / f.num_integrated:.2f} ms/frame wall in TSDFVolume.integrate, "
              f"marching cubes {f.extract_seconds:.1f} s; mesh {len(f.mesh.vertices)} vertices; peak RSS "
              f"{m['rss'] / 2**30:.2f} GB{child}")
        tracked = m["poses"] if tracked is None else tracked
    if args.no_compare:
        print(f"\nload average at the end: {os.getloadavg()[0]:.2f}")
        return
    if tracked is None:
        tracked = mapping_pass(g, cam, tsdf, "after", args.slots, args.prefetch)["poses"]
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
