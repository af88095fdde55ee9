"""Static HTML reports that open from disk: one per run (``report.html`` beside ``metrics.json``) and
one per batch or sweep (its table and plots). Images are PNG files in a ``report/`` folder beside the
page, linked relatively, so a folder can be copied or zipped as it is.

The per-run pictures are drawn with numpy + OpenCV (no matplotlib import at the end of every run):
mask thumbnails in the NYU40 palette and an orthographic point splat of the mesh, because Open3D's
offscreen renderer needs a display or EGL that a headless machine does not have. Plots of tables
(batch, sweep) use matplotlib with the Agg backend.
"""

from __future__ import annotations

import html
import json
import os
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from tasks.labels import colorize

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


def trajectory_image(estimated: np.ndarray, ground_truth: np.ndarray | None, size: int = 270) -> np.ndarray:
    """Top view of camera positions (the two axes of largest spread): estimate blue, ground truth green."""
    import cv2

    img = np.full((size, size, 3), 255, np.uint8)
    tracks = [t for t in (ground_truth, estimated) if t is not None]
    pts = np.concatenate([t[np.isfinite(t).all(1)] for t in tracks]) if tracks else np.zeros((0, 3))
    if len(pts) < 2:
        return img
    axes = np.argsort(-np.ptp(pts, 0))[:2]
    lo, span = pts[:, axes].min(0), max(np.ptp(pts[:, axes], 0).max(), 1e-6)
    for track, color in ((ground_truth, (60, 170, 60)), (estimated, (40, 90, 220))):
        if track is None:
            continue
        t = track[np.isfinite(track).all(1)][:, axes]
        xy = (20 + (t - lo) / span * (size - 40)).astype(np.int32)
        cv2.polylines(img, [xy.reshape(-1, 1, 2)], False, color, 2)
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


_STYLE = ("body{font-family:sans-serif;margin:1.5em;max-width:1200px} table{border-collapse:collapse;font-size:13px;"
          "margin-bottom:1em} td,th{border:1px solid #ccc;padding:2px 6px;text-align:right} th{background:#eee}"
          " img{margin:4px;border:1px solid #ddd} .wide{overflow-x:auto} .status-failed td{background:#fde2e2}"
          " .status-ok td:first-child{background:#e3f5e1}")  # fmt: skip


def write_page(path: str, title: str, sections: Iterable[tuple[str, str]]) -> str:
    """An HTML page of (heading, html) sections; links inside it are relative to its folder."""
    body = "".join(f"<h2>{html.escape(h)}</h2><div class='wide'>{content}</div>" for h, content in sections)
    page = f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title><style>{_STYLE}</style></head>"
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
    from flows.semantic_steps import read_segmentation

    keys = segment["keyframes"][:]
    picks = np.unique(np.linspace(0, len(keys) - 1, min(count, len(keys))).round().astype(int)) if len(keys) else []
    return [np.hstack([frames["color"][keys[k]], colorize(read_segmentation(segment, k).label_map()), colorize(masks["labels"][k])])
            for k in picks]  # fmt: skip


def write_run_report(store, refs: Mapping[str, Any], metrics: Mapping[str, Any], output_dir: str) -> str:
    """``report.html`` + ``report/*.png`` in the run folder: metrics, per-step times, the trajectory, the
    mesh (colour and, when labelled, semantic) and a few raw vs consistent masks."""
    img_dir = os.path.join(output_dir, "report")
    fr, po, ts = (store.open(refs[k]) for k in ("frames", "poses", "tsdf"))
    est = po["poses"][:][:, :3, 3]
    gt = fr["gt_poses"][:][:, :3, 3] if fr.attrs.get("has_gt_poses") else None
    pictures = [write_png(os.path.join(img_dir, "trajectory.png"), trajectory_image(est, gt))]
    vertices = ts["vertices"][:]
    pictures.append(write_png(os.path.join(img_dir, "mesh.png"), render_points(vertices, ts["colors"][:])))
    masks = []
    semantic = next((k for k in ("decode", "labels") if k in refs), None)  # the network's labels when it ran
    if semantic:
        labels = store.open(refs[semantic])["vertex_labels"][:]
        pictures.append(write_png(os.path.join(img_dir, "semantic_mesh.png"), render_points(vertices, colorize(labels))))
    if "masks" in refs:
        thumbs = mask_thumbnails(fr, store.open(refs["segment"]), store.open(refs["masks"]))
        masks = [write_png(os.path.join(img_dir, f"masks_{k}.png"), t) for k, t in enumerate(thumbs)]
    steps = [{"step": k, "cached": s["cached"], "seconds": metrics.get("timings_s", {}).get(k), "compute_seconds": s.get("compute_seconds"),
              "key": s["key"]} for k, s in metrics.get("steps", {}).items()]  # fmt: skip
    shown = scalar_metrics(metrics)
    sections = [
        ("Metrics", html_table([{"metric": k, "value": v} for k, v in shown.items()])),
        ("Steps", html_table(steps)),
        ("Trajectory (top view: estimate blue, ground truth green), mesh, semantic mesh", _images(output_dir, pictures)),
    ]
    if masks:
        sections.append(("Keyframes: colour | raw masks | consistent masks (NYU40 palette)", _images(output_dir, masks)))
    if metrics.get("skipped_steps"):
        sections.append(("Not run", html_table([{"step": k, "why": v} for k, v in metrics["skipped_steps"].items()])))
    files = [f for f in ("mesh.ply", "semantic_mesh.ply", "trajectory.txt", "labels.txt", "instances.json", "metrics.json")
             if os.path.exists(os.path.join(output_dir, f))]  # fmt: skip
    sections.append(("Files", " ".join(f"<a href='{f}'>{f}</a>" for f in files)))
    return write_page(os.path.join(output_dir, "report.html"), f"semrecon run: {metrics.get('dataset')}/{metrics.get('scene')}", sections)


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
