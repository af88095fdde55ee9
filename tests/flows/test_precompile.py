"""``make setup`` compiles numba's kernels (``python -m flows.precompile``), so that a fresh clone's
first run loads them instead of compiling them inside its steps."""

import os
import subprocess
import sys

import pytest

from flows.config import ROOT
from flows.precompile import cached_kernel_files


def _precompile(cache_dir) -> str:
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache_dir), "OMP_NUM_THREADS": "1"}
    r = subprocess.run([sys.executable, "-m", "flows.precompile", "network.checkpoint=null"], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    return r.stdout


def test_kernel_files_are_counted(tmp_path):
    (tmp_path / "a").mkdir()
    for name in ("a/k-1.py311.1.nbc", "a/k-1.py311.nbi", "b.nbc"):
        (tmp_path / name).write_bytes(b"")
    assert cached_kernel_files(str(tmp_path)) == 2


@pytest.mark.slow
def test_precompile_fills_an_empty_cache_and_a_second_run_adds_nothing(tmp_path):
    cache = tmp_path / "numba"
    first = _precompile(cache)
    compiled = cached_kernel_files(str(cache))
    assert compiled >= 15, first  # the tracker's, the renderer's, the depth kernels and the segmentation's
    second = _precompile(cache)
    assert cached_kernel_files(str(cache)) == compiled, second  # loaded, not compiled again
    assert "(0 new)" in second
