"""The batch's tables: a row per scene from its ``metrics.json``, the aggregate (means, and split-level
mIoU / mAcc from the summed confusion matrices), written as CSV + Parquet + ``report.html``."""

from __future__ import annotations

import json
import os
from typing import TYPE_CHECKING, Any

import numpy as np

from flows.store import ArtifactStore

if TYPE_CHECKING:
    from flows.batch_scenes import BatchResult, SceneJob

# metrics.json keys that are not per-scene scalars (they go to their own columns or nowhere).
_NOT_METRICS = {"dataset", "scene", "timings_s", "fps", "steps", "provenance", "skipped_frame_reasons", "semantic_steps",
                "network_steps", "skipped_steps"}


def scene_row(job: SceneJob, metrics: dict | None, error: str | None, read_back: bool) -> dict:
    """One row: scene, status, error, whether read back, the scalar metrics, ``time_<step>_s`` (the
    seconds the step took in the run that wrote the scene's outputs) and ``cached_<step>`` (whether
    this batch invocation reused it: always true for a scene read back)."""
    row: dict[str, Any] = {"scene": job.scene, "status": "ok" if metrics else "failed", "error": error,
                           "read_back": read_back, "output_dir": job.output_dir}  # fmt: skip
    if not metrics:
        return row
    return {**row, **metric_columns(metrics, read_back)}


def metric_columns(metrics: dict, reused: bool = False) -> dict[str, Any]:
    """A run's metrics.json as flat columns: ``wall_s``, the scalar metrics, ``time_<step>_s`` and
    ``cached_<step>`` (all true when ``reused``: the run's outputs were read back, nothing ran)."""
    row: dict[str, Any] = {"wall_s": metrics.get("wall_seconds")}
    for k, v in metrics.items():
        if k not in _NOT_METRICS and k != "wall_seconds" and (v is None or isinstance(v, (int, float, str, bool))):
            row[k] = v
    for step, s in metrics.get("steps", {}).items():
        row[f"time_{step}_s"] = metrics.get("timings_s", {}).get(step)
        row[f"cached_{step}"] = True if reused else bool(s["cached"])
    return row


def aggregate_rows(rows: list[dict]) -> dict[str, dict]:
    """``{"mean": {metric: mean over ok scenes}, "split": {miou/macc metric: from summed confusions}}``."""
    import pandas as pd

    ok = [r for r in rows if r["status"] == "ok"]
    frame = pd.DataFrame(ok)
    mean = {}
    for col in frame.columns if len(frame) else []:
        if col in ("scene", "status", "error", "read_back", "output_dir") or col.startswith("cached_"):
            continue
        values = pd.to_numeric(frame[col], errors="coerce")
        if values.notna().any() and frame[col].map(lambda v: isinstance(v, (int, float)) and not isinstance(v, bool)).any():
            mean[col] = float(values.mean())
    mean["scenes_ok"], mean["scenes_failed"] = len(ok), len(rows) - len(ok)
    return {"mean": mean, "split": split_scores([r["output_dir"] for r in ok])}


def split_scores(output_dirs: list[str]) -> dict[str, float]:
    """Split-level scores of every step that stores ``gt_confusion``: its metrics ending in ``miou``
    / ``macc`` (not the ``_reconstructed`` variants) recomputed from the sum of the scenes' matrices."""
    from tasks.metrics import semantic as semantic_metrics

    sums: dict[str, np.ndarray] = {}
    names: dict[str, list[str]] = {}
    for out in output_dirs:
        metrics = json.load(open(os.path.join(out, "metrics.json")))
        store = ArtifactStore(metrics["provenance"]["config"]["paths"]["store"])
        for step, s in metrics["steps"].items():
            ref = store.lookup(metrics["dataset"], metrics["scene"], step, s["key"])
            group = store.open(ref) if ref else None
            if group is None or "gt_confusion" not in group:
                continue
            conf = np.asarray(group["gt_confusion"][:], np.int64)
            sums[step] = sums[step] + conf if step in sums else conf
            names[step] = [k for k in group.attrs.get("metrics", {}) if k.endswith(("miou", "macc"))]
    out: dict[str, float] = {}
    for step, conf in sums.items():
        for name in names[step]:
            score = semantic_metrics.miou(conf) if name.endswith("miou") else semantic_metrics.macc(conf)
            out[name] = float(score)
    return out


