"""``semrecon batch``: ``reconstruct`` mapped over the scenes of a split, one row per scene in a table.

* Scenes: ``batch.scenes_file`` (one name per line), else ``dataset.split`` through the dataset's
  reader (``tasks.io.list_scenes``), else for the synthetic dataset ``batch.seeds`` / ``num_scenes``.
* Runner: ``batch.runner`` = sequential | threads | processes | dask; under Prefect these are its
  task runners (dask = prefect-dask's ``DaskTaskRunner``: a LocalCluster of ``batch.workers``
  single-threaded worker processes, or the cluster at ``batch.dask_address``). Each scene is one
  task that runs the ``reconstruct_scene`` flow as a subflow, so the UI shows one flow run per scene
  (``batch.scene_subflow=false``: the task calls the steps directly, the UI shows the scene tasks
  only, and the per-scene flow run and per-step task runs are not paid for).
* ``batch.json`` holds the orchestration phases (Prefect import, API and runner start-up, dispatch,
  subflow enter/exit, per-step tasks, result collection, shutdown), summed over scenes, and per scene.
* Frame progress: the in-process runners draw the steps' tqdm bars under the scene bar; process and
  Dask workers log rate-limited lines instead (``flows.steps.LogProgress``), which reach the driver:
  a Dask worker forwards its ``semrecon`` records as Dask events (``worker_logging``), a process-pool
  child writes them to the stderr it inherited. ``runner.progress=false`` turns both off.
* A scene that fails is a row with ``status=failed`` and its error; the others go on.
* The batch folder is fixed by the shared config (``<dataset>-<hash>``), so the same command finds
  it again: a scene whose ``metrics.json`` there was written with the same config, and whose
  artifacts are all still complete in the store, is read back; every other scene is run, and the
  store recomputes only its missing steps.
* Tables: ``scenes.csv|parquet`` (status, metrics, per-step seconds and cached flags) and
  ``aggregate.csv|parquet``: the mean of each metric over the finished scenes and the split-level
  mIoU / mAcc from the summed confusion matrices (the ScanNet benchmark pools points over the split;
  the mean of per-scene mIoUs is a different, noisier number): ``flows.batch_table``.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import sys
import threading
import time
from typing import Callable

from omegaconf import DictConfig, OmegaConf

from flows import config as _config  # noqa: F401  (registers the resolvers)
from flows.batch_scenes import BatchResult, SceneJob, batch_folder, read_back, scene_jobs, scene_names  # noqa: F401 (the tests')
from flows.batch_table import aggregate_rows, scene_row, summary_lines, write_tables  # noqa: F401 (summary_lines: the CLI)

log = logging.getLogger("semrecon")

RUNNERS = ("sequential", "threads", "processes", "dask")
LOG_TOPIC = "semrecon-log"  # Dask event topic: the workers' semrecon log records, re-logged by the driver


# -- one scene --------------------------------------------------------------------------------------
SCENE_LOG = "scene.log"  # in the scene's folder: the traceback of its failure


def run_scene_job(job: SceneJob, orchestrated: bool, submitted: float | None = None) -> dict:
    """One scene, in whatever process or thread the runner put it: the Prefect subflow (``orchestrated``),
    or plain calls. Returns its metrics plus ``_phases``: wall-clock stamps and seconds of the
    orchestration around the scene's own work (``flows.batch.phase_summary`` sums them).

    The scene's console is a single run's: its first line (what runs, on which data, where its
    outputs go), its step lines with "[k/n]", and on failure the traceback in ``scene.log`` in its
    folder. The failing step and that path travel with the exception (``semrecon_failure``) to the
    driver, which prints the two short lines (``_record``)."""
    from flows.cli_console import failed_step, first_line, write_traceback
    from flows.reconstruct import reconstruct

    phases = {"submitted": submitted, "task_in": time.time(), "worker": f"{os.getpid()}/{threading.get_ident()}"}
    worker_logging()
    os.makedirs(job.output_dir, exist_ok=True)
    cfg = OmegaConf.create(job.cfg)
    log.info("%s", first_line(cfg, job.output_dir, lead=f"[{job.scene}] scene"))
    try:
        if orchestrated:
            metrics = dict(_timed_scene_flow(phases)(job.cfg, job.output_dir))
        else:
            metrics = dict(reconstruct(cfg, job.output_dir).metrics)
    except Exception as e:
        path = write_traceback(os.path.join(job.output_dir, SCENE_LOG), e, f"scene {job.scene} failed")
        e.semrecon_failure = {"step": failed_step(e), "log": path}  # pickled with it to the driver
        raise
    phases["task_out"] = time.time()
    metrics["_phases"] = phases
    return metrics


def scene_failure_lines(job: SceneJob, exc: BaseException) -> list[str]:
    """"[room0001] scene failed in step poses (synthetic/room0001): ValueError: ..." and the path
    of the scene's log with the traceback (written where the scene ran)."""
    from flows.cli_console import failed_step, failure_lines, scene_name

    info = getattr(exc, "semrecon_failure", None) or {}
    where = scene_name(OmegaConf.create(job.cfg))
    step = info.get("step") or failed_step(exc)
    path = info.get("log") or os.path.join(job.output_dir, SCENE_LOG)
    return failure_lines(exc, "scene", where, step, path, prefix=f"[{job.scene}] ")


