"""Reports open from disk: a run's report.html links its pictures relatively, and the pictures show
the run (mask thumbnails in the NYU40 palette, a mesh rendering that is not an empty canvas)."""

import json
import os
import re

import cv2
import numpy as np

from flows.catalog import open_run
from flows.reconstruct import reconstruct
from flows.report import render_points
from tasks.segmentation.labels import NYU40_PALETTE


def _linked_images(page_path):
    page = open(page_path).read()
    return [os.path.join(os.path.dirname(page_path), src) for src in re.findall(r"<img src='([^']+)'", page)]


def _plot_specs(page_text):
    """{div id: plotly spec} of the page's figures."""
    specs = re.findall(r"Plotly.newPlot\('([^']+)',f.data", page_text)
    bodies = re.findall(r"var f=(\{.*?\});Plotly.newPlot", page_text)
    return {k: json.loads(b.replace("<\\/", "</")) for k, b in zip(specs, bodies)}


def test_a_run_writes_a_self_contained_report_with_viewer_legend_aligned_trajectory_and_grouped_metrics(small_cfg, tmp_path):
    out = tmp_path / "run"
    metrics = reconstruct(small_cfg(), str(out)).metrics
    page = out / "report.html"
    text = page.read_text()
    assert "room0000" in text and str(tmp_path) not in text  # no absolute paths
    assert "<script src='report/plotly.min.js'>" in text and "http" not in text.split("<body>")[1]  # offline: no CDN
    assert (out / "report" / "plotly.min.js").stat().st_size > 1_000_000
    images = _linked_images(str(page))
    assert {"masks_0.png"} <= {os.path.basename(p) for p in images}
    for p in images:
        assert os.path.isfile(p), p
    specs = _plot_specs(text)
    assert {"mesh_viewer", "trajectory_0", "trajectory_1", "per_class"} <= set(specs)
    viewer = specs["mesh_viewer"]["data"]
    assert [t["name"] for t in viewer] == ["colour", "semantic", "camera path"]
    assert len(viewer[0]["vertexcolor"]) == len(viewer[0]["x"]) and max(viewer[0]["i"]) < len(viewer[0]["x"])
    # the legend names the classes the semantic mesh shows
    shown = {n for n in viewer[1]["text"]}
    legend = re.findall(r"<td class='l'>([^<]+)</td><td>\d+</td><td>[\d.]+ %</td>", text)
    assert shown <= set(legend) and "wall" in legend
    # the trajectory plot: the estimate under the ATE's alignment lies on the ground truth
    gt, est = specs["trajectory_0"]["data"]
    gap = np.hypot(np.subtract(gt["x"], est["x"]), np.subtract(gt["y"], est["y"]))
    assert gap.max() < 3 * metrics["ate_max_m"] + 1e-4, (gap.max(), metrics["ate_max_m"])
    errors_mm = np.asarray(specs["trajectory_1"]["data"][0]["y"])
    assert abs(np.sqrt(np.mean(errors_mm**2)) / 1000 - metrics["ate_rmse_m"]) < 1e-5  # the ATE's own errors
    # metrics grouped, with units and a meaning
    for group in ("geometry", "trajectory", "masks", "semantics", "timing"):
        assert f"<h3>{group}</h3>" in text, group
    assert "mm</td><td class='l m'>camera position error, RMS" in text
    assert "Mesh, semantic labels and camera path" in text
    masks = cv2.imread(str(out / "report" / "masks_0.png"))[..., ::-1]
    w = masks.shape[1] // 3
    consistent = masks[:, 2 * w :].reshape(-1, 3)
    palette = {tuple(c) for c in NYU40_PALETTE}
    assert np.mean([tuple(c) in palette for c in consistent[::37]]) > 0.99  # NYU40 colours only
    run = open_run(str(out))
    assert metrics["num_keyframes"] == run.open("segment")["keyframes"].shape[0]


def test_a_run_without_semantic_steps_has_no_semantic_section_and_the_viewer_decimates(small_cfg, tmp_path):
    from flows.report import write_run_report

    out = tmp_path / "run"
    reconstruct(small_cfg("segmenter=none"), str(out))
    run = open_run(str(out))
    write_run_report(run.store, run.refs, run.metrics, str(out), max_faces=2000)
    text = (out / "report.html").read_text()
    assert "semantic" not in text.split("<h2>Metrics</h2>")[0].lower()  # no semantic heading, legend, button or bars
    assert "Mesh and camera path" in text and "Keyframes" not in text and "per_class" not in _plot_specs(text)
    viewer = _plot_specs(text)["mesh_viewer"]["data"]
    assert [t["name"] for t in viewer] == ["colour", "camera path"]
    assert len(viewer[0]["i"]) <= 2000 < run.metrics["mesh_vertices"]
    # The steps table walks the step graph: each semantic step is a row "not run" with the plan's reason.
    steps = text.split("<h2>Steps</h2>")[1].split("</table>")[0]
    for step in ("segment", "masks", "mask_score", "labels", "mask_agreement"):
        assert re.search(rf"<td>{step}</td><td>not run</td>(<td></td>)*<td>segmenter=none</td>", steps), step


def test_the_point_splat_draws_nearer_points_over_farther_ones():
    # Two squares of points above each other (z up); seen from above, the upper (red) one hides the lower.
    g = np.stack(np.meshgrid(np.linspace(0, 1, 60), np.linspace(0, 1, 60)), -1).reshape(-1, 2)
    lower, upper = np.c_[g, np.zeros(len(g))], np.c_[g * 0.5 + 0.25, np.ones(len(g))]
    colors = np.r_[np.tile([0, 0, 255], (len(g), 1)), np.tile([255, 0, 0], (len(g), 1))]
    img = render_points(np.r_[lower, upper], colors, size=(100, 100), azimuth_deg=0, elevation_deg=0)
    centre = img[45:55, 45:55].reshape(-1, 3)
    assert (centre[:, 0] > centre[:, 2]).all()  # red over blue
    assert (img[2:8, 2:8] < 250).any()  # the lower square's corners still show


def test_plotly_js_is_linked_not_copied_where_it_can_be(tmp_path):
    from importlib import resources

    from flows.report_viewer import write_plotly_js

    source = resources.files("plotly") / "package_data" / "plotly.min.js"
    (tmp_path / "run1").mkdir()
    (tmp_path / "run1" / f"plotly.min.js.partial-{os.getpid()}").write_bytes(b"a killed run's")
    a, b = write_plotly_js(str(tmp_path / "run1")), write_plotly_js(str(tmp_path / "run2"))
    assert open(a, "rb").read() == open(b, "rb").read() == source.read_bytes()
    if os.stat(a).st_dev == os.stat(str(source)).st_dev:  # one file system: no copy at all
        assert os.path.samefile(a, str(source)) and os.path.samefile(b, str(source))
    assert not [f for f in os.listdir(tmp_path / "run1") if "partial" in f]
