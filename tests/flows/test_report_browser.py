"""A run's report.html in a real browser (headless Chromium): the page logs no JavaScript error, the
mesh viewer draws the mesh (its screenshot region is not blank), turns when dragged and switches to
the semantic labels. Screenshots are kept under the test's tmp dir, their paths printed (pytest -s)."""

import time

import numpy as np
import pytest

from flows.reconstruct import reconstruct
from tests.flows.browser import Page, find_chromium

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
        return page.errors, semantic, turned


def test_the_report_of_a_run_draws_a_viewer_that_turns_and_logs_no_javascript_error(small_cfg, tmp_path):
    shots = tmp_path / "screenshots"
    shots.mkdir()
    out = tmp_path / "run"
    reconstruct(small_cfg(), str(out))
    errors, semantic, turned = _open_report(out, shots, "default")
    assert errors == []
    assert semantic is not None and _changed_share(semantic, turned) > 0.02  # the labels button recolours the mesh
    print("screenshots:", *sorted(str(p) for p in shots.iterdir()), sep="\n  ")


def test_the_report_of_a_run_without_semantics_opens_without_error(small_cfg, tmp_path):
    shots = tmp_path / "screenshots"
    shots.mkdir()
    out = tmp_path / "run"
    reconstruct(small_cfg("segmenter=none"), str(out))
    errors, semantic, _ = _open_report(out, shots, "no_semantics")
    assert errors == [] and semantic is None  # no semantic button
    print("screenshots:", *sorted(str(p) for p in shots.iterdir()), sep="\n  ")

