"""Static HTML reports that open from disk: one per run (``report.html`` beside ``metrics.json``) and
one per batch or sweep (its table and plots). Pictures and scripts live in a ``report/`` folder
beside the page, linked relatively, so a folder can be copied or zipped as it is and opens offline.

A run's page: an interactive mesh viewer, the trajectory and per-class plots (plotly.js figures,
``flows.report_viewer``), the NYU40 legend, mask thumbnails (PNG, numpy + OpenCV) and the metrics
grouped with units and meanings (``flows.report_metrics``). ``render_points`` (an orthographic
point splat) stays for notebooks: Open3D's offscreen renderer needs a display or EGL that a
headless machine does not have. Plots of tables (batch, sweep) use matplotlib with the Agg backend.
"""

from __future__ import annotations

import html
import json
import os
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from flows.artifacts import read_segmentation
from tasks.segmentation.labels import colorize

HEADLINE = ("ate_rmse_m", "recon_accuracy_m", "recon_completeness_m", "recon_fscore", "mask_miou_raw", "mask_miou_consistent",
            "mask_consistency", "mask_agreement_raw", "mask_agreement_filtered", "mask_agreement_consistent",
            "labelfusion_miou", "labelfusion_macc", "miou", "macc")  # fmt: skip


# -- pictures ---------------------------------------------------------------------------------------
def render_points(vertices: np.ndarray, colors: np.ndarray, size: tuple[int, int] = (360, 270),
                  azimuth_deg: float = 35.0, elevation_deg: float = 55.0, up_axis: int = 2) -> np.ndarray:  # fmt: skip
    """(H, W, 3) uint8 orthographic view of coloured points (mesh vertices), nearest point per pixel,
    darkened with depth so shape reads without lighting. ``up_axis``: the world's vertical axis."""
    w, h = size
    img = np.full((h, w, 3), 255, np.uint8)
    v = np.asarray(vertices, np.float64)
    if len(v) == 0:
        return img
    v = np.roll(v - v.mean(0), 2 - up_axis, axis=1)  # the up axis to z
    a, e = np.radians(azimuth_deg), np.radians(elevation_deg)
    rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    rx = np.array([[1, 0, 0], [0, np.cos(e), -np.sin(e)], [0, np.sin(e), np.cos(e)]])
    p = v @ rz.T @ rx.T  # x right, y up on screen, z towards the viewer
    scale = 0.92 * min(w / np.ptp(p[:, 0]), h / np.ptp(p[:, 1])) if len(p) > 1 and np.ptp(p[:, :2], 0).min() > 0 else 1.0
    u = np.clip((p[:, 0] * scale + w / 2).astype(int), 0, w - 1)
    r = np.clip((h / 2 - p[:, 1] * scale).astype(int), 0, h - 1)
    depth = (p[:, 2] - p[:, 2].min()) / max(np.ptp(p[:, 2]), 1e-9)
    shaded = (np.asarray(colors, np.float64)[:, :3] * (0.55 + 0.45 * depth[:, None])).astype(np.uint8)
    order = np.argsort(p[:, 2])  # far first: nearer points overwrite them
    for du in (-1, 0, 1):  # 3x3 splats close the gaps between vertices
        for dr in (-1, 0, 1):
            img[np.clip(r[order] + dr, 0, h - 1), np.clip(u[order] + du, 0, w - 1)] = shaded[order]
    return img


def write_png(path: str, rgb: np.ndarray) -> str:
    import cv2

    os.makedirs(os.path.dirname(path), exist_ok=True)
    tmp = f"{path[:-4]}.partial-{os.getpid()}.png"
    if not cv2.imwrite(tmp, np.ascontiguousarray(rgb[..., ::-1])):
        raise OSError(f"could not write {tmp}")
    os.replace(tmp, path)
    return path


