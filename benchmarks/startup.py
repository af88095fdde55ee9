"""Start-up and the whole run of ``semrecon run``, timed as a process: time to the first line, to
the first step line, to the end, and the CPU seconds of the process and its children (Prefect's
API server among them), with every console line timestamped.

    .venv/bin/python benchmarks/startup.py [--numba-cache empty|warm] [--keep DIR] [-- OVERRIDES...]

It runs ``python -m flows.cli run`` (what ``semrecon run`` runs) with this file's checkout as the
working folder: copied into a git worktree of an earlier commit, it times that commit's code.

Each run gets an empty store and output folder (under a temporary folder, or ``--keep DIR``);
``--numba-cache empty`` points ``NUMBA_CACHE_DIR`` at an empty folder (a fresh clone's first
``make demo``), ``warm`` keeps the user's cache. The flow's own ``wall_seconds`` and the steps'
``compute_seconds`` are read from the run's ``metrics.json``. On a shared machine compare CPU
seconds; the load average is printed before and after.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import resource
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run(args: list[str], env: dict, echo: bool) -> tuple[list[tuple[float, str]], int, float, float]:
    """(timestamped lines, exit code, wall seconds, children's CPU seconds) of one process."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    p = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1, env=env, cwd=ROOT)
    lines = []
    for line in p.stdout:
        t = time.perf_counter() - t0
        for part in line.rstrip("\n").split("\r"):  # tqdm redraws with \r
            if part.strip():
                lines.append((t, part))
        if echo:
            print(f"{t:7.2f}  {line}", end="", flush=True)
    p.wait()
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return lines, p.returncode, wall, cpu


def first(lines: list[tuple[float, str]], pred) -> float | None:
    return next((t for t, s in lines if pred(s)), None)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--numba-cache", choices=("empty", "warm"), default="warm")
    ap.add_argument("--keep", help="folder for the store, outputs (and the empty numba cache); kept after")
    ap.add_argument("--quiet", action="store_true", help="do not echo the run's lines as they come")
    ap.add_argument("overrides", nargs="*", help="overrides for semrecon run (after --)")
    a = ap.parse_args()

    work = a.keep or tempfile.mkdtemp(prefix="semrecon_startup_")
    os.makedirs(work, exist_ok=True)
    env = dict(os.environ)
    if a.numba_cache == "empty":
        env["NUMBA_CACHE_DIR"] = tempfile.mkdtemp(prefix="numba_", dir=work)
    store, outputs = os.path.join(work, "store"), os.path.join(work, "out")
    # ``python -m flows.cli`` (what the ``semrecon`` script runs) from this file's checkout, so that
    # a second checkout (a git worktree of an earlier commit) is timed with its own code
    cmd = [sys.executable, "-m", "flows.cli", "run", f"paths.store={store}", f"paths.outputs={outputs}", *a.overrides]
    load0 = os.getloadavg()
    lines, rc, wall, cpu = run(cmd, env, not a.quiet)
    load1 = os.getloadavg()

    t_first = first(lines, lambda s: s.strip() != "")
    t_step = first(lines, lambda s: " computed in " in s or " cached " in s)
    metrics = {}
    found = sorted(glob.glob(os.path.join(outputs, "runs", "*", "*", "metrics.json")))
    if found:
        with open(found[-1]) as f:
            metrics = json.load(f)
    print(f"\ncommand: {' '.join(cmd)}")
    print(f"numba cache: {a.numba_cache}; {os.cpu_count()} cores; load average before {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}, "
          f"after {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f}; exit code {rc}")  # fmt: skip
    fmt = lambda t: "-" if t is None else f"{t:.2f} s"  # noqa: E731
    print(f"| first line | first step line | process end | process + children CPU | flow wall_seconds |")
    print(f"| {fmt(t_first)} | {fmt(t_step)} | {wall:.2f} s | {cpu:.1f} s | {metrics.get('wall_seconds', '-')} |")
    if metrics:
        steps = metrics.get("steps", {})
        print("steps (compute_seconds): " + ", ".join(f"{k} {v.get('compute_seconds', 0):.1f}" for k, v in steps.items()))
        extra = {k: v for k, v in metrics.items() if k.endswith("_seconds") and k != "wall_seconds"}
        if extra:
            print("also: " + ", ".join(f"{k} {v}" for k, v in extra.items()))
    if not a.keep:
        import shutil

        shutil.rmtree(work, ignore_errors=True)
    raise SystemExit(rc)


if __name__ == "__main__":
    main()
