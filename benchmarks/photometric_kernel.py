"""CPU time of the photometric normal-equation kernel (``tasks.tracking.icp_photometric``) against
another version of it, interleaved in one process on the same inputs, and whether both give the
same bytes.

The other version is a file that defines ``photometric_normal_equations`` with the same
arguments, e.g. the single-loop kernel before it was split into inlined helpers:

    git show fe06206:tasks/tracking/icp_kernels.py > /tmp/icp_kernels_fe06206.py
    OMP_NUM_THREADS=1 NUMBA_NUM_THREADS=1 .venv/bin/python benchmarks/photometric_kernel.py \\
        --against /tmp/icp_kernels_fe06206.py --level 1

Inputs: frames 0 and 5 of the 60-frame synthetic room of ``benchmarks/tracking.py`` (rendered
into ``artifacts/bench/`` on first use) at pyramid ``--level`` (0: 320x240, 1: 160x120), the
ground-truth relative pose, the tracker's photometric settings. The other file's kernels are
compiled afresh, not cached. The two versions take turns going first in each round.
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
import time
from pathlib import Path

import numpy as np
from numba.core.caching import NullCache
from numba.core.registry import CPUDispatcher

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from tasks.tracking import icp_kernels as K  # noqa: E402
from tasks.tracking.icp_params import ICPParams  # noqa: E402
from tasks.tracking.icp_photometric import photometric_normal_equations  # noqa: E402
from tasks.tracking.icp_tracker import ICPTracker  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--against", required=True, type=Path, help="a .py file defining photometric_normal_equations")
    ap.add_argument("--level", type=int, default=1, help="pyramid level (0 = finest)")
    ap.add_argument("--rounds", type=int, default=30)
    ap.add_argument("--calls", type=int, default=100, help="calls per round and version")
    args = ap.parse_args()
    import tracking as bench

    spec = importlib.util.spec_from_file_location("photometric_other", args.against)
    other = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(other)
    for f in vars(other).values():  # compiled afresh: numba cannot load its cache back for a module loaded so
        if isinstance(f, CPUDispatcher):
            f._cache = NullCache()
    data = bench.load_synthetic(60, 0, "default")
    p = ICPParams(photometric_weight=3e-3)
    tracker = ICPTracker(data.camera, p)
    src, ref = tracker.prepare(data.colors[5], data.depths[5]), tracker.prepare(data.colors[0], data.depths[0])
    s, r = src.level_maps(args.level), ref.level_maps(args.level)
    T = np.linalg.inv(data.reference[0]) @ data.reference[5]
    versions = {"this tree": photometric_normal_equations, str(args.against): other.photometric_normal_equations}
    rows = {name: np.empty((s.V.shape[0], K.NSUM)) for name in versions}

    def call(name):
        versions[name](s.V, s.I, r.V, r.I, r.Gx, r.Gy, r.fx, r.fy, r.cx, r.cy, T, p.photometric_max_depth_diff_m,
                       p.photometric_huber, p.photometric_min_gradient, 1, rows[name])

    for name in versions:
        call(name)  # compile
    seconds = {name: [] for name in versions}
    for k in range(args.rounds):
        for name in list(versions)[:: 1 if k % 2 else -1]:
            c0 = time.process_time()
            for _ in range(args.calls):
                call(name)
            seconds[name].append((time.process_time() - c0) / args.calls)
    w, h = s.V.shape[1], s.V.shape[0]
    for name, t in seconds.items():
        print(f"{name}: {w}x{h} median {1e6 * np.median(t):.1f} us, min {1e6 * np.min(t):.1f} us of CPU per call "
              f"({args.rounds} rounds of {args.calls} calls, interleaved)")
    a, b = rows.values()
    print("same bytes:", a.tobytes() == b.tobytes())


if __name__ == "__main__":
    main()