# -- pages ----------------------------------------------------------------------------------------
def _cell(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return html.escape("" if v is None else str(v))


def html_table(rows: Sequence[Mapping[str, Any]], columns: Sequence[str] | None = None, markup: Sequence[str] = (),
               row_class: str | None = None) -> str:  # fmt: skip
    """A table; the cells of the ``markup`` columns are inserted as HTML (the caller escaped them),
    and each row gets the CSS class ``<row_class>-<value of that column>`` (e.g. ``status-failed``)."""
    columns = list(columns or dict.fromkeys(k for r in rows for k in r))
    head = "".join(f"<th>{html.escape(c)}</th>" for c in columns)

    def cell(r, c):
        return ("" if r.get(c) is None else str(r[c])) if c in markup else _cell(r.get(c))

    def tr(r):
        cls = f" class='{html.escape(row_class)}-{html.escape(str(r.get(row_class)))}'" if row_class else ""
        return f"<tr{cls}>" + "".join(f"<td>{cell(r, c)}</td>" for c in columns) + "</tr>"

    return f"<table><tr>{head}</tr>{''.join(tr(r) for r in rows)}</table>"


def link(folder: str, target: str, text: str | None = None) -> str | None:
    """``<a href>`` to the file ``target``, relative to ``folder`` (the page's); None when it does not exist."""
    if not os.path.isfile(target):
        return None
    rel = os.path.relpath(target, folder).replace(os.sep, "/")
    return f"<a href='{html.escape(rel)}'>{html.escape(text or rel)}</a>"


_STYLE = ("body{font-family:sans-serif;margin:1.5em;max-width:1400px} table{border-collapse:collapse;font-size:13px;"
          "margin-bottom:1em} td,th{border:1px solid #ccc;padding:2px 6px;text-align:right} th{background:#eee}"
          " td.l{text-align:left} td.m{color:#555;max-width:34em} img{margin:4px;border:1px solid #ddd;max-width:100%;height:auto}"
          " .wide{overflow-x:auto} .status-failed td{background:#fde2e2} .status-ok td:first-child{background:#e3f5e1}"
          " .row{display:flex;flex-wrap:wrap;gap:12px;align-items:flex-start} .plot{flex:1 1 520px;min-width:320px;border:1px solid #ddd}"
          " .viewer{flex:3 1 640px;min-width:320px} .swatch{display:inline-block;width:14px;height:14px;border:1px solid #888}"
          " .group{display:inline-block;vertical-align:top;margin-right:1.5em} .group h3{margin:.3em 0} .note{color:#555;font-size:13px}")  # fmt: skip


def write_page(path: str, title: str, sections: Iterable[tuple[str, str]], scripts: Sequence[str] = ()) -> str:
    """An HTML page of (heading, html) sections; links inside it are relative to its folder;
    ``scripts``: relative paths of JavaScript files the page loads first (report/plotly.min.js)."""
    body = "".join(f"<h2>{html.escape(h)}</h2><div class='wide'>{content}</div>" for h, content in sections)
    head = "".join(f"<script src='{html.escape(js)}'></script>" for js in scripts)
    page = f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title><style>{_STYLE}</style>{head}</head>"
    page += f"<body><h1>{html.escape(title)}</h1>{body}</body></html>\n"
    tmp = f"{path}.partial-{os.getpid()}"
    with open(tmp, "w") as f:
        f.write(page)
    os.replace(tmp, path)
    return path


def _images(folder: str, paths: Iterable[str], width: int | None = None) -> str:
    w = f" width='{width}'" if width else ""
    return "".join(f"<img src='{html.escape(os.path.relpath(p, folder))}'{w} alt='{html.escape(os.path.basename(p))}'>" for p in paths)


# -- one run --------------------------------------------------------------------------------------
def scalar_metrics(metrics: Mapping[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in metrics.items() if v is None or isinstance(v, (int, float, str, bool)) and k != "semantic_steps"}


def mask_thumbnails(frames, segment, masks, count: int = 3) -> list[np.ndarray]:
    """Per shown keyframe, colour | raw masks (R_rgb) | consistent masks, side by side (NYU40 palette)."""
    keys = segment["keyframes"][:]
    picks = np.unique(np.linspace(0, len(keys) - 1, min(count, len(keys))).round().astype(int)) if len(keys) else []
    return [np.hstack([frames["color"][keys[k]], colorize(read_segmentation(segment, k).label_map()), colorize(masks["labels"][k])])
            for k in picks]  # fmt: skip


def write_run_report(store, refs: Mapping[str, Any], metrics: Mapping[str, Any], output_dir: str, max_faces: int = 40000) -> str:
    """``report.html`` + ``report/`` in the run folder: the mesh viewer (colour, semantic labels when a
    semantic step ran, the camera path) with the NYU40 legend, the trajectory under the ATE's
    alignment, per-class IoU, a few raw vs consistent masks, the grouped metrics and the steps (every
    step of ``flows.pipeline``'s graph: cached, computed, or not run and why). A section appears
    only when the steps it shows ran. ``max_faces``: the viewer's decimated mesh."""
    from flows import report_metrics as rm
    from flows import report_viewer as rv

    img_dir = os.path.join(output_dir, "report")
    rel = lambda p: os.path.relpath(p, output_dir).replace(os.sep, "/")  # noqa: E731
    js = rel(rv.write_plotly_js(img_dir))
    fr, po, ts = (store.open(refs[k]) for k in ("frames", "poses", "tsdf"))
    poses = po["poses"][:]
    gt = fr["gt_poses"][:] if fr.attrs.get("has_gt_poses") else None
    semantic = next((k for k in ("decode", "labels") if k in refs), None)  # the network's labels when it ran
    labels = store.open(refs[semantic])["vertex_labels"][:] if semantic else None
    vertices = ts["vertices"][:]
    sections = [("Summary", _summary(metrics, semantic))]
    if len(vertices):
        fig = rv.mesh_figure(vertices, ts["faces"][:], ts["colors"][:], labels, poses, max_faces)
        note = (f"<p class='note'>Drag to turn, scroll to zoom. The viewer shows {fig['shown_faces']:,} of {int(ts['faces'].shape[0]):,}"
                " triangles (quadric decimation); mesh.ply is full. Red: the estimated camera path.</p>")  # fmt: skip
        viewer = f"<div class='viewer'>{rv.plot_div('mesh_viewer', fig, 560)}{note}</div>"
        if labels is not None:
            who = "the network's" if semantic == "decode" else "label fusion's"
            legend = f"<div><p class='note'>NYU40 classes of {who} labels (also the masks' colours)</p>{rv.legend_html(labels)}</div>"
            sections.append(("Mesh, semantic labels and camera path", f"<div class='row'>{viewer}{legend}</div>"))
        else:
            sections.append(("Mesh and camera path", viewer))
    traj = rv.aligned_trajectory(poses, gt)
    figs = rv.trajectory_figures(traj)
    if figs:
        heading = "Trajectory against ground truth (ATE alignment)" if traj["error"] is not None else "Trajectory (no ground truth)"
        sections.append((heading, "<div class='row'>" + "".join(rv.plot_div(f"trajectory_{i}", f, 420) for i, f in enumerate(figs)) + "</div>"))
    bars = rv.per_class_figure(rv.confusions_of(store, refs))
    if bars:
        sections.append(("Per-class IoU on the observed ground-truth vertices", rv.plot_div("per_class", bars, 380)))
    if "masks" in refs:
        thumbs = mask_thumbnails(fr, store.open(refs["segment"]), store.open(refs["masks"]))
        masks = [write_png(os.path.join(img_dir, f"masks_{k}.png"), t) for k, t in enumerate(thumbs)]
        sections.append(("Keyframes: colour | raw masks | consistent masks (NYU40 palette)", _images(output_dir, masks)))
    sections.append(("Metrics", rm.metrics_html(metrics)))
    sections.append(("Steps", html_table(step_rows(metrics))))
    files = [f for f in ("mesh.ply", "semantic_mesh.ply", "semantic_mesh_labelfusion.ply", "trajectory.txt", "labels.txt", "per_class.csv",
                         "instances.json", "metrics.json", "cli.log") if os.path.exists(os.path.join(output_dir, f))]  # fmt: skip
    sections.append(("Files", " ".join(f"<a href='{f}'>{f}</a>" for f in files)))
    title = f"semrecon run: {metrics.get('dataset')}/{metrics.get('scene')}"
    return write_page(os.path.join(output_dir, "report.html"), title, sections, scripts=[js])


def step_rows(metrics: Mapping[str, Any]) -> list[dict[str, Any]]:
    """A row per step of the step graph (``flows.pipeline``), in its order: cached or computed with
    its times and key, or "not run" with the reason the run's plan gave (its own or its group's).
    Steps outside this config's graph (the other ``decode``, the network without a checkpoint's
    reason) appear once, under the name the plan reported."""
    from flows.pipeline import GROUPS

    ran, skipped, timings = metrics.get("steps", {}), metrics.get("skipped_steps", {}), metrics.get("timings_s", {})
    rows, seen = [], set()
    for group in GROUPS:
        for step in group.steps:
            if step.name in seen:
                continue
            seen.add(step.name)
            if step.name in ran:
                s = ran[step.name]
                rows.append({"step": step.name, "status": "cached" if s["cached"] else "computed", "seconds": timings.get(step.name),
                             "compute_seconds": s.get("compute_seconds"), "key": s["key"], "why not": None})  # fmt: skip
            elif (why := skipped.get(step.name, skipped.get(group.name))) is not None:
                rows.append({"step": step.name, "status": "not run", "why not": why})
    return rows


def _summary(metrics: Mapping[str, Any], semantic: str | None) -> str:
    """One line of what ran and the headline numbers."""
    from flows.report_metrics import describe, format_value

    keys = ("ate_rmse_m", "recon_accuracy_m", "recon_completeness_m", "recon_fscore", "mask_agreement_consistent", "miou", "labelfusion_miou")
    shown = [f"<b>{k}</b> {format_value(metrics[k], describe(k)[1])}" for k in keys if isinstance(metrics.get(k), (int, float))]
    ran = f"{metrics.get('num_frames')} frames, {len(metrics.get('steps', {}))} steps"
    ran += ", semantic labels by " + ("the network" if semantic == "decode" else "label fusion") if semantic else ", geometry only (see Not run)"
    return f"<p>{html.escape(ran)}. " + " · ".join(shown) + "</p>"


# -- tables (batch, sweep) ------------------------------------------------------------------------
def numeric_headline(frame) -> list[str]:
    import pandas as pd

    return [m for m in HEADLINE if m in frame.columns and pd.to_numeric(frame[m], errors="coerce").notna().any()]


def plot_metrics(frame, x: str, metrics: Sequence[str], folder: str, group_by: Sequence[str] = ()) -> list[str]:
    """One PNG per metric: the metric against column ``x``, a line per combination of ``group_by``
    (numeric x sorted, other x as categories). Returns the paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import pandas as pd

    os.makedirs(folder, exist_ok=True)
    paths = []
    groups = list(frame.groupby(list(group_by), dropna=False)) if group_by else [((), frame)]
    for metric in metrics:
        fig, ax = plt.subplots(figsize=(4.2, 3.0), dpi=100)
        for key, part in groups:
            xs = pd.to_numeric(part[x], errors="coerce")
            ys = pd.to_numeric(part[metric], errors="coerce")
            label = ", ".join(f"{g}={v}" for g, v in zip(group_by, key if isinstance(key, tuple) else (key,))) or None
            if xs.notna().all():
                order = np.argsort(xs.to_numpy())
                ax.plot(xs.to_numpy()[order], ys.to_numpy()[order], "o-", label=label)
            else:
                ax.plot(part[x].astype(str).to_numpy(), ys.to_numpy(), "o-", label=label)
        ax.set_xlabel(x), ax.set_ylabel(metric), ax.grid(alpha=0.3)
        if group_by:
            ax.legend(fontsize=7)
        fig.tight_layout()
        path = os.path.join(folder, f"{metric}__vs__{x.replace('/', '_')}.png")
        fig.savefig(path)
        plt.close(fig)
        paths.append(path)
    return paths


def write_table_report(folder: str, title: str, tables: Sequence[tuple[str, Any]], plots: Sequence[str],
                       first: Sequence[tuple[str, str]] = ()) -> str:  # fmt: skip
    """``report.html`` in ``folder``: the ``first`` (heading, html) sections, the given (heading,
    DataFrame) tables and the plot images."""
    sections = [*first, *((h, html_table(json.loads(t.to_json(orient="records")), list(t.columns))) for h, t in tables)]
    if plots:
        sections.append(("Plots", _images(folder, plots)))
    return write_page(os.path.join(folder, "report.html"), title, sections)
