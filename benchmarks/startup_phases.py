"""What ``semrecon run``'s start-up is spent on, part by part, in a fresh process: the imports in
the order a run makes them (wall and CPU seconds of each, on top of the ones before), then
Prefect's API server (``flows.prefect_api.EphemeralServer``): the wall time until it answers and
the CPU seconds of the server process itself (read from /proc, Linux).

    .venv/bin/python benchmarks/startup_phases.py [--no-server]

``flows`` is imported first, as ``semrecon`` does, so Open3D's import is measured with open3d.ml
deferred (``flows/open3d_import.py``); ``SEMRECON_FULL_OPEN3D=1`` measures it without that.
"""

from __future__ import annotations

import argparse
import importlib
import os
import resource
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

# A run's imports, in its order: the console and config checks, Prefect (its logging set-up and
# the server's spawn), the steps (zarr, Open3D, numba), the network (torch).
MODULES = ["hydra", "flows.cli", "flows.validation", "prefect", "zarr", "open3d", "numba", "flows.reconstruct",
           "tasks.synthetic.render", "torch", "flows.network_steps"]  # fmt: skip


def _cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _proc_cpu(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime, stime


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--no-server", action="store_true")
    a = ap.parse_args()
    load0 = os.getloadavg()[0]
    print(f"{os.cpu_count()} cores, load average {load0:.2f}\n| part | wall s | CPU s |\n|---|---|---|")
    total_w, total_c = 0.0, 0.0
    if os.environ.get("SEMRECON_FULL_OPEN3D") == "1":  # before flows: nothing deferred
        t, c = time.perf_counter(), _cpu()
        import open3d  # noqa: F401

        total_w, total_c = time.perf_counter() - t, _cpu() - c
        print(f"| import open3d (open3d.ml included, before flows) | {total_w:.2f} | {total_c:.2f} |")
    import flows  # noqa: F401

    for name in MODULES:
        t, c = time.perf_counter(), _cpu()
        importlib.import_module(name)
        dt, dc = time.perf_counter() - t, _cpu() - c
        total_w, total_c = total_w + dt, total_c + dc
        print(f"| import {name} | {dt:.2f} | {dc:.2f} |")
    print(f"| imports in all | {total_w:.2f} | {total_c:.2f} |")
    if not a.no_server:
        from flows.prefect_api import EphemeralServer

        server = EphemeralServer()
        t, c = time.perf_counter(), _cpu()
        server.start(600)
        dt, dc = time.perf_counter() - t, _cpu() - c
        print(f"| Prefect API server: spawn to /api/health (this process: waiting) | {dt:.2f} | {dc:.2f} |")
        print(f"| Prefect API server: its own CPU | | {_proc_cpu(server.process.pid):.2f} |")
        server.stop()
    print(f"load average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
