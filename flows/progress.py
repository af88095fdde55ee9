"""Frame progress of a step: a tqdm bar that leaves one line when it closes (``KeptBar``) where
this process owns the terminal, rate-limited log lines (``LogProgress``) where it does not (a
batch's process and Dask workers), chosen by ``runner.frame_progress``. ``SceneContext.bar``
(``flows.steps``) is how a step asks for one.
"""

from __future__ import annotations

import logging
import time

from omegaconf import DictConfig, OmegaConf
from tqdm.auto import tqdm

log = logging.getLogger("semrecon")


def frame_bar(cfg: DictConfig, scene: str, total: int, what: str, enabled: bool) -> "tqdm | LogProgress":
    """Frame progress of one step (``runner.progress``, ``runner.frame_progress``): a tqdm bar where
    this process owns the terminal (``semrecon run``, a batch's sequential and threads runners:
    one line per running scene, under the scene bar), rate-limited log lines where it does not
    (a batch's process and Dask workers: ``flows.batch`` sends them on to the driver)."""
    if enabled and frame_progress_mode(cfg) == "log":
        every = OmegaConf.select(cfg, "runner.progress_log_s", default=10.0)
        return LogProgress(total, f"[{scene}] {what}", float(10.0 if every is None else every))
    return KeptBar(total=total, desc=f"{scene} {what}", unit="frame", disable=not enabled, leave=False, mininterval=1.0)


class KeptBar(tqdm):
    """A tqdm bar that leaves one line on the ``semrecon`` logger when it closes, "[room0000] tsdf
    150/150 frames, 5.9 s, 26 fps": the bar itself vanishes (``leave=False``, so bars of several
    scenes do not pile up), the record of the step's progress stays on the console and in the log."""

    def close(self) -> None:
        if self.disable or getattr(self, "_kept", False):
            return super().close()
        self._kept = True
        n, total, elapsed = self.n, self.total, self.format_dict.get("elapsed", 0.0)
        desc = self.desc.rstrip(": ")
        super().close()
        rate = f", {n / elapsed:.0f} fps" if elapsed > 0.05 and n else ""
        scene, _, what = desc.partition(" ")
        log.info("[%s] %s %d/%d frames, %.1f s%s", scene, what, n, total or n, elapsed, rate)


def in_worker_process() -> bool:
    """True in a process that a runner started to run scenes (a process-pool child, a Dask worker):
    its stderr is not the driver's terminal line, so a bar drawn there garbles the driver's."""
    import multiprocessing
    import sys

    if multiprocessing.parent_process() is not None:
        return True
    if "distributed" in sys.modules:
        from distributed import get_worker

        try:
            get_worker()
            return True
        except ValueError:
            pass
    return False


def frame_progress_mode(cfg: DictConfig) -> str:
    """``runner.frame_progress``: bar | log | auto (log in a worker process, else bar)."""
    mode = str(OmegaConf.select(cfg, "runner.frame_progress", default="auto") or "auto")
    if mode not in ("auto", "bar", "log"):
        raise ValueError(f"runner.frame_progress must be auto, bar or log, got {mode!r}")
    if mode == "auto":
        return "log" if in_worker_process() else "bar"
    return mode


class LogProgress:
    """tqdm's ``update`` / ``close`` as log lines on the ``semrecon`` logger, "[room0001] tsdf 120/300
    frames (12.0 s, 10.0/s)", at most one per ``every_s`` seconds (0: every update). A step that
    logged a line ends with one at its last frame; a step shorter than ``every_s`` logs none (its
    "computed in" line says enough)."""

    def __init__(self, total: int, desc: str, every_s: float = 10.0, unit: str = "frames"):
        self.total, self.desc, self.every_s, self.unit = int(total), desc, float(every_s), unit
        self.n, self.lines, self.closed = 0, 0, False
        self.t0 = self.last = time.monotonic()

    def update(self, n: int = 1) -> None:
        self.n += n
        now = time.monotonic()
        if now - self.last >= self.every_s and (self.n < self.total or self.every_s == 0):
            self.last = now
            self._line(now)

    def _line(self, now: float) -> None:
        elapsed = now - self.t0
        rate = f", {self.n / elapsed:.1f}/s" if elapsed >= 0.5 else ""
        log.info("%s %d/%d %s (%.1f s%s)", self.desc, self.n, self.total, self.unit, elapsed, rate)
        self.lines += 1

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            if self.lines and self.every_s > 0:
                self._line(time.monotonic())

    def __enter__(self) -> "LogProgress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
