"""A run's report.html in a real browser (headless Chromium): the page logs no JavaScript error, the
mesh viewer draws the mesh (its screenshot region is not blank), turns when dragged and switches to
the semantic labels; the trajectory plot draws the ATE-aligned estimate on the ground truth; the
legend names the classes. Screenshots are kept under the test's tmp dir, or under
``$SEMRECON_SCREENSHOTS`` when set (CI's artifacts), their paths printed (pytest -s)."""

import os
import time

import numpy as np
import pytest

from flows.reconstruct import reconstruct
from tests.flows.browser import Page, find_chromium
from tests.flows.test_unlabelled_semantics import SHARED_LIVINGROOM

pytestmark = pytest.mark.skipif(find_chromium() is None, reason="no Chromium on PATH (Debian: apt-get install chromium; .ci/run installs it)")

VIEWER_BOX = ("(()=>{const b=document.getElementById('mesh_viewer').getBoundingClientRect();"
              "return {x:b.x+window.scrollX,y:b.y+window.scrollY,width:b.width,height:b.height}})()")  # fmt: skip


def _pixels(png: bytes) -> np.ndarray:
    import cv2

    return cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]


def _drawn_share(img: np.ndarray) -> float:
    """Share of the pixels that are not the white background."""
    return float((img < 235).any(-1).mean())


def _changed_share(a: np.ndarray, b: np.ndarray) -> float:
    """Share of the pixels that changed visibly between two screenshots of one region."""
    return float((np.abs(a.astype(int) - b.astype(int)).max(-1) > 40).mean())


def _wait_drawn(page: Page, box: dict, timeout_s: float = 60.0) -> np.ndarray:
    deadline = time.monotonic() + timeout_s
    while True:
        img = _pixels(page.screenshot(clip=box))
        if _drawn_share(img) > 0.02 or time.monotonic() > deadline:
            return img
        time.sleep(0.5)


# The top view's traces as plotly drew them: {trace name: (x, y)}.
TRAJECTORY = ("(()=>{const g=document.getElementById('trajectory_0');"
              "return g?Object.fromEntries(g.data.map(t=>[t.name,[t.x,t.y]])):null})()")  # fmt: skip
LEGEND_CLASSES = "Array.from(document.querySelectorAll('table.legend td.l')).map(td=>td.textContent)"


def _screenshots(tmp_path, name):
    root = os.environ.get("SEMRECON_SCREENSHOTS")
    shots = (tmp_path / "screenshots") if not root else __import__("pathlib").Path(root) / name
    shots.mkdir(parents=True, exist_ok=True)
    return shots


def _open_report(out, shots, name):
    with Page(f"file://{out}/report.html", width=1400, height=1000) as page:
        assert page.evaluate("typeof Plotly") == "object"  # the bundled plotly.min.js loaded from disk
        box = page.evaluate(VIEWER_BOX)  # page coordinates; the page stays scrolled to its top, where the viewer is
        assert box["y"] + box["height"] < 1000, box
        before = _wait_drawn(page, box)
        (shots / f"{name}_page.png").write_bytes(page.screenshot(full_page=True))
        (shots / f"{name}_viewer.png").write_bytes(page.screenshot(clip=box))
        assert _drawn_share(before) > 0.02, "the viewer region is blank"
        page.drag(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2, 220, 40)
        time.sleep(1.0)
        turned = _pixels(page.screenshot(clip=box))
        (shots / f"{name}_viewer_turned.png").write_bytes(page.screenshot(clip=box))
        assert _changed_share(turned, before) > 0.02, "the viewer did not turn"
        semantic = None
        if page.evaluate("document.querySelectorAll('#mesh_viewer .updatemenu-button').length") == 2:
            page.evaluate("document.querySelectorAll('#mesh_viewer .updatemenu-button')[1]"
                          ".dispatchEvent(new MouseEvent('click',{bubbles:true}))")  # fmt: skip
            time.sleep(1.0)
            semantic = _pixels(page.screenshot(clip=box))
            (shots / f"{name}_viewer_semantic.png").write_bytes(page.screenshot(clip=box))
        return page.errors, semantic, turned, page.evaluate(TRAJECTORY), page.evaluate(LEGEND_CLASSES)


def test_the_report_of_a_run_draws_a_viewer_that_turns_and_logs_no_javascript_error(small_cfg, tmp_path):
    shots = _screenshots(tmp_path, "default")
    out = tmp_path / "run"
    run = reconstruct(small_cfg(), str(out))
    errors, semantic, turned, trajectory, legend = _open_report(out, shots, "default")
    assert errors == []
    assert semantic is not None and _changed_share(semantic, turned) > 0.02  # the labels button recolours the mesh
    # the estimate drawn on the ground truth: as far from it as the ATE says, not a separate curve
    (gx, gy), (ex, ey) = trajectory["ground truth"], trajectory["estimate (ATE-aligned)"]
    gap = np.hypot(np.subtract(gx, ex), np.subtract(gy, ey))
    assert len(gx) == len(ex) == 16 and gap.max() < 10 * run.metrics["ate_rmse_m"] + 1e-4
    assert "wall" in legend and len(legend) >= 3
    print("screenshots:", *sorted(str(p) for p in shots.iterdir()), sep="\n  ")


def test_the_report_of_a_run_without_semantics_opens_without_error(small_cfg, tmp_path):
    shots = _screenshots(tmp_path, "no_semantics")
    out = tmp_path / "run"
    reconstruct(small_cfg("segmenter=none"), str(out))
    errors, semantic, _, trajectory, legend = _open_report(out, shots, "no_semantics")
    assert errors == [] and semantic is None and legend == []  # no semantic button, no legend
    assert set(trajectory) == {"ground truth", "estimate (ATE-aligned)"}
    print("screenshots:", *sorted(str(p) for p in shots.iterdir()), sep="\n  ")


@pytest.mark.slow
@pytest.mark.skipif(not os.path.isdir(SHARED_LIVINGROOM), reason="../shared/data (livingroom1) is not present")
def test_the_report_of_real_livingroom1_frames_without_semantics(small_cfg, tmp_path):
    shots = _screenshots(tmp_path, "livingroom1")
    out = tmp_path / "run"
    reconstruct(small_cfg("dataset=redwood", f"dataset.root={SHARED_LIVINGROOM}", "dataset.stride=2",
                          "dataset.max_frames=60", "segmenter=none", "tsdf.voxel_size=0.02"), str(out))
    errors, semantic, _, trajectory, legend = _open_report(out, shots, "livingroom1")
    assert errors == [] and semantic is None and legend == []
    assert trajectory  # the camera path, drawn with or without a reference trajectory
    print("screenshots:", *sorted(str(p) for p in shots.iterdir()), sep="\n  ")
