"""Frame progress within steps during a batch: tqdm bars under the scene bar for the in-process
runners, rate-limited log lines ("[room0000] tsdf 6/6 frames") from process and Dask workers, which
reach the driver (stderr, Dask events); ``runner.progress=false`` turns both off."""

import logging
import re

import pytest
from omegaconf import OmegaConf

from flows.batch import run_batch
from flows.progress import LogProgress, frame_progress_mode
from tests.flows.test_batch import batch_cfg

TINY = ["dataset.num_frames=6", "runner.progress=true"]
LINE = re.compile(r"\[(room\d{4})\] (frames|tracking\+tsdf|tracking|tsdf) (\d+)/(\d+) frames")


def _lines(text: str) -> set[tuple[str, str, int, int]]:
    return {(m[1], m[2], int(m[3]), int(m[4])) for m in LINE.finditer(text)}


def test_log_progress_is_rate_limited_and_ends_with_the_last_frame_only_after_a_line(caplog):
    caplog.set_level(logging.INFO, logger="semrecon")
    with LogProgress(5, "[room0000] tsdf", every_s=3600) as bar:  # a short step: no line at all
        for _ in range(5):
            bar.update(1)
    assert not caplog.records
    with LogProgress(3, "[room0000] tsdf", every_s=0) as bar:  # every update
        for _ in range(3):
            bar.update(1)
    assert [r.getMessage().split(" (")[0] for r in caplog.records] == [f"[room0000] tsdf {i}/3 frames" for i in (1, 2, 3)]
    caplog.clear()
    bar = LogProgress(4, "[room0000] tsdf", every_s=10)
    bar.last -= 11  # ten seconds went by: one line now, and the closing one at 4/4
    bar.update(1)
    bar.update(3)
    bar.close()
    bar.close()
    assert [r.getMessage().split(" (")[0] for r in caplog.records] == ["[room0000] tsdf 1/4 frames", "[room0000] tsdf 4/4 frames"]


def test_frame_progress_auto_draws_bars_in_the_driver_and_other_values_are_refused():
    mode = lambda value: frame_progress_mode(OmegaConf.create({"runner": {"frame_progress": value}}))  # noqa: E731
    assert [mode("auto"), mode("bar"), mode("log"), mode(None)] == ["bar", "bar", "log", "bar"]
    with pytest.raises(ValueError, match="frame_progress"):
        mode("lines")


def test_a_sequential_batch_draws_frame_bars_and_progress_false_draws_none(tmp_path, capsys):
    run_batch(batch_cfg(tmp_path, *TINY, "batch.seeds=[0]", "runner.orchestrator=none", "batch.runner=sequential"))
    err = capsys.readouterr().err
    assert "scenes:" in err  # the scene bar ...
    # ... and one per step, for the running scene (the TSDF is fused while tracking: runner.live_mapping)
    for step in ("frames", "tracking+tsdf"):
        assert re.search(rf"room0000 {re.escape(step)}:\s+\d+%\|.*\| \d+/6 ", err), step

    run_batch(batch_cfg(tmp_path, *TINY, "batch.seeds=[1]", "runner.orchestrator=none", "batch.runner=sequential",
                        "runner.progress=false"))  # fmt: skip
    err = capsys.readouterr().err
    assert "scenes:" not in err and "room0001 tsdf" not in err and not _lines(err)


def test_process_workers_write_frame_lines_not_bars_to_the_drivers_stderr(tmp_path, capfd):
    cfg = batch_cfg(tmp_path, *TINY, "batch.seeds=[0]", "runner.orchestrator=none", "batch.runner=processes",
                    "batch.workers=1", "runner.progress_log_s=0")  # fmt: skip
    assert run_batch(cfg).rows[0]["status"] == "ok"
    err = capfd.readouterr().err
    lines = _lines(err)
    for step in ("frames", "tracking+tsdf"):
        assert ("room0000", step, 6, 6) in lines, (step, sorted(lines))
    assert "room0000 tsdf:" not in err  # no bar drawn from the worker
    assert "[room0000] tsdf   computed in" in err  # the step lines come along


class _Records(logging.Handler):
    def __init__(self):
        super().__init__(logging.INFO)
        self.records: list[logging.LogRecord] = []

    def emit(self, record):
        self.records.append(record)


def test_dask_workers_send_frame_lines_and_step_lines_to_the_drivers_log(prefect_server, tmp_path):
    # On the semrecon logger itself: Prefect's and Dask's logging set-up may replace the root's handlers (caplog's).
    records, logger = _Records(), logging.getLogger("semrecon")
    level, logger.level = logger.level, logging.INFO
    logger.addHandler(records)
    try:
        cfg = batch_cfg(tmp_path, *TINY, "batch.seeds=[0]", "batch.runner=dask", "batch.workers=1", "runner.progress_log_s=0")
        assert run_batch(cfg).rows[0]["status"] == "ok"
    finally:
        logger.removeHandler(records)
        logger.setLevel(level)
    driver = "\n".join(r.getMessage() for r in records.records)  # records logged in the driver process
    lines = _lines(driver)
    for step in ("frames", "tracking+tsdf"):
        assert ("room0000", step, 6, 6) in lines, (step, sorted(lines))
    assert "[room0000] tsdf   computed in" in driver