def _timed_scene_flow(phases: dict):
    """``flows.reconstruct.reconstruct_scene_flow``'s flow (same name, same step tasks), timed: the
    seconds from calling the flow to its body (flow run created, engine started), the step tasks'
    own cost (each task call minus its step's seconds) and from the body's end to the call's return."""
    from prefect import flow

    from flows.reconstruct import _prefect_runner, reconstruct

    step_task = _prefect_runner()
    phases["step_tasks_s"], phases["step_tasks"] = 0.0, 0

    def timed_runner(step_name, ctx, upstream):
        t = time.perf_counter()
        outcome = step_task(step_name, ctx, upstream)
        phases["step_tasks_s"] += time.perf_counter() - t - outcome.seconds
        phases["step_tasks"] += 1
        return outcome

    @flow(name="reconstruct_scene", persist_result=False, log_prints=False, validate_parameters=False)
    def reconstruct_scene(cfg: dict, output_dir: str) -> dict:
        phases["flow_enter_s"] = time.perf_counter() - called
        metrics = reconstruct(OmegaConf.create(cfg), output_dir, timed_runner).metrics
        phases["body_out"] = time.perf_counter()
        return metrics

    def call(cfg: dict, output_dir: str) -> dict:
        nonlocal called
        called = time.perf_counter()
        metrics = reconstruct_scene(cfg, output_dir)
        phases["flow_exit_s"] = time.perf_counter() - phases.pop("body_out")
        return metrics

    called = 0.0
    return call


# -- feedback from worker processes -----------------------------------------------------------------
_worker_logging_done = False
_worker_logging_lock = threading.Lock()


class _DaskForward(logging.Handler):
    """A Dask worker's semrecon records as events on ``LOG_TOPIC``: the scheduler passes them on to
    the subscribed driver (``_subscribe_worker_logs``), on a LocalCluster as on a remote cluster."""

    def __init__(self, worker):
        super().__init__(logging.INFO)
        self.worker = worker

    def emit(self, record: logging.LogRecord) -> None:
        try:
            self.worker.log_event(LOG_TOPIC, {"name": record.name, "level": record.levelno, "msg": record.getMessage()})
        except Exception:  # a log line is never worth a scene
            self.handleError(record)


