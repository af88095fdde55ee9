"""What ``semrecon run`` prints, as a process: the first line (what runs, on which data, where the
outputs go) before torch, Open3D or Prefect is imported; on a failure, under Prefect too, two short
lines naming the step, the scene, the file and the log, the traceback in that log, exit status 1."""

import os
import re
import subprocess
import sys
import time

from flows.config import ROOT
from tests.flows.conftest import SMALL
from tests.flows.test_bad_input import CAM, redwood_frames, write_redwood  # noqa: F401  (a fixture)

HEAVY = ("torch", "open3d", "prefect", "zarr", "numba")  # zarr: the step modules (--help's table imported them)


def _broken_redwood(tmp_path, frames):
    root = write_redwood(tmp_path / "scene", *frames)
    (root / "rgbd.match").write_text("".join(f"depth/{i:05d}.png image/{i:05d}.jpg\n" for i in range(6)))
    (root / "depth" / "00003.png").unlink()
    intr = f"+dataset.intrinsics={{fx:{CAM.fx},fy:{CAM.fy},cx:{CAM.cx},cy:{CAM.cy}}}"
    base = [o for o in SMALL if not o.startswith(("dataset.", "tracker."))]
    return [*base, "dataset=redwood", f"dataset.root={root}", intr, "tracker=groundtruth", "tsdf.voxel_size=0.05",
            f"paths.store={tmp_path / 'store'}", f"paths.outputs={tmp_path / 'out'}"]  # fmt: skip


def test_the_first_line_comes_before_the_heavy_imports(tmp_path, redwood_frames):  # noqa: F811
    args = [sys.executable, "-u", "-X", "importtime", "-m", "flows.cli", "run", *_broken_redwood(tmp_path, redwood_frames),
            "runner.orchestrator=none"]  # fmt: skip
    t0 = time.monotonic()
    proc = subprocess.Popen(args, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    events, first_at = [], None  # stdout and the import log, in the order the process wrote them
    for line in proc.stdout:
        events.append(line.rstrip("\n"))
        if first_at is None and line.startswith("semrecon run: "):
            first_at = time.monotonic() - t0
    proc.wait(600)
    first = next(i for i, e in enumerate(events) if e.startswith("semrecon run: "))
    imported = [e.split("|")[-1].strip() for e in events[:first] if e.startswith("import time:")]
    assert not [m for m in imported if m.split(".")[0] in HEAVY], [m for m in imported if m.split(".")[0] in HEAVY]
    assert first_at < 10.0, first_at  # ~1 s on a quiet machine; generous for a loaded one
    assert "redwood/scene" in events[first] and str(tmp_path / "out") in events[first]


def test_a_failing_run_under_prefect_ends_with_two_short_lines_and_the_traceback_in_the_log(tmp_path, redwood_frames):  # noqa: F811
    args = [sys.executable, "-m", "flows.cli", "run", *_broken_redwood(tmp_path, redwood_frames), "runner.orchestrator=prefect"]
    out = subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert out.returncode == 1, out.stdout + out.stderr
    lines = [line for line in (out.stdout + out.stderr).splitlines() if line.strip()]
    assert lines[0].startswith("semrecon run: redwood/scene"), lines
    tail = lines[1:]
    assert len(tail) <= 3 and "Traceback" not in out.stderr, out.stderr[-3000:]
    assert re.search(r"failed in step frames \(redwood/scene\): FileNotFoundError: .*frame 3.*00003\.png", tail[-2]), tail
    log_path = tail[-1].split("full traceback: ", 1)[1]
    assert os.path.dirname(log_path).startswith(str(tmp_path / "out"))
    text = open(log_path).read()
    assert "Traceback (most recent call last)" in text and "00003.png" in text
