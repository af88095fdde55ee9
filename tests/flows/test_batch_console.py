"""What ``semrecon batch`` prints, as a process: each scene gets a single run's console. A first
line per scene (what runs, on which data, where its outputs go), its step lines numbered "[k/n]"
with n the steps the step graph runs for that scene, and a failing scene in two lines (step,
scene, cause; the path of its log, which holds the traceback); Prefect's tracebacks stay in the
batch's log. The other scene goes on, and the batch ends normally with its table."""

import os
import re
import subprocess
import sys

from flows.config import ROOT
from tests.flows.conftest import SMALL
from tests.flows.test_bad_input import CAM, redwood_frames, write_redwood  # noqa: F401  (a fixture)

STEP_LINE = re.compile(r"\[(\d+)/(\d+)\] \[(\w+)\] (\w+) +(computed in|cached)")


def _two_scene_batch(tmp_path, frames) -> list[str]:
    root = tmp_path / "redwood"
    for name in ("good", "bad"):
        scene = write_redwood(root / name, *frames)
        (scene / "rgbd.match").write_text("".join(f"depth/{i:05d}.png image/{i:05d}.jpg\n" for i in range(6)))
    (root / "bad" / "depth" / "00003.png").unlink()
    (tmp_path / "scenes.txt").write_text("good\nbad\n")
    intr = f"+dataset.intrinsics={{fx:{CAM.fx},fy:{CAM.fy},cx:{CAM.cx},cy:{CAM.cy}}}"
    base = [o for o in SMALL if not o.startswith(("dataset.", "tracker."))]
    return [*base, "dataset=redwood", f"dataset.root={root}", intr, "tracker=groundtruth", "tsdf.voxel_size=0.05",
            f"batch.scenes_file={tmp_path / 'scenes.txt'}", "batch.runner=sequential",
            f"paths.store={tmp_path / 'store'}", f"paths.outputs={tmp_path / 'out'}"]  # fmt: skip


def test_each_scene_of_a_batch_gets_a_first_line_numbered_steps_and_a_two_line_failure(tmp_path, redwood_frames):  # noqa: F811
    args = [sys.executable, "-m", "flows.cli", "batch", *_two_scene_batch(tmp_path, redwood_frames), "runner.orchestrator=prefect"]
    out = subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=600)
    text = out.stdout + out.stderr
    assert out.returncode == 0, text[-3000:]  # a failing scene is a row of the table, not the batch's end
    assert "Traceback" not in text, text[-3000:]
    lines = [line for line in text.splitlines() if line.strip()]

    for scene in ("good", "bad"):  # the first line of each scene: what, on which data, where it goes
        first = [line for line in lines if f"[{scene}] scene: redwood/{scene}" in line]
        assert len(first) == 1 and str(tmp_path / "out") in first[0], lines

    # The good scene's steps, numbered against the plan: redwood has no 2D labels, so once its
    # frames are read the plan is the 4 geometry steps (the semantic steps' "not run" reason).
    good = [STEP_LINE.search(line).groups() for line in lines if STEP_LINE.search(line) and "[good]" in line]
    assert [(int(k), step) for k, _, _, step, _ in good] == [(1, "frames"), (2, "poses"), (3, "tsdf"), (4, "score")], good
    assert all(n == "4" for _, n, _, step, _ in good if step != "frames"), good

    # The bad scene: two lines naming the step, the scene, the file; the traceback in its own log.
    failed = [line for line in lines if "[bad]" in line and ("failed" in line or "traceback" in line)]
    assert len(failed) == 2, failed
    assert re.search(r"\[bad\] scene failed in step frames \(redwood/bad\): FileNotFoundError: .*00003\.png", failed[0]), failed
    log_path = failed[1].split("full traceback: ", 1)[1].strip()
    assert log_path.startswith(str(tmp_path / "out")) and os.path.basename(os.path.dirname(log_path)).startswith("bad")
    log = open(log_path).read()
    assert "Traceback (most recent call last)" in log and "00003.png" in log
    assert re.search(r"scenes: 1 ok, 1 failed", text), lines[-5:]