def worker_logging() -> None:
    """In a worker process (once): the step lines and frame-progress lines of the semrecon logger
    reach the driver. A Dask worker forwards them as Dask events; a process-pool child (which
    inherits the driver's stderr) writes them there. The driver's own process is left alone."""
    global _worker_logging_done
    from flows.cli_console import count_steps
    from flows.progress import in_worker_process

    with _worker_logging_lock:
        if _worker_logging_done or not in_worker_process():
            return
        _worker_logging_done = True
        try:
            from distributed import get_worker

            handler: logging.Handler = _DaskForward(get_worker())
        except (ImportError, ValueError):
            handler = logging.StreamHandler()  # sys.stderr: the driver's terminal
            clear = "\r\x1b[2K" if getattr(sys.stderr, "isatty", lambda: False)() else ""  # over the scene bar's line
            handler.setFormatter(logging.Formatter(clear + "[%(asctime)s] %(message)s"))
        logger = logging.getLogger("semrecon")
        count_steps(logger)  # "[k/n]" on the step lines, as in a single run's console
        logger.addHandler(handler)
        logger.setLevel(logging.INFO)
        logger.propagate = False  # not twice through whatever the worker's root logger prints


def _relog(event) -> None:
    _, msg = event
    logging.getLogger(str(msg.get("name", "semrecon"))).log(int(msg.get("level", logging.INFO)), "%s", msg.get("msg", ""))


def _subscribe_worker_logs(client) -> None:
    try:
        client.subscribe_topic(LOG_TOPIC, _relog)
    except Exception as e:  # an older scheduler: the scenes run, their lines stay in the workers
        log.warning("batch: Dask worker log lines not forwarded: %s", e)


def phase_summary(phases: dict[str, dict]) -> dict[str, float]:
    """Seconds summed over scenes: ``dispatch`` (from the later of the scene's submission and its
    worker's previous scene's end, to the scene's task body starting: Dask scheduling, Prefect's task
    engine, shipping the job), ``flow_enter`` / ``flow_exit`` (the per-scene subflow), ``step_tasks``
    (the per-step Prefect tasks), ``collect`` (from the task body's end to the driver holding the
    result: Prefect's task end, the result transfer, the driver loop)."""
    out = {"dispatch_s": 0.0, "flow_enter_s": 0.0, "step_tasks_s": 0.0, "flow_exit_s": 0.0, "collect_s": 0.0}
    free: dict[int, float] = {}
    for p in sorted(phases.values(), key=lambda p: p["task_in"]):
        if p.get("submitted") is not None:
            out["dispatch_s"] += p["task_in"] - max(p["submitted"], free.get(p["worker"], 0.0))
        free[p["worker"]] = p["task_out"]
        for k in ("flow_enter_s", "step_tasks_s", "flow_exit_s"):
            out[k] += p.get(k, 0.0)
        if p.get("received") is not None:
            out["collect_s"] += p["received"] - p["task_out"]
    return {k: round(v, 3) for k, v in out.items()}


# -- the batch ------------------------------------------------------------------------------------
def run_batch(cfg: DictConfig) -> BatchResult:
    """Run (or read back) every scene, then write the tables. Returns the rows and the aggregate."""
    t0 = time.perf_counter()
    if cfg.batch.runner not in RUNNERS:
        raise ValueError(f"batch.runner must be one of {RUNNERS}, got {cfg.batch.runner!r}")
    folder = batch_folder(cfg)
    jobs = scene_jobs(cfg, folder)
    os.makedirs(folder, exist_ok=True)
    done = {j.scene: m for j in jobs if (m := read_back(j)) is not None}
    todo = [j for j in jobs if j.scene not in done]
    log.info("batch %s: %d scenes, %d read back, %d to run (%s, %d workers)", folder, len(jobs), len(done), len(todo),
             cfg.batch.runner, int(cfg.batch.workers))  # fmt: skip
    startup = 0.0
    extra: dict = {}
    outcomes: dict[str, tuple[dict | None, str | None]] = {}
    if todo:
        if cfg.runner.orchestrator == "prefect":
            outcomes, startup, extra = _run_with_prefect(cfg, todo)
        elif cfg.runner.orchestrator == "none":
            outcomes = _run_with_executor(cfg, todo)
        else:
            raise ValueError(f"runner.orchestrator must be 'prefect' or 'none', got {cfg.runner.orchestrator!r}")
    rows = []
    for j in jobs:
        if j.scene in done:
            rows.append(scene_row(j, done[j.scene], None, read_back=True))
        else:
            rows.append(scene_row(j, *outcomes[j.scene], read_back=False))
    aggregate = aggregate_rows(rows)
    t_tables = time.perf_counter()
    result = BatchResult(folder, rows, aggregate, t_tables - t0, startup, extra)
    write_tables(result)
    result.extra["tables_s"] = time.perf_counter() - t_tables  # CSV, Parquet, plots and report.html
    result.wall_s = time.perf_counter() - t0
    return result


