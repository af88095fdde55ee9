"""Time and peak memory of one forward pass of SemanticReconNet (2D-3D) vs its 3D branch alone.

Scene: the synthetic room of ``tasks.nn.toy_scene`` (5.5 x 4.5 x 2.8 m, four furniture boxes),
voxelised at 5 cm (~50k voxels), 3.5 cm (~105k) and 2.5 cm (~200k); 3 or 5 views (ray-cast depth and
labels) at the config's image size (tiny: 48x64, mid / paper: 240x320). The config's voxel size
is set to the scene's. Networks: presets ``tiny``, ``mid``, ``paper`` (``tasks.nn.network_config``)
and their ``-3d`` variants (MinkUNet alone), in eval mode under ``torch.no_grad()`` (``--grad``:
train mode with autograd, what a training step's forward holds).

Each case runs in its own subprocess: build scene and network, one warm-up forward, then timed
forwards, each on a fresh coordinate manager (so kernel maps are rebuilt, as for a new scene).
"forward" is the median wall time of --repeats (5; 1 when warm-up x 2 x repeats > --budget),
"cpu" the median process CPU time (steadier than wall time when the cores are shared); "floor"
the median CPU time of the same forward's sparse-convolution GEMMs alone (``gemm_floor``: per
convolution and kernel offset, the pair count and channel sizes logged during the warm-up, run
as ``torch.matmul`` on pre-made inputs; timed right after each timed forward), and "forward /
floor" the median of cpu / floor over those pairs: what the gathers, scatters, kernel maps, the
2D pyramid, the projection and the feature-wise layers add on top of the arithmetic;
"peak" is the highest RSS seen during one more forward after the timed ones (sampled every 2 ms
from /proc/self/statm) and "+fwd" that peak minus the RSS just before it, after ``malloc_trim`` has
returned the freed memory (tracemalloc does not see torch's allocator). A case
predicted (from the same config's 5 cm case, x4 voxels) to need more than --budget seconds or
more than the available memory is skipped with the reason printed, as is one that runs past
2 x --budget. Default 1 thread: on shared cores a second intra-op thread's barrier waits can
cost far more than it gains (a tiny forward went from 0.12 s to 38 s under load).

Run from the repository root:
    .venv/bin/python benchmarks/network_forward.py                    # tiny, mid, paper
    .venv/bin/python benchmarks/network_forward.py --configs tiny mid --threads 2 --grad
    .venv/bin/python benchmarks/network_forward.py --configs paper --voxels 0.05 --views 3
    .venv/bin/python benchmarks/network_forward.py --configs paper --voxels 0.035 --views 5 \
        --budget 600                                     # issue 14's target case (~105k voxels)
"""

from __future__ import annotations

import argparse
import ctypes
import gc
import json
import os
import statistics
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

ROOM = ((0.0, 0.0, 0.0), (5.5, 4.5, 2.8))
PAGE = os.sysconf("SC_PAGE_SIZE")
libc = ctypes.CDLL("libc.so.6")


def rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * PAGE


def available_bytes() -> int:
    with open("/proc/meminfo") as f:
        for line in f:
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    return 0


class PeakRSS:
    """Highest RSS seen by a 2 ms sampler thread while the block runs."""

    def __enter__(self):
        self.before = self.peak = rss_bytes()
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()
        return self

    def _run(self):
        while not self._stop.wait(0.002):
            self.peak = max(self.peak, rss_bytes())

    def __exit__(self, *exc):
        self._stop.set()
        self._t.join()
        self.peak = max(self.peak, rss_bytes())


def build_case(config: str, voxel: float, views: int, three_d: bool, grad: bool):
    """(forward, scene): ``forward()`` runs the network on the scene's voxels, each call on a
    fresh coordinate manager (kernel maps rebuilt, as for a new scene)."""
    import torch

    from tasks.nn.network_config import network_config
    from tasks.nn.sp_block import SemanticReconNet
    from tasks.nn.sparse import SparseTensor
    from tasks.nn.toy_scene import make_toy_scene

    base = network_config(config + ("-3d" if three_d else ""))
    cfg = replace(base, sp_block=replace(base.sp_block, voxel_size=voxel))
    scene = make_toy_scene(voxel, views, cfg.image_size, room=ROOM, furniture=4, seed=0)
    torch.manual_seed(0)
    net = SemanticReconNet(cfg).train(grad)
    v = None if three_d else scene.views

    def forward():
        x = SparseTensor(scene.voxels.feats, scene.voxels.coords)  # fresh manager
        with torch.set_grad_enabled(grad):
            return net(x, v).feats

    forward.net = net  # for benchmarks that switch the network's layers (forward_ab.py)
    return forward, scene


