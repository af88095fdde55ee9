"""Does spawning Prefect's server before the imports shorten the start-up? ``semrecon run`` with the
early spawn (as it runs) and without it (``flows.prefect_api.spawn_ephemeral_server`` replaced by
a no-op, so the server starts when the flow first needs it, as before b89cd88), alternating, on a
4-frame demo room: the time until the frames step starts (its line's time minus its
``compute_seconds``), the process end and its CPU seconds (with children).

    .venv/bin/python benchmarks/startup_ab.py [--reps 3] [--frames 4]
"""

from __future__ import annotations

import argparse
import os
import re
import resource
import shutil
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_RUN = "import runpy, sys; sys.argv = ['semrecon', *sys.argv[1:]]; {patch}runpy.run_module('flows.cli', run_name='__main__')"
WRAP = {
    "early": _RUN.format(patch=""),
    "late": _RUN.format(patch="import flows.prefect_api as p; p.spawn_ephemeral_server = lambda *a, **k: False; "),
}


def one(mode: str, work: str, frames: int) -> tuple[float | None, float, float, int]:
    shutil.rmtree(work, ignore_errors=True)
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    args = [sys.executable, "-c", WRAP[mode], "run", f"paths.store={work}/store", f"paths.outputs={work}/out",
            f"dataset.num_frames={frames}", "runner.progress=false"]  # fmt: skip
    p = subprocess.Popen(args, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    start = None
    for line in p.stdout:
        m = re.search(r"frames +computed in ([0-9.]+) s", line)
        if m:
            start = time.perf_counter() - t0 - float(m.group(1))
    p.wait()
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    return start, time.perf_counter() - t0, r1.ru_utime + r1.ru_stime - r0.ru_utime - r0.ru_stime, p.returncode


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--frames", type=int, default=4)
    a = ap.parse_args()
    root = tempfile.mkdtemp(prefix="startup_ab_")
    print("| server spawn | rep | frames step starts | process end | CPU (with children) | load | exit |\n|---|---|---|---|---|---|---|")
    try:
        for rep in range(a.reps):
            for mode in ("late", "early") if rep % 2 == 0 else ("early", "late"):
                load = os.getloadavg()[0]
                start, end, cpu, rc = one(mode, os.path.join(root, f"{mode}{rep}"), a.frames)
                s = "-" if start is None else f"{start:.1f} s"
                print(f"| {mode} | {rep} | {s} | {end:.1f} s | {cpu:.1f} s | {load:.1f} | {rc} |", flush=True)
    finally:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