def write_tables(result: BatchResult) -> dict[str, str]:
    """scenes.csv / .parquet, aggregate.csv / .parquet and batch.json in the batch folder."""
    import pandas as pd

    paths = {}
    scenes = _nullable(pd.DataFrame(result.rows))
    agg = _nullable(pd.DataFrame([{"statistic": k, **v} for k, v in result.aggregate.items()]))
    for name, frame in (("scenes", scenes), ("aggregate", agg)):
        for ext in ("csv", "parquet"):
            path = os.path.join(result.folder, f"{name}.{ext}")
            tmp = f"{path}.partial-{os.getpid()}"
            frame.to_csv(tmp, index=False) if ext == "csv" else frame.to_parquet(tmp, index=False)
            os.replace(tmp, path)
            paths[f"{name}.{ext}"] = path
    paths["report.html"] = _write_report(result.folder, scenes, agg)
    summary = {"folder": result.folder, "wall_s": round(result.wall_s, 3), "startup_s": round(result.startup_s, 3),
               "scenes": [{k: r[k] for k in ("scene", "status", "error", "read_back")} for r in result.rows],
               "aggregate": result.aggregate, **result.extra}  # fmt: skip
    tmp = os.path.join(result.folder, f"batch.json.partial-{os.getpid()}")
    with open(tmp, "w") as f:
        f.write(json.dumps(summary, indent=2, default=str) + "\n")
    os.replace(tmp, os.path.join(result.folder, "batch.json"))
    return paths


def _write_report(folder: str, scenes, agg) -> str:
    """report.html: the aggregate, the scene table (headline columns first) and a plot per headline metric."""
    from flows import report

    headline = report.numeric_headline(scenes)
    first = ["scene", "status", "error", "read_back", *headline, "wall_s"]
    ordered = scenes[[c for c in first if c in scenes] + [c for c in scenes.columns if c not in first and c != "output_dir"]]
    ok = scenes[scenes.status == "ok"]
    plots = report.plot_metrics(ok, "scene", headline, os.path.join(folder, "report")) if len(ok) else []
    n_ok = int((scenes.status == "ok").sum())
    heading = f"Scene status: {n_ok} ok, {len(scenes) - n_ok} failed, {int(scenes.read_back.sum())} read back"
    links = report.html_table(scene_links(folder, scenes), _STATUS_COLUMNS, markup=("report", "metrics"), row_class="status")
    status = [(heading, links)]
    return report.write_table_report(folder, f"semrecon batch {os.path.basename(folder)}", [("Aggregate", agg), ("Scenes", ordered)], plots,
                                     first=status)  # fmt: skip


_STATUS_COLUMNS = ("scene", "status", "read_back", "wall_s", "report", "metrics", "error")


def scene_links(folder: str, scenes) -> list[dict]:
    """Per scene: its status and links, relative to the batch folder, to its own ``report.html`` and
    ``metrics.json`` (none for a failed scene, or when ``runner.report=false``)."""
    from flows import report

    rows = []
    for r in json.loads(scenes.to_json(orient="records")):  # missing values as None
        out, ok = str(r["output_dir"]), r["status"] == "ok"  # a failed scene's folder may hold an older run's files
        rows.append({"scene": r["scene"], "status": r["status"], "read_back": bool(r["read_back"]), "wall_s": r.get("wall_s"),
                     "error": r.get("error"), "report": report.link(folder, os.path.join(out, "report.html"), "report.html") if ok else None,
                     "metrics": report.link(folder, os.path.join(out, "metrics.json"), "metrics.json") if ok else None})  # fmt: skip
    return rows


def _nullable(frame):
    """Columns whose values are all ints, bools or strings (or missing: a failed scene's empty
    metrics) as pandas' nullable types, so counts stay integers in the CSV and Parquet files."""
    types = {}
    for col in frame.columns:
        kinds = {type(v) for v in frame[col] if v is not None and v == v}
        if kinds == {bool}:
            types[col] = "boolean"
        elif kinds == {int}:
            types[col] = "Int64"
        elif kinds and kinds <= {str}:
            types[col] = "string"
    return frame.astype(types)


def read_table(folder: str):
    """The batch's scene table (pandas), from its Parquet file."""
    import pandas as pd

    return pd.read_parquet(os.path.join(folder, "scenes.parquet"))


def summary_lines(result: BatchResult) -> list[str]:
    ok = sum(r["status"] == "ok" for r in result.rows)
    lines = [f"scenes: {ok} ok, {len(result.rows) - ok} failed, {sum(r['read_back'] for r in result.rows)} read back"]
    for r in result.rows:
        if r["status"] != "ok":
            lines.append(f"failed: {r['scene']}: {r['error']}")
    shown = {k: round(v, 4) for k, v in result.aggregate["mean"].items() if k in _HEADLINE}
    lines.append("mean: " + json.dumps(shown))
    if result.aggregate["split"]:
        lines.append("split: " + json.dumps({k: round(v, 4) for k, v in result.aggregate["split"].items()}))
    lines.append(f"wall: {result.wall_s:.1f} s (start-up {result.startup_s:.1f} s)")
    lines.append(f"batch: {result.folder}")
    return lines


_HEADLINE = ("ate_rmse_m", "recon_accuracy_m", "recon_completeness_m", "recon_fscore", "mask_miou_consistent", "labelfusion_miou")
