"""Profile of the frames step on the synthetic room (the demo's first step): where its time goes.

Runs ``flows.geometry_steps.compute_frames`` on ``dataset=synthetic`` (150 frames at 640x480 by default)
into a throw-away store twice:

1. under cProfile, serially (the read-ahead and rendering threads and the renderer's shading
   threads run inline, so that the profiler sees their work), timed in process CPU seconds
   (all threads: Open3D's and zarr's own threads count to the part that waits on them): the
   table of parts
   (cumulative CPU seconds of the named functions and their share of the step);
2. as the flow runs it, unprofiled: the step's wall time and CPU time (user + sys, all threads).

On a loaded machine compare the CPU seconds and the shares, not the wall time; the load average
is printed. Run it on two checkouts to compare two versions (the parts that a version lacks read 0).

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/frames_profile.py [--frames 150] [--top 25]
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import resource
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import flows  # noqa: E402,F401  (first, as in a run: its environment, e.g. numpy's BLAS threads, before numpy loads)

# (label, (module file suffix, function name) alternatives): the parts of the step, by the
# functions that do them in this or an earlier version of the renderer
PARTS = [
    ("scene, camera path, mesh (once)", [("tasks/synthetic/dataset.py", "open_synthetic_sequence")]),
    ("ray-casting scene build (once)", [("tasks/synthetic/render.py", "__init__")]),
    ("render: ray cast (Open3D)", [("~", "<built-in method open3d.cpu.pybind.t.geometry.cast_rays>")]),
    ("render: rays in, hits out", [("tasks/synthetic/render.py", "_cast")]),
    ("render: shading, labels", [("tasks/synthetic/render.py", "_albedo_shaded"), ("tasks/synthetic/render_kernels.py", "shade_pixels")]),
    ("render: depth noise model", [("tasks/synthetic/render.py", "_noisy_depth")]),
    ("render: total", [("tasks/synthetic/render.py", "render")]),
    ("check_frame (validate, register)", [("tasks/geometry/frames.py", "check_frame")]),
    ("store append (zstd, crc32c, digest)", [("flows/store.py", "append")]),
    ("ground truth arrays (put)", [("flows/store.py", "put")]),
]


def _cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


class _Inline:
    """An executor that runs its work in the caller's thread (for the profiler)."""

    def map(self, fn, *its):
        return [fn(*a) for a in zip(*its)]


def _run_step(cfg, scene: str, prof: cProfile.Profile | None):
    from flows.geometry_steps import compute_frames
    from flows.steps import SceneContext
    from flows.store import ArtifactStore

    with tempfile.TemporaryDirectory(prefix="frames_profile_") as root:
        store = ArtifactStore(root)
        ctx = SceneContext(store, "synthetic", scene, cfg, progress=False)
        c0, t0 = _cpu(), time.perf_counter()
        with store.writer("synthetic", scene, "frames", "profile") as w:
            if prof is not None:
                prof.enable()
            compute_frames(ctx, {}, w)
            if prof is not None:
                prof.disable()
        return time.perf_counter() - t0, _cpu() - c0, w.ref.digest


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--top", type=int, default=0, help="also print the top N functions by cumulative CPU time")
    args = ap.parse_args()

    from omegaconf import OmegaConf

    t_imp = time.perf_counter()
    import open3d  # noqa: F401  (paid once per process by the first Open3D step; kept out of the table)

    t_imp = time.perf_counter() - t_imp
    import tasks.geometry.frames as frames_task
    import tasks.synthetic.render as render

    cfg = OmegaConf.create({"dataset": {"name": "synthetic", "seed": args.seed, "num_frames": args.frames, "width": args.width,
                                        "height": args.height, "noise": True, "on_bad_frame": "error"}})  # fmt: skip
    scene = f"room{args.seed:04d}"
    # a first small run compiles what is compiled (numba kernels load from their cache after)
    _run_step(OmegaConf.merge(cfg, {"dataset": {"num_frames": 2}}), scene, None)

    # 1. the profiled, serial run
    prefetch, pool, reads = frames_task.prefetch, render._pool, getattr(frames_task, "read_checked_frames", None)
    frames_task.prefetch = lambda items, size=4, stats=None: iter(items)
    if reads is not None:  # the versions that read frames on threads
        frames_task.read_checked_frames = lambda seq, workers=1: reads(seq, 1)
    render._pool = lambda: _Inline()
    prof = cProfile.Profile(time.process_time)
    load0 = os.getloadavg()[0]
    wall_p, cpu_p, digest_p = _run_step(cfg, scene, prof)
    frames_task.prefetch, render._pool = prefetch, pool
    if reads is not None:
        frames_task.read_checked_frames = reads
    # 2. the step as the flow runs it
    load1 = os.getloadavg()[0]
    wall, cpu, digest = _run_step(cfg, scene, None)
    load2 = os.getloadavg()[0]

    st = pstats.Stats(prof)

    def cum(alts) -> float:
        return sum(v[3] for k, v in st.stats.items() for path, name in alts
                   if k[2] == name and k[0].replace(os.sep, "/").endswith(path))  # fmt: skip

    total = cum([("flows/geometry_steps.py", "compute_frames")])
    print(f"frames step: {args.frames} frames at {args.width}x{args.height}, seed {args.seed}; {os.cpu_count()} cores, "
          f"load average {load0:.1f} / {load1:.1f} / {load2:.1f} (before run 1 / before run 2 / after)")  # fmt: skip
    print(f"as the flow runs it: wall {wall:.2f} s, CPU (user+sys) {cpu:.2f} s, digest {digest}")
    print(f"profiled serial run: wall {wall_p:.2f} s, CPU {cpu_p:.2f} s, digest {digest_p}")
    print(f"(import open3d before the step: {t_imp:.1f} s wall, not in the table)")
    print(f"\n| {'part (profiled serial run)':38s} | {'CPU s':>6s} | {'share':>6s} |\n|{'-' * 40}|{'-' * 8}|{'-' * 8}|")
    for label, alts in PARTS:
        s = cum(alts)
        print(f"| {label:38s} | {s:6.2f} | {100 * s / total:5.1f}% |")
    print(f"| {'frames step (compute_frames)':38s} | {total:6.2f} | {100.0:5.1f}% |")
    if args.top:
        print()
        st.sort_stats("cumulative").print_stats(args.top)


if __name__ == "__main__":
    main()