@contextlib.contextmanager
def _progress(cfg: DictConfig, total: int):
    """The scene bar; while it shows, console log lines are written above the bars (tqdm.write)
    instead of through them (the frame bars of in-process runners, the lines of workers)."""
    from tqdm.auto import tqdm
    from tqdm.contrib.logging import logging_redirect_tqdm

    if not cfg.runner.progress:
        with tqdm(total=total, disable=True) as bar:
            yield bar
        return
    with logging_redirect_tqdm(), tqdm(total=total, desc="scenes", unit="scene") as bar:
        yield bar


def _record(outcomes: dict, job: SceneJob, get: Callable[[], dict], bar, phases: dict | None = None) -> None:
    try:
        metrics = dict(get())
        p = metrics.pop("_phases", None)
        if p is not None and phases is not None:
            phases[job.scene] = {**p, "received": time.time()}
        outcomes[job.scene] = (metrics, None)
        steps = ", ".join(k for k, v in metrics["steps"].items() if not v["cached"]) or "nothing"
        log.info("[%s] scene done in %.1f s (computed: %s)", job.scene, metrics["wall_seconds"], steps)
    except Exception as e:  # a scene's failure is its row, not the batch's end
        outcomes[job.scene] = (None, f"{type(e).__name__}: {e}")
        for line in scene_failure_lines(job, e):
            log.warning("%s", line)
    bar.update(1)


