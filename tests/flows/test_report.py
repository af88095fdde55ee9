"""Reports open from disk: a run's report.html links its pictures relatively, and the pictures show
the run (mask thumbnails in the NYU40 palette, a mesh rendering that is not an empty canvas)."""

import os
import re

import cv2
import numpy as np

from flows.catalog import open_run
from flows.reconstruct import reconstruct
from flows.report import render_points
from tasks.labels import NYU40_PALETTE


def _linked_images(page_path):
    page = open(page_path).read()
    return [os.path.join(os.path.dirname(page_path), src) for src in re.findall(r"<img src='([^']+)'", page)]


def test_a_run_writes_a_report_whose_relative_links_resolve_and_whose_pictures_show_the_run(small_cfg, tmp_path):
    out = tmp_path / "run"
    metrics = reconstruct(small_cfg(), str(out)).metrics
    page = out / "report.html"
    text = page.read_text()
    assert "ate_rmse_m" in text and "room0000" in text and str(tmp_path) not in text  # no absolute paths
    images = _linked_images(str(page))
    names = {os.path.basename(p) for p in images}
    assert {"trajectory.png", "mesh.png", "semantic_mesh.png", "masks_0.png"} <= names
    for p in images:
        assert os.path.isfile(p), p
    mesh = cv2.imread(str(out / "report" / "mesh.png"))
    assert (mesh < 250).any(-1).mean() > 0.1  # the mesh covers the picture
    masks = cv2.imread(str(out / "report" / "masks_0.png"))[..., ::-1]
    w = masks.shape[1] // 3
    consistent = masks[:, 2 * w :].reshape(-1, 3)
    palette = {tuple(c) for c in NYU40_PALETTE}
    assert np.mean([tuple(c) in palette for c in consistent[::37]]) > 0.99  # NYU40 colours only
    run = open_run(str(out))
    assert metrics["num_keyframes"] == run.open("segment")["keyframes"].shape[0]


def test_the_point_splat_draws_nearer_points_over_farther_ones():
    # Two squares of points above each other (z up); seen from above, the upper (red) one hides the lower.
    g = np.stack(np.meshgrid(np.linspace(0, 1, 60), np.linspace(0, 1, 60)), -1).reshape(-1, 2)
    lower, upper = np.c_[g, np.zeros(len(g))], np.c_[g * 0.5 + 0.25, np.ones(len(g))]
    colors = np.r_[np.tile([0, 0, 255], (len(g), 1)), np.tile([255, 0, 0], (len(g), 1))]
    img = render_points(np.r_[lower, upper], colors, size=(100, 100), azimuth_deg=0, elevation_deg=0)
    centre = img[45:55, 45:55].reshape(-1, 3)
    assert (centre[:, 0] > centre[:, 2]).all()  # red over blue
    assert (img[2:8, 2:8] < 250).any()  # the lower square's corners still show
