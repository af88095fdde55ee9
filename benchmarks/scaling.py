"""Batch scaling and orchestration overhead: ``semrecon batch`` on synthetic scenes against workers.

For each setting a fresh store, so every step is computed. Columns:

* ``wall``: the batch's wall time (``run_batch``: scene listing to written tables);
* ``start-up``: Prefect's API server start plus the task runner's (the Dask LocalCluster), the
  time until the batch flow's body starts; reported on its own, it does not scale with scenes;
* ``steps``: the sum over scenes and steps of the step times (``timings_s`` in each metrics.json);
* ``outputs``: the sum over scenes of writing the run folder (``wall_seconds`` minus its steps);
* ``tables``: writing the batch's CSV / Parquet tables, plots and report.html;
* ``shutdown``: the batch flow's end and the Dask cluster's close (fixed per batch, like start-up);
* ``overhead``: ``wall - start-up - shutdown - tables - (steps + outputs) / workers``, what the
  orchestration costs beyond the ideal split of the work over the workers (negative = noise);
  ``share`` is overhead / (wall - start-up - shutdown). The ``wall`` column is shown without start-up.

A second table splits the orchestration into the phases ``flows.batch`` stamps (``batch.json``),
summed over scenes: ``dispatch`` (a free worker, or the submission, to the scene task's body:
Dask scheduling + Prefect's task engine in the worker), ``flow in`` / ``flow out`` (creating and
closing the scene's subflow run), ``step tasks`` (the per-step task runs beyond their steps'
seconds), ``collect`` (the task body's end to the driver holding the result), ``shutdown`` (the
batch flow's end and the cluster's close, in ``wall``). Note: ``outputs`` of a Prefect setting
includes ``step tasks`` (both lie inside the scene's ``wall_seconds``).

``--subflow both`` (default) measures every Prefect setting twice: ``batch.scene_subflow=true``
(a flow run per scene, a task run per step) and ``false`` (the scene task calls the steps).

The plain-call peer (``runner.orchestrator=none``, the same scenes sequentially) is measured in the
same run. Then one longer scene (default 200 frames) through Prefect, sequentially, for the overhead
share of a realistic run, start-up aside. The machine's 2 cores are shared: figures are noisy.

    .venv/bin/python benchmarks/scaling.py --scenes 4 --frames 30 --workers 1 2 --single-frames 200 --subflow both
    .venv/bin/python benchmarks/scaling.py --scenes 0 --single-frames 200 --subflow true   # the long scene only
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from flows.batch import run_batch  # noqa: E402
from flows.config import compose  # noqa: E402


def measure(tmp: str, name: str, frames: int, size: tuple[int, int], seeds: list[int], overrides: list[str]) -> dict:
    folder = "".join(c if c.isalnum() else "_" for c in name)  # no commas or spaces in Hydra override values
    cfg = compose([f"dataset.num_frames={frames}", f"dataset.width={size[0]}", f"dataset.height={size[1]}",
                   f"batch.seeds=[{','.join(map(str, seeds))}]", "runner.progress=false", "runner.report=false",
                   f"paths.store={tmp}/{folder}/store", f"paths.outputs={tmp}/{folder}/out", *overrides], config_name="batch")  # fmt: skip
    if size[0] < 320:
        cfg.tracker.icp.finest_downsample = 0  # track small frames at full size, as the tests do
    t0 = time.perf_counter()
    result = run_batch(cfg)
    wall = time.perf_counter() - t0
    rows = result.rows
    assert all(r["status"] == "ok" for r in rows), [r.get("error") for r in rows]
    steps = sum(v for r in rows for k, v in r.items() if k.startswith("time_") and v)
    outputs = sum(r["wall_s"] for r in rows) - steps
    workers = 1 if cfg.batch.runner == "sequential" or cfg.runner.orchestrator == "none" else int(cfg.batch.workers)
    tables = result.extra["tables_s"]
    phases = result.extra.get("orchestration") or {}
    shutdown = phases.get("shutdown_s", 0.0)  # the batch flow's end and the Dask cluster's close: a fixed cost, like start-up
    overhead = wall - result.startup_s - shutdown - tables - (steps + outputs) / workers
    return {"setting": name, "scenes": len(rows), "workers": workers, "wall": wall, "startup": result.startup_s, "steps": steps,
            "outputs": outputs, "tables": tables, "overhead": overhead, "share": overhead / max(wall - result.startup_s - shutdown, 1e-9),
            "shutdown": shutdown, "phases": phases or None}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=4, help="0: only the long scene (--single-frames)")
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--size", type=int, nargs=2, default=(160, 120))
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--runner", default="dask", choices=["threads", "processes", "dask"])
    ap.add_argument("--single-frames", type=int, default=200)
    ap.add_argument("--single-size", type=int, nargs=2, default=(320, 240))
    ap.add_argument("--subflow", default="both", choices=["both", "true", "false"], help="batch.scene_subflow of the Prefect settings")
    args = ap.parse_args()
    seeds = list(range(args.scenes))
    subflows = {"both": [True, False], "true": [True], "false": [False]}[args.subflow]
    out = []
    with tempfile.TemporaryDirectory(prefix="semrecon-scaling-") as tmp:
        if seeds:  # --scenes 0: the long scene only
            out.append(measure(tmp, "plain calls", args.frames, args.size, seeds, ["runner.orchestrator=none", "batch.runner=sequential"]))
        else:  # the step stack's first use in this process (imports, numba kernels, writers), not reported: as the
            # batch settings before it do otherwise, so that the long scene's overhead does not hold one-off costs
            measure(tmp, "warm-up", 4, tuple(args.single_size), [0], ["runner.orchestrator=none", "batch.runner=sequential"])
        for w in args.workers if seeds else []:
            for sub in subflows:
                out.append(measure(tmp, f"prefect {args.runner} x{w}{'' if sub else ', no subflow'}", args.frames, args.size, seeds,
                                   [f"batch.runner={args.runner}", f"batch.workers={w}", f"batch.scene_subflow={str(sub).lower()}"]))  # fmt: skip
        if args.single_frames:
            for sub in subflows:
                out.append(measure(tmp, f"one {args.single_frames}-frame scene{'' if sub else ', no subflow'}", args.single_frames,
                                   tuple(args.single_size), [0], ["batch.runner=sequential", f"batch.scene_subflow={str(sub).lower()}"]))  # fmt: skip
    print(f"\nsynthetic scenes of {args.frames} frames at {args.size[0]}x{args.size[1]}; "
          f"the long scene {args.single_frames} frames at {args.single_size[0]}x{args.single_size[1]}; seconds\n")
    print("| setting | scenes | workers | wall | steps | outputs | tables | shutdown | overhead | overhead share |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in out:
        print(f"| {r['setting']} | {r['scenes']} | {r['workers']} | {r['wall'] - r['startup']:.1f} | {r['steps']:.1f} | {r['outputs']:.1f} "
              f"| {r['tables']:.1f} | {r['shutdown']:.1f} | {r['overhead']:.1f} | {100 * r['share']:.1f} % |")  # fmt: skip
    print("\nstart-up (Prefect API server + task runner / Dask cluster), not in the wall column above:")
    for r in out:
        p = r["phases"]
        split = (f" (Prefect import {p.get('import_s', 0.0):.1f} s, API server {p['api_startup_s']:.1f} s, batch flow run {p['flow_start_s']:.1f} s, task runner {p['runner_startup_s']:.1f} s)"
                 if p else "")  # fmt: skip
        print(f"  {r['setting']}: {r['startup']:.1f} s{split}")
    print("\norchestration phases, seconds summed over scenes (batch.json):\n")
    print("| setting | submit | dispatch | flow in | step tasks | flow out | collect | shutdown |")
    print("|---|---|---|---|---|---|---|---|")
    for r in out:
        if p := r["phases"]:
            print(f"| {r['setting']} | {p['submit_s']:.2f} | {p['dispatch_s']:.2f} | {p['flow_enter_s']:.2f} | {p['step_tasks_s']:.2f} "
                  f"| {p['flow_exit_s']:.2f} | {p['collect_s']:.2f} | {p['shutdown_s']:.2f} |")  # fmt: skip


if __name__ == "__main__":
    main()
