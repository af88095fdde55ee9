"""The interactive figures of a run's ``report.html``: the mesh viewer (colour, semantic labels, the
camera path), the trajectory against ground truth under the ATE's alignment, the per-class IoU bars.

Figures are plotly.js specs (plain dicts of traces and layout) drawn by ``report/plotly.min.js``,
the bundle shipped inside the plotly Python package, copied once into the run's ``report/`` folder:
the page opens from disk offline, with no CDN. Only that file is read from plotly; importing its
Python figure API would cost a second at the end of every run for nothing the dicts do not say.

The viewer shows a decimated copy of the mesh (Open3D's quadric decimation, ``max_faces``), so a
page of a large scene stays light; ``mesh.ply`` and ``semantic_mesh.ply`` stay full.
"""

from __future__ import annotations

import html
import json
import os
import shutil
from importlib import resources
from typing import Any, Mapping, Sequence

import numpy as np

from tasks.segmentation.labels import NYU40_NAMES, NYU40_PALETTE, colorize

PLOTLY_JS = "plotly.min.js"
_CONFIG = {"displaylogo": False, "responsive": True, "modeBarButtonsToRemove": ["toImage"]}


def write_plotly_js(folder: str) -> str:
    """``folder/plotly.min.js`` from the plotly package, unless already there; returns its path.
    A hard link to the package's file where both are on one file system (4.8 MB a run folder
    otherwise, 480 MB for a batch of 100 scenes), else a copy. Either way it is written under a
    temporary name and renamed, so a killed run never leaves a half file, and nothing ever
    writes into it (which would write into the package's file through the link)."""
    source = resources.files("plotly") / "package_data" / PLOTLY_JS
    target = os.path.join(folder, PLOTLY_JS)
    os.makedirs(folder, exist_ok=True)
    if not os.path.isfile(target) or os.path.getsize(target) != source.stat().st_size:
        tmp = f"{target}.partial-{os.getpid()}"
        if os.path.lexists(tmp):  # a killed run's, maybe a link: removed, never opened for writing
            os.remove(tmp)
        try:
            os.link(str(source), tmp)
        except OSError:  # another file system, or links refused: a copy
            with source.open("rb") as src, open(tmp, "wb") as dst:
                shutil.copyfileobj(src, dst)
        os.replace(tmp, target)
    return target


def plot_div(div_id: str, figure: Mapping[str, Any], height_px: int = 480) -> str:
    """A ``<div>`` and the script that draws ``figure`` ({"data": [...], "layout": {...}}) into it."""
    spec = json.dumps({"data": figure["data"], "layout": figure["layout"]}, separators=(",", ":"), allow_nan=False)
    safe = spec.replace("</", "<\\/")  # no "</script>" inside the script
    return (f"<div id='{html.escape(div_id)}' class='plot' style='height:{height_px}px'></div>"
            f"<script>(function(){{var f={safe};Plotly.newPlot('{div_id}',f.data,f.layout,{json.dumps(_CONFIG)});}})();</script>")  # fmt: skip


