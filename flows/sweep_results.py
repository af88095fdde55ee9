"""The results of a Hydra sweep (``semrecon run -m ...``) as one table and plots in its multirun folder.

``SweepResults`` is a Hydra callback (configured in ``conf/config.yaml``):

* ``on_multirun_start``: when the runs go through Prefect, one API server for the whole sweep, its
  URL exported so that members in other processes (``hydra/launcher=joblib``) use it instead of each
  starting an ephemeral server on the same SQLite database (they lock each other).
* ``on_multirun_end``: every member's ``metrics.json`` and ``.hydra/overrides.yaml`` collected into
  ``sweep_results.csv`` / ``.parquet`` (a row per member: the swept parameters, the metrics,
  per-step seconds and cached flags), a PNG per headline metric against each swept parameter (a
  line per value of the other swept parameters) and ``report.html``.

``collect_sweep(folder)`` does the collecting, so a sweep's folder can be tabulated again later.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
from typing import Any

import yaml
from hydra.experimental.callback import Callback
from omegaconf import DictConfig

log = logging.getLogger("semrecon")

TABLE = "sweep_results"


def member_folders(folder: str) -> list[str]:
    """The sweep's member folders (those Hydra wrote ``.hydra/overrides.yaml`` in), by job number."""
    subs = [d for d in os.listdir(folder) if os.path.isfile(os.path.join(folder, d, ".hydra", "overrides.yaml"))]
    return [os.path.join(folder, d) for d in sorted(subs, key=lambda d: (not d.isdigit(), int(d) if d.isdigit() else 0, d))]


def _value(text: str) -> Any:
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError:
        return text


def member_row(member: str) -> dict[str, Any]:
    """``member`` (folder name), ``status``, ``override:<key>`` for each command-line override, the metrics."""
    from flows.batch_table import metric_columns

    overrides = yaml.safe_load(open(os.path.join(member, ".hydra", "overrides.yaml"))) or []
    row: dict[str, Any] = {"member": os.path.basename(member)}
    for o in overrides:
        key, _, value = o.partition("=")
        row[f"override:{key.lstrip('+~')}"] = _value(value)
    path = os.path.join(member, "metrics.json")
    if not os.path.isfile(path):
        return {**row, "status": "no metrics.json"}
    metrics = json.load(open(path))
    return {**row, "status": "ok", "dataset": metrics.get("dataset"), "scene": metrics.get("scene"), **metric_columns(metrics)}


def swept_parameters(frame) -> list[str]:
    """Override columns whose value differs between members (the others were fixed for the sweep)."""
    cols = [c for c in frame.columns if c.startswith("override:")]
    return [c for c in cols if frame[c].astype(str).nunique() > 1]


def collect_sweep(folder: str) -> dict[str, Any]:
    """Write the sweep's table, plots and report; returns their paths and the swept parameters."""
    import pandas as pd

    from flows import report
    from flows.batch_table import _nullable

    rows = [member_row(m) for m in member_folders(folder)]
    frame = _nullable(pd.DataFrame(rows))
    params = swept_parameters(frame) if len(frame) else []
    frame = frame.rename(columns={p: p[len("override:"):] for p in params})
    params = [p[len("override:"):] for p in params]
    paths = {}
    for ext in ("csv", "parquet"):
        path = os.path.join(folder, f"{TABLE}.{ext}")
        tmp = f"{path}.partial-{os.getpid()}"
        frame.to_csv(tmp, index=False) if ext == "csv" else frame.astype({c: "string" for c in frame.columns if frame[c].dtype == object}).to_parquet(tmp, index=False)
        os.replace(tmp, path)
        paths[ext] = path
    ok = frame[frame.status == "ok"] if "status" in frame else frame
    metrics = report.numeric_headline(ok)
    plots = []
    for p in params:
        others = [q for q in params if q != p]
        plots += report.plot_metrics(ok, p, metrics, os.path.join(folder, "plots"), group_by=others)
    shown = ["member", "status", *params, *metrics] + [c for c in frame.columns if c.startswith(("cached_", "time_"))]
    paths["report"] = report.write_table_report(folder, f"semrecon sweep {os.path.basename(folder)}",
                                                [("Members", frame[[c for c in shown if c in frame]])], plots)  # fmt: skip
    return {"paths": paths, "plots": plots, "parameters": params, "members": len(frame)}


class SweepResults(Callback):
    def __init__(self) -> None:
        self._api = contextlib.ExitStack()

    def __getstate__(self) -> dict:  # the joblib launcher pickles the callbacks to its members: the
        return {}  # server context stays with the driver, the members find it in PREFECT_API_URL

    def __setstate__(self, state: dict) -> None:
        self._api = contextlib.ExitStack()

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        runner = config.get("runner") or {}
        if runner.get("orchestrator") == "prefect":
            from flows.prefect_api import prefect_api

            self._api.enter_context(prefect_api(runner.get("prefect_api_url")))

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        try:
            folder = str(config.hydra.sweep.dir)
            if os.path.isdir(folder):
                out = collect_sweep(folder)
                print(f"sweep results: {out['paths']['csv']} ({out['members']} members, swept: {', '.join(out['parameters']) or 'nothing'})")
                print(f"sweep report: {out['paths']['report']}", flush=True)
        finally:
            self._api.close()
