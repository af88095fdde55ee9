"""``python -m flows.precompile``: compile semrecon's numba kernels into numba's cache at set-up.

numba compiles a kernel at its first call, for the argument types of that call (not their sizes),
and ``cache=True`` keeps the machine code in ``NUMBA_CACHE_DIR`` (``tasks/__init__.py``). On an
empty cache the first ``semrecon run`` spent 43-57 CPU-s compiling (the tracker's kernels most of
it, then the renderer's and the depth segmentation's) inside its steps, and reported that as the
steps' time (benchmarks/RESULTS.md "make demo, the whole flow and its start-up"). ``make setup``
runs this once after installing, as an installer compiles, so the first run loads the kernels.

It runs the default config's whole flow, in process and without Prefect, on a tiny synthetic
scene (12 frames at 160x120) in a temporary folder that is deleted afterwards: every step calls
its kernels with the same argument types as a full run, so the same machine code is cached.
Nothing is written outside the temporary folder except numba's cache.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

# A scene the flow runs in a few seconds once compiled; sizes do not change what numba compiles.
TINY_SCENE = [
    "dataset.num_frames=12",
    "dataset.width=160",
    "dataset.height=120",
    "runner.orchestrator=none",
    "runner.progress=false",
    "scoring.gt_density_per_m2=400",
    "scoring.visibility_frame_stride=4",
]


def cached_kernel_files(cache_dir: str) -> int:
    """How many compiled-kernel files (``*.nbc``) numba's cache holds."""
    return sum(f.endswith(".nbc") for _, _, files in os.walk(cache_dir) for f in files)


def precompile(overrides: list[str] = ()) -> dict:
    """Run the tiny scene through the flow; (seconds, kernel files before / after, cache folder)."""
    import flows  # noqa: F401  (the run's environment first: numba's cache folder, BLAS threads)
    from flows.config import compose
    from flows.reconstruct import reconstruct

    cache_dir = os.environ["NUMBA_CACHE_DIR"]
    before, t0 = cached_kernel_files(cache_dir), time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="semrecon_precompile_") as tmp:
        cfg = compose([*TINY_SCENE, f"paths.store={tmp}/store", f"paths.outputs={tmp}/out", *overrides])
        reconstruct(cfg, os.path.join(tmp, "out", "run"))
    return {"seconds": time.perf_counter() - t0, "before": before, "after": cached_kernel_files(cache_dir),
            "cache_dir": cache_dir}


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m flows.precompile", description=__doc__.split("\n\n")[0])
    p.add_argument("overrides", nargs="*", help="config overrides of the run whose kernels to compile")
    a = p.parse_args(argv)
    r = precompile(a.overrides)
    print(f"numba kernels compiled or loaded in {r['seconds']:.1f} s: {r['after']} cached kernel files "
          f"({r['after'] - r['before']} new) in {r['cache_dir']}")


if __name__ == "__main__":
    main()