# -- mesh -------------------------------------------------------------------------------------------
def decimate(vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray, max_faces: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(vertices, faces, colours uint8, index of the nearest full-mesh vertex per kept vertex):
    the mesh cut to at most ``max_faces`` triangles by quadric decimation (vertex clustering first
    for meshes over 20x the target, where the quadric pass alone takes seconds)."""
    v, f = np.asarray(vertices, np.float64), np.asarray(faces, np.int64).reshape(-1, 3)
    if len(f) <= max_faces:
        return v, f, np.asarray(colors, np.uint8), np.arange(len(v))
    import open3d as o3d
    from scipy.spatial import cKDTree

    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(f.astype(np.int32)))
    mesh.vertex_colors = o3d.utility.Vector3dVector(np.asarray(colors, np.float64)[:, :3] / 255.0)
    if len(f) > 20 * max_faces:
        extent = float(np.ptp(v, 0).max())
        mesh = mesh.simplify_vertex_clustering(extent / np.sqrt(8.0 * max_faces))
    mesh = mesh.simplify_quadric_decimation(int(max_faces))
    dv = np.asarray(mesh.vertices)
    nearest = cKDTree(v).query(dv)[1]
    dc = np.clip(np.asarray(mesh.vertex_colors) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    return dv, np.asarray(mesh.triangles, np.int64), dc, nearest


def _hex(colors: np.ndarray) -> list[str]:
    return ["#%02x%02x%02x" % tuple(c) for c in np.asarray(colors, np.uint8)[:, :3].tolist()]


def camera_up(poses: np.ndarray) -> np.ndarray:
    """The world's 'up' as the cameras saw it: minus the mean of the cameras' y axes (image y points
    down), unit length; z when no pose is known."""
    finite = np.isfinite(poses.reshape(len(poses), -1)).all(1)
    up = -poses[finite, :3, 1].sum(0) if finite.any() else np.array([0.0, 0.0, 1.0])
    n = np.linalg.norm(up)
    return up / n if n > 1e-9 else np.array([0.0, 0.0, 1.0])


def mesh_figure(vertices, faces, colors, labels: np.ndarray | None, poses: np.ndarray, max_faces: int = 40000) -> dict:
    """The viewer: the decimated mesh in its colours, the same in NYU40 colours when ``labels`` (per
    full-mesh vertex) are given (buttons switch), and the estimated camera path. Coordinates are the
    mesh's (the first camera's frame for tracked runs), metres, rounded to 0.1 mm."""
    v, f, c, nearest = decimate(vertices, faces, colors, max_faces)
    xyz = {k: np.round(v[:, i], 4).tolist() for i, k in enumerate("xyz")}
    ijk = {k: f[:, i].tolist() for i, k in enumerate("ijk")}
    lighting = {"ambient": 0.65, "diffuse": 0.5, "specular": 0.05, "roughness": 0.9}
    base = dict(type="mesh3d", **xyz, **ijk, flatshading=False, lighting=lighting, hoverinfo="skip")
    data = [dict(base, name="colour", vertexcolor=_hex(c))]
    if labels is not None:
        lab = np.asarray(labels)[nearest]
        names = [NYU40_NAMES[i] if 0 <= i < len(NYU40_NAMES) else str(i) for i in lab.tolist()]
        data.append(dict(base, name="semantic", vertexcolor=_hex(colorize(lab)), visible=False, text=names, hoverinfo="text"))
    p = poses[np.isfinite(poses.reshape(len(poses), -1)).all(1), :3, 3]
    data.append(dict(type="scatter3d", mode="lines", name="camera path", x=np.round(p[:, 0], 4).tolist(),
                     y=np.round(p[:, 1], 4).tolist(), z=np.round(p[:, 2], 4).tolist(), line={"color": "#d62728", "width": 5},
                     hoverinfo="name"))  # fmt: skip
    up = camera_up(poses)
    eye = 1.1 * up + 1.5 * _towards_cameras(v, p, poses, up)  # from above, on the side the cameras saw
    layout = {"margin": {"l": 0, "r": 0, "t": 30, "b": 0}, "showlegend": False, "uirevision": "keep",
              "scene": {"aspectmode": "data", "dragmode": "turntable", "camera": {"up": dict(zip("xyz", up.tolist())),
                        "eye": dict(zip("xyz", eye.tolist()))}, **{a: {"visible": False} for a in ("xaxis", "yaxis", "zaxis")}}}  # fmt: skip
    if labels is not None:
        layout["updatemenus"] = [{"type": "buttons", "direction": "right", "x": 0.0, "y": 1.0, "xanchor": "left", "yanchor": "top",
                                  "buttons": [{"label": "colour", "method": "restyle", "args": ["visible", [True, False, True]]},
                                              {"label": "semantic labels", "method": "restyle", "args": ["visible", [False, True, True]]}]}]  # fmt: skip
    return {"data": data, "layout": layout, "shown_faces": len(f), "shown_vertices": len(v)}


def _towards_cameras(vertices: np.ndarray, positions: np.ndarray, poses: np.ndarray, up: np.ndarray) -> np.ndarray:
    """A horizontal unit vector (orthogonal to ``up``) from the mesh's centre towards the cameras,
    or against their mean viewing direction when they stand at the centre: the viewer then shows
    the surfaces' fronts, the sides the frames saw."""
    finite = np.isfinite(poses.reshape(len(poses), -1)).all(1)
    h = positions.mean(0) - vertices.mean(0) if len(positions) else np.zeros(3)
    h = h - up * (h @ up)
    if np.linalg.norm(h) < 0.1 * float(np.ptp(vertices, 0).max() or 1.0) and finite.any():
        h = -poses[finite, :3, 2].mean(0)
        h = h - up * (h @ up)
    if np.linalg.norm(h) < 1e-9:
        a = np.array([1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        h = a - up * (a @ up)
    return h / np.linalg.norm(h)


def legend_html(labels: np.ndarray) -> str:
    """The NYU40 classes present in ``labels`` (per vertex): swatch, name, id, share of the vertices."""
    ids, counts = np.unique(np.asarray(labels), return_counts=True)
    order = np.argsort(-counts)
    rows = []
    for i in order:
        k, share = int(ids[i]), counts[i] / counts.sum()
        name = NYU40_NAMES[k] if 0 <= k < len(NYU40_NAMES) else f"id {k}"
        r, g, b = (int(x) for x in NYU40_PALETTE[k if 0 <= k < len(NYU40_PALETTE) else 0])
        rows.append(f"<tr><td><span class='swatch' style='background:rgb({r},{g},{b})'></span></td><td class='l'>{html.escape(name)}</td>"
                    f"<td>{k}</td><td>{100 * share:.1f} %</td></tr>")  # fmt: skip
    return f"<table class='legend'><tr><th></th><th>class</th><th>NYU40 id</th><th>vertices</th></tr>{''.join(rows)}</table>"


# -- trajectory -------------------------------------------------------------------------------------
def aligned_trajectory(est_poses: np.ndarray, gt_poses: np.ndarray | None) -> dict[str, Any]:
    """Camera positions for the plot: the estimate mapped into the ground truth's frame by the ATE's
    own alignment (``trajectory_metrics.absolute_trajectory_error(align=True)`` on the frames with
    both poses, as ``ate_rmse_m``), the ground truth, and the error per frame (metres). Without
    ground truth (or under 3 pairs): the estimate as it is, no error."""
    from tasks.metrics import trajectory as trajectory_metrics

    finite = lambda P: np.isfinite(P.reshape(len(P), -1)).all(1)  # noqa: E731
    est_ok = finite(est_poses)
    frames = np.flatnonzero(est_ok)
    out = {"frames": frames, "estimate": est_poses[est_ok, :3, 3], "ground_truth": None, "error": None, "rmse": None}
    if gt_poses is None:
        return out
    both = est_ok & finite(gt_poses)
    if both.sum() < 3:
        return out
    ate = trajectory_metrics.absolute_trajectory_error(est_poses[both], gt_poses[both], align=True)
    T = ate.alignment
    est = est_poses[both, :3, 3] @ T[:3, :3].T + T[:3, 3]
    gt = gt_poses[both, :3, 3]
    out.update(frames=np.flatnonzero(both), estimate=est, ground_truth=gt, error=np.linalg.norm(est - gt, axis=1), rmse=float(ate.rmse))
    return out


def _plane(points: np.ndarray) -> np.ndarray:
    """(3, 2): the two directions of largest spread of ``points`` (a top view for a walk on a floor)."""
    centred = points - points.mean(0)
    if len(points) < 3 or not np.ptp(points, 0).any():
        return np.eye(3)[:, :2]
    return np.linalg.svd(centred, full_matrices=False)[2][:2].T


def trajectory_figures(traj: Mapping[str, Any]) -> list[dict]:
    """A top view (the ground truth green, the aligned estimate coloured by its error in mm; the
    estimate alone coloured by frame without ground truth), and the error against the frame."""
    est, gt, err = traj["estimate"], traj["ground_truth"], traj["error"]
    ref = gt if gt is not None else est
    if len(ref) == 0:
        return []
    axes, origin = _plane(ref), ref.mean(0)
    proj = lambda p: np.round((p - origin) @ axes, 5)  # noqa: E731
    data, frames = [], traj["frames"].tolist()
    if gt is not None:
        g = proj(gt)
        data.append({"type": "scatter", "mode": "lines", "name": "ground truth", "x": g[:, 0].tolist(), "y": g[:, 1].tolist(),
                     "line": {"color": "#2ca02c", "width": 6}, "opacity": 0.6})  # fmt: skip
    e = proj(est)
    colour = (err * 1000.0).round(3).tolist() if err is not None else frames
    title = "error (mm)" if err is not None else "frame"
    data.append({"type": "scatter", "mode": "lines+markers", "name": "estimate" + (" (ATE-aligned)" if gt is not None else ""),
                 "x": e[:, 0].tolist(), "y": e[:, 1].tolist(), "line": {"color": "#1f5fbf", "width": 1.5},
                 "marker": {"size": 5, "color": colour, "colorscale": "Viridis", "showscale": True, "colorbar": {"title": {"text": title}}},
                 "customdata": frames, "hovertemplate": f"frame %{{customdata}}<br>{title} %{{marker.color}}<extra></extra>"})  # fmt: skip
    head = "ground truth, estimate ATE-aligned" if gt is not None else "estimated camera path"
    top = {"data": data, "layout": {"title": {"text": f"top view: {head}", "font": {"size": 13}, "x": 0.01, "xanchor": "left"}, "margin": {"l": 50, "r": 10, "t": 40, "b": 40},
                                    "xaxis": {"title": {"text": "m"}}, "yaxis": {"title": {"text": "m"}, "scaleanchor": "x"},
                                    "legend": {"orientation": "h", "y": -0.15}}}  # fmt: skip
    figures = [top]
    if err is not None:
        figures.append({"data": [{"type": "scatter", "mode": "lines", "x": frames, "y": (err * 1000.0).round(3).tolist(), "name": "error",
                                  "line": {"color": "#1f5fbf"}}],
                        "layout": {"title": {"text": f"position error per frame (ATE RMSE {traj['rmse'] * 1000:.2f} mm)", "font": {"size": 13},
                                             "x": 0.01, "xanchor": "left"},
                                   "margin": {"l": 50, "r": 10, "t": 40, "b": 40}, "xaxis": {"title": {"text": "frame"}},
                                   "yaxis": {"title": {"text": "mm"}, "rangemode": "tozero"}}})  # fmt: skip
    return figures


# -- per class --------------------------------------------------------------------------------------
def per_class_figure(confusions: Mapping[str, np.ndarray]) -> dict | None:
    """Grouped bars of the per-class IoU (percent) of each method (network, label fusion), over the
    ScanNet classes with a defined IoU for some method; None when there is none."""
    from tasks.metrics.semantic import per_class_table

    if not confusions:
        return None
    table = per_class_table(dict(confusions), metric="iou", percent=True, decimals=2)
    table = table.loc[:, table.notna().any(axis=0)]
    if table.shape[1] == 0:
        return None
    colours = {"network": "#1f77b4", "label fusion": "#ff7f0e"}
    data = [{"type": "bar", "name": m, "x": list(table.columns), "y": [None if np.isnan(x) else float(x) for x in row],
             "marker": {"color": colours.get(m)}} for m, row in zip(table.index, table.to_numpy())]  # fmt: skip
    layout = {"barmode": "group", "margin": {"l": 50, "r": 10, "t": 30, "b": 60}, "yaxis": {"title": {"text": "IoU (%)"}, "range": [0, 100]},
              "legend": {"orientation": "h", "y": 1.12}}  # fmt: skip
    return {"data": data, "layout": layout}


def confusions_of(store, refs: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """The stored ground-truth confusion matrices by method: the network's (net_score), label fusion's (labels)."""
    out = {}
    for method, step in (("network", "net_score"), ("label fusion", "labels")):
        g = store.open(refs[step]) if step in refs else None
        if g is not None and "gt_confusion" in g:
            out[method] = g["gt_confusion"][:]
    return out

