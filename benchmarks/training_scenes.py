"""What a training scene costs: build (or read back) the synthetic scenes of the given seeds as
``semrecon train`` and ``benchmarks/ablation.py`` do (``flows.train.build_samples`` with
``conf/train.yaml``: 320x240, 100 frames, ground-truth poses), one seed at a time, and print the
seconds of each: a scene not yet in the store is rendered and fused (built), a cached one is only
read back. Run it twice on the same seeds to see both.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/training_scenes.py --seeds 1020 1021 ...
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/training_scenes.py --first 1020 --count 180
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from flows.config import compose  # noqa: E402
from flows.train import build_samples  # noqa: E402
from tasks.nn.network_config import network_config  # noqa: E402


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, nargs="*", default=[])
    p.add_argument("--first", type=int, default=None, help="with --count: seeds first .. first+count-1")
    p.add_argument("--count", type=int, default=0)
    p.add_argument("--network", default="small-fine-pts", help="preset whose voxel size the samples use")
    a = p.parse_args(argv)
    seeds = list(a.seeds) + (list(range(a.first, a.first + a.count)) if a.first is not None else [])
    if not seeds:
        p.error("give --seeds or --first/--count")
    cfg = compose(["runner.progress=false"], config_name="train")
    network, out = network_config(a.network), tempfile.mkdtemp(prefix="training-scenes-")
    t0, times = time.perf_counter(), []
    for seed in seeds:
        t = time.perf_counter()
        build_samples(cfg, [seed], network, out)
        times.append(time.perf_counter() - t)
        print(f"seed {seed}: {times[-1]:.1f} s (total {time.perf_counter() - t0:.0f} s)", flush=True)
    print(f"{len(seeds)} scenes in {sum(times):.1f} s: {sum(times) / len(times):.1f} s a scene "
          f"(min {min(times):.1f}, max {max(times):.1f}); store {cfg.paths.store}; load average "
          f"{os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
