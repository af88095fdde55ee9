"""What ``semrecon run`` (and each scene of ``semrecon batch``) says on the terminal: a first line before the heavy imports (what runs, on
which data, where the outputs go), an overall step counter on the step lines, and on failure one
or two lines (step, scene, cause) with the path of the log that holds the full traceback.

Prefect logs a failing task's traceback through its own loggers, and then the flow's, onto the
console. Here Prefect's loggers write to the run's log file instead (Hydra's ``cli.log`` in the
output folder), so the terminal gets the short report only.
"""

from __future__ import annotations

import logging
import os
import sys
import traceback
from typing import Any

from omegaconf import DictConfig, OmegaConf

log = logging.getLogger("semrecon")


def first_line(cfg: DictConfig, output_dir: str, lead: str = "semrecon run") -> str:
    """\"semrecon run: synthetic/room0000, 150 frames 640x480, tracker=icp, segmenter=simulated,
    prefect -> outputs/runs/...": from the config alone (no frame read, nothing heavy imported)."""
    d = cfg.dataset
    try:
        from flows.datasets import scene_id

        scene = scene_id(d)
    except (ValueError, KeyError, TypeError):
        scene = str(d.get("scene") or "?")
    where = f" ({d.root})" if d.get("root") else ""
    frames = f", {d.num_frames} frames" if d.get("num_frames") is not None else ""
    size = f" {d.width}x{d.height}" if d.get("width") and d.get("height") and d.name == "synthetic" else ""
    net = "network" if OmegaConf.select(cfg, "network.checkpoint") else "no network"
    return (f"{lead}: {d.name}/{scene}{where}{frames}{size}, tracker={cfg.tracker.method}, segmenter={cfg.segmenter.backend}, "
            f"{net}, orchestrator={cfg.runner.orchestrator} -> {output_dir}")  # fmt: skip


class StepCounter(logging.Filter):
    """Prefixes the step lines of ``flows.steps.run_step`` ("[room0000] poses computed in 2.6 s")
    with "[k/n]": the step's place among the n that ``flows.pipeline.plan`` runs for this config
    and scene (made again once the frames are read: a scene without 2D labels runs fewer), which
    ``reconstruct`` puts on the record. Other records pass unchanged; so does a record that an
    earlier counter already numbered (a batch's driver and its worker threads share one logger)."""

    def filter(self, record: logging.LogRecord) -> bool:
        position = getattr(record, "semrecon_position", None)
        if position is not None and not getattr(record, "semrecon_counted", False):
            record.msg = f"[{position[0]}/{position[1]}] {record.msg}"
            record.semrecon_counted = True
        return True


def count_steps(logger: logging.Logger = log) -> StepCounter:
    """The step counter on ``logger`` (added once)."""
    for f in logger.filters:
        if isinstance(f, StepCounter):
            return f
    counter = StepCounter()
    logger.addFilter(counter)
    return counter


def log_file(output_dir: str) -> str:
    """The run's log: Hydra's file handler on the root logger (``<output>/cli.log``), else ``<output>/semrecon.log``."""
    for h in logging.getLogger().handlers:
        if isinstance(h, logging.FileHandler):
            return h.baseFilename
    return os.path.join(output_dir, "semrecon.log")


def prefect_logs_to_file(path: str) -> None:
    """Import Prefect (its logging set-up replaces the root logger's handlers), then give the root
    its previous handlers back and send Prefect's records to ``path`` only, not to the terminal."""
    root = logging.getLogger()
    before = list(root.handlers)
    import prefect  # noqa: F401  (runs prefect.logging.configuration.setup_logging)

    for h in list(root.handlers):
        if h not in before:
            root.removeHandler(h)
    for h in before:
        if h not in root.handlers:
            root.addHandler(h)
    handler = next((h for h in before if isinstance(h, logging.FileHandler) and h.baseFilename == path), None)
    if handler is None:
        handler = logging.FileHandler(path)
        handler.setFormatter(logging.Formatter("[%(asctime)s][%(name)s][%(levelname)s] %(message)s"))
    prefect_logger = logging.getLogger("prefect")
    for h in list(prefect_logger.handlers):
        prefect_logger.removeHandler(h)
    prefect_logger.addHandler(handler)
    prefect_logger.propagate = False


def failed_step(exc: BaseException) -> str | None:
    """The name of the step whose ``run_step`` frame the traceback of ``exc`` (or its causes) passes."""
    seen: set[int] = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        tb, name = exc.__traceback__, None
        while tb is not None:
            if tb.tb_frame.f_code.co_name == "run_step" and "step" in tb.tb_frame.f_locals:
                name = getattr(tb.tb_frame.f_locals["step"], "name", name)
            tb = tb.tb_next
        if name:
            return name
        exc = exc.__cause__ or exc.__context__
    return None


def write_traceback(path: str, exc: BaseException, title: str) -> str:
    """Append ``title`` and the full traceback of ``exc`` to the log at ``path``; returns the path."""
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    with open(path, "a") as f:
        f.write(f"{title}:\n" + "".join(traceback.format_exception(exc)))
    return path


def failure_lines(exc: BaseException, what: str, where: str, step: str | None, log_path: str, prefix: str = "") -> list[str]:
    """The two terminal lines of a failure: "<what> failed in step <step> (<where>): <cause>" (the
    cause's first line, at most 400 characters) and "full traceback: <log>"."""
    cause = f"{type(exc).__name__}: {exc}".strip()
    first = cause.splitlines()[0] if cause else type(exc).__name__
    if len(first) > 400:
        first = first[:400] + " ..."
    return [f"{prefix}{what} failed{f' in step {step}' if step else ''} ({where}): {first}", f"{prefix}full traceback: {log_path}"]


def scene_name(cfg: DictConfig) -> str:
    """"<dataset>/<scene>" of a run's config (the dataset alone where the scene cannot be named)."""
    try:
        from flows.datasets import scene_id

        return f"{cfg.dataset.name}/{scene_id(cfg.dataset)}"
    except (ValueError, KeyError, TypeError):
        return str(cfg.dataset.name)


def report_failure(exc: BaseException, cfg: DictConfig, output_dir: str, command: str = "run") -> list[str]:
    """Write the full traceback to the run's log; return the short lines for the terminal."""
    path = write_traceback(log_file(output_dir), exc, f"semrecon {command} failed")
    return failure_lines(exc, f"semrecon {command}", scene_name(cfg), failed_step(exc), path)


def run_with_console(cfg: DictConfig, output_dir: str, run: Any, command: str = "run") -> Any:
    """``run(cfg, output_dir)`` with the console of this module (after ``first_line``): the step
    counter, Prefect's records in the log file, and a failure reported in 2 lines, exit status 1.
    ``semrecon batch`` runs under it too; each of its scenes reports its own failure
    (``flows.batch``: the same two lines, prefixed with the scene, the traceback in its folder)."""
    counter = count_steps()
    try:
        if cfg.runner.orchestrator == "prefect":
            prefect_logs_to_file(log_file(output_dir))
        return run(cfg, output_dir)
    except Exception as e:  # noqa: BLE001  (every failure gets the short report and the log)
        for line in report_failure(e, cfg, output_dir, command):
            print(line, file=sys.stderr, flush=True)
        raise SystemExit(1) from None
    finally:
        log.removeFilter(counter)