def run_case(config: str, voxel: float, views: int, three_d: bool, grad: bool,
             threads: int, budget: float, repeats: int) -> dict:
    import torch

    torch.set_num_threads(threads)
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from gemm_floor import floor_seconds, record_convs, summary

    forward, scene = build_case(config, voxel, views, three_d, grad)
    t0 = time.perf_counter()
    with record_convs() as records:  # the warm-up logs the GEMMs' shapes
        forward()
    warm = time.perf_counter() - t0
    repeats = repeats if warm * 2 * repeats < budget else 1
    times, cpu, floors = [], [], []
    for _ in range(repeats):  # forward and floor interleaved: both see the same load
        t0, c0 = time.perf_counter(), time.process_time()
        out = forward()
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        assert torch.isfinite(out).all()
        del out
        floors.append(floor_seconds(records))
    # memory last, in a forward of its own: handing the freed memory back (malloc_trim) and the
    # sampler thread must not touch the timed forwards (after a trim every later forward paid
    # its page faults again: paper 5.46 s timed with it, RESULTS "Network forward pass")
    gc.collect()
    libc.malloc_trim(0)  # hand the freed memory back, so RSS before = baseline
    with PeakRSS() as mem:
        forward()
    return dict(voxels=len(scene.voxels), time=statistics.median(times),
                cpu=statistics.median(cpu), floor=statistics.median(floors),
                ratio=statistics.median(c / f for c, f in zip(cpu, floors)), runs=len(times),
                peak=mem.peak, delta=mem.peak - mem.before, load=os.getloadavg()[0],
                **summary(records))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--configs", nargs="+", default=["tiny", "mid", "paper"])
    ap.add_argument("--voxels", type=float, nargs="+", default=[0.05, 0.035, 0.025],
                    help="voxel sizes (m): 0.05 ~ 50k voxels, 0.035 ~ 105k, 0.025 ~ 200k")
    ap.add_argument("--views", type=int, nargs="+", default=[3, 5])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--budget", type=float, default=60.0,
                    help="seconds per case: a case predicted past it is skipped, one whose "
                         "warm-up x 2 x --repeats passes it runs once")
    ap.add_argument("--repeats", type=int, default=5, help="timed forwards (and floors)")
    ap.add_argument("--grad", action="store_true", help="train mode with autograd")
    ap.add_argument("--case", nargs=4, metavar=("CONFIG", "VOXEL", "VIEWS", "3D"),
                    help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.case:
        c, vx, nv, three = args.case
        res = run_case(c, float(vx), int(nv), three == "1", args.grad, args.threads,
                       args.budget, args.repeats)
        print("RESULT " + json.dumps(res))
        return

    import torch
    print(f"torch {torch.__version__}, {args.threads} thread(s), os.cpu_count()={os.cpu_count()}, "
          f"{'train mode + autograd' if args.grad else 'eval, no_grad'}; load average "
          f"{os.getloadavg()[0]:.1f} at start")
    rows, seen = [], {}
    for config in args.configs:
        for voxel in sorted(args.voxels, reverse=True):  # coarse (small) first: predictions
            for views, three in [(nv, False) for nv in args.views] + [(0, True)]:
                key = (config, views, three)
                name = f"{config}{'-3d' if three else ''}"
                label = (name, voxel, views if not three else "-")
                if key in seen:  # predict from the same config's coarser case
                    v0, t0, d0 = seen[key]
                    f = (v0 / voxel) ** 2  # voxel count ~ surface / voxel_size**2
                    if t0 * f > args.budget:
                        rows.append((*label, None, f"skipped: predicted {t0 * f:.0f} s "
                                                   f"(x{f:.0f} the {v0} m case) > budget"))
                        continue
                    if d0 * f > 0.8 * available_bytes():
                        rows.append((*label, None, f"skipped: predicted {d0 * f / 2**30:.1f} "
                                                   "GiB > available memory"))
                        continue
                cmd = [sys.executable, __file__, "--case", config, str(voxel), str(views),
                       "1" if three else "0", "--threads", str(args.threads),
                       "--budget", str(args.budget), "--repeats", str(args.repeats)]
                if args.grad:
                    cmd.append("--grad")
                try:
                    p = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT,
                                       timeout=2 * args.budget + 60)
                except subprocess.TimeoutExpired:
                    rows.append((*label, None, f"skipped: ran past {2 * args.budget:.0f} s"))
                    continue
                line = [ln for ln in p.stdout.splitlines() if ln.startswith("RESULT ")]
                if p.returncode or not line:
                    err = (p.stderr.strip().splitlines() or ["?"])[-1]
                    rows.append((*label, None, f"failed (rc {p.returncode}): {err}"))
                    continue
                res = json.loads(line[0][7:])
                seen[key] = (voxel, res["time"], res["delta"])
                rows.append((*label, res, ""))
                print(f"  {name} voxel={voxel} views={views}: {res['voxels']} voxels, "
                      f"{res['time']:.2f} s, cpu {res['cpu']:.2f} s, floor {res['floor']:.2f} s",
                      flush=True)
    print("\n| config | voxel (m) | views | voxels | forward (s) | cpu (s) | floor (s) | "
          "forward / floor | GEMMs | GFLOP | runs | peak RSS (MiB) | +fwd (MiB) | load | note |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name, voxel, views, res, note in rows:
        if res is None:
            print(f"| {name} | {voxel} | {views} |" + " |" * 11 + f" {note} |")
        else:
            print(f"| {name} | {voxel} | {views} | {res['voxels']} | {res['time']:.2f} | "
                  f"{res['cpu']:.2f} | {res['floor']:.2f} | {res['ratio']:.2f} | "
                  f"{res['gemms']} | {res['gflop']:.1f} | {res['runs']} | "
                  f"{res['peak'] / 2**20:.0f} | {res['delta'] / 2**20:.0f} | {res['load']:.1f} | |")
    print("load: 1-minute load average when the case ended (2 cores; > 2 means shared); "
          "forward / floor: median over the runs of cpu / floor, each pair timed back to back")


if __name__ == "__main__":
    main()