def _run_with_executor(cfg: DictConfig, todo: list[SceneJob]) -> dict:
    """runner.orchestrator=none: the same scenes through concurrent.futures (no Prefect)."""
    import concurrent.futures as cf
    import multiprocessing

    kind, workers = cfg.batch.runner, int(cfg.batch.workers)
    if kind == "dask":
        raise ValueError("batch.runner=dask goes through Prefect (prefect-dask): use runner.orchestrator=prefect")
    outcomes: dict = {}
    with _progress(cfg, len(todo)) as bar:
        if kind == "sequential":
            for j in todo:
                _record(outcomes, j, lambda j=j: run_scene_job(j, False), bar)
            return outcomes
        pool = (cf.ThreadPoolExecutor(workers) if kind == "threads"
                else cf.ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")))  # fmt: skip
        with pool:
            futures = {pool.submit(run_scene_job, j, False): j for j in todo}
            for f in cf.as_completed(futures):
                _record(outcomes, futures[f], f.result, bar)
    return outcomes


def task_runner(batch_cfg: DictConfig):
    """The Prefect task runner ``batch.runner`` names."""
    from prefect.task_runners import ProcessPoolTaskRunner, ThreadPoolTaskRunner

    kind, workers = batch_cfg.runner, int(batch_cfg.workers)
    if kind == "sequential":
        return ThreadPoolTaskRunner(max_workers=1)
    if kind == "threads":
        return ThreadPoolTaskRunner(max_workers=workers)
    if kind == "processes":
        return ProcessPoolTaskRunner(max_workers=workers)
    from prefect_dask import DaskTaskRunner

    if batch_cfg.get("dask_address"):
        return DaskTaskRunner(address=str(batch_cfg.dask_address))
    # One thread per worker process: the steps are CPU-bound and hold the GIL between numpy calls.
    # Workers stay daemonic processes (no child processes of their own): a scene runs in the worker.
    # They import the step stack when they start (start-up, paid once), not in their first scene.
    kwargs = {"n_workers": workers, "threads_per_worker": 1, "processes": True, "dashboard_address": ":0",
              "preload": ["flows.reconstruct", "tasks.tracking.icp_tracker", "prefect.flow_engine", "prefect.task_engine"]}
    return DaskTaskRunner(cluster_class="distributed.LocalCluster", cluster_kwargs=kwargs)


def _start_task_runner(batch_cfg: DictConfig) -> None:
    """Start the batch flow's task runner now. prefect-dask creates its LocalCluster (or connects to
    ``dask_address``) lazily, inside the first ``submit``: left there, the cluster's start (worker
    processes, their preloads) was charged to the first scene and to the orchestration overhead."""
    from prefect.context import FlowRunContext

    runner = FlowRunContext.get().task_runner
    if hasattr(type(runner), "client"):  # prefect_dask.DaskTaskRunner
        client = runner.client
        _subscribe_worker_logs(client)
        if not batch_cfg.get("dask_address"):
            client.wait_for_workers(int(batch_cfg.workers), timeout=120)


def _run_with_prefect(cfg: DictConfig, todo: list[SceneJob]) -> tuple[dict, float, dict]:
    t0 = time.perf_counter()  # Prefect's import (2-3 s on these cores, the first time in a process) is start-up too
    from prefect import flow, task
    from prefect.cache_policies import NO_CACHE
    from prefect.futures import as_completed

    from flows.prefect_api import prefect_api
    from flows.reconstruct import _quiet_prefect

    imported = time.perf_counter() - t0
    # batch.scene_subflow=false: each scene task calls the steps directly (no flow run per scene, no
    # task run per step): what the Prefect UI then shows is the batch flow and one task per scene.
    subflow = bool(cfg.batch.get("scene_subflow", True))
    scene_task = task(run_scene_job, name="scene", cache_policy=NO_CACHE, persist_result=False, retries=0)
    started: dict[str, float] = {}
    phases: dict[str, dict] = {}

    @flow(name="reconstruct_batch", task_runner=task_runner(cfg.batch), persist_result=False, validate_parameters=False)
    def reconstruct_batch(jobs: list[SceneJob]) -> dict:
        started["flow"] = time.perf_counter()
        _start_task_runner(cfg.batch)
        started["t"] = time.perf_counter()  # the API is up and the task runner (Dask cluster) started
        futures = {scene_task.with_options(task_run_name=f"scene/{j.scene}").submit(j, subflow, time.time()): j for j in jobs}
        started["submitted"] = time.perf_counter()
        outcomes: dict = {}
        with _progress(cfg, len(jobs)) as bar:
            for f in as_completed(list(futures)):
                _record(outcomes, futures[f], f.result, bar, phases)
        started["collected"] = time.perf_counter()
        return outcomes

    _quiet_prefect()
    for name in ("distributed", "prefect_dask"):  # Dask's start/stop lines at INFO drown the scene lines
        logging.getLogger(name).setLevel(logging.WARNING)
    with prefect_api(cfg.runner.get("prefect_api_url")) as api:
        outcomes = reconstruct_batch(todo)
    t_end = time.perf_counter()
    log.info("Prefect API %s (start-up %.1f s)", api["url"], api["startup_s"])
    startup = started.get("t", t0) - t0
    summary = {"import_s": round(imported, 3), "api_startup_s": round(api["startup_s"], 3),
               "flow_start_s": round(started.get("flow", t0) - t0 - imported - api["startup_s"], 3),
               "runner_startup_s": round(started.get("t", t0) - started.get("flow", t0), 3),
               "submit_s": round(started.get("submitted", t_end) - started.get("t", t0), 3),
               "shutdown_s": round(t_end - started.get("collected", t_end), 3),  # the batch flow's end, the cluster's close
               **phase_summary(phases), "scene_subflow": subflow}  # fmt: skip
    log.info("orchestration: %s", json.dumps(summary))
    return outcomes, startup, {"orchestration": summary, "phases": phases}
