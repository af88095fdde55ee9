"""Per-user folders (issue 13, item 9): numba's cache and PREFECT_HOME default to the XDG base
directories, never the checkout; a variable already set wins."""

import json
import os
import subprocess
import sys

from flows.config import ROOT

_SHOW = ("import json, os, numba.core.config as c, flows; "  # numba first: its config is fixed up
         "print(json.dumps({'numba': os.environ['NUMBA_CACHE_DIR'], 'numba_config': c.CACHE_DIR, "
         "'prefect': os.environ['PREFECT_HOME']}))")  # fmt: skip


def _dirs(tmp_path, **env) -> dict:
    base = {k: v for k, v in os.environ.items()
            if k not in ("NUMBA_CACHE_DIR", "PREFECT_HOME", "XDG_CACHE_HOME", "XDG_DATA_HOME")}  # fmt: skip
    base["TMPDIR"] = str(tmp_path / "tmp")
    os.makedirs(base["TMPDIR"], exist_ok=True)
    out = subprocess.run([sys.executable, "-c", _SHOW], cwd=tmp_path, env={**base, **env}, capture_output=True, text=True,
                         timeout=300)  # fmt: skip
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_xdg_folders_hold_the_numba_cache_and_prefect_home(tmp_path):
    d = _dirs(tmp_path, XDG_CACHE_HOME=str(tmp_path / "cache"), XDG_DATA_HOME=str(tmp_path / "data"),
              PYTHONPATH=ROOT)  # fmt: skip
    assert d["numba"] == d["numba_config"] == str(tmp_path / "cache" / "semrecon" / "numba")
    assert d["prefect"] == str(tmp_path / "data" / "semrecon" / "prefect")


def test_without_xdg_variables_the_folders_are_under_home(tmp_path):
    d = _dirs(tmp_path, HOME=str(tmp_path / "home"), PYTHONPATH=ROOT)
    assert d["numba"] == str(tmp_path / "home" / ".cache" / "semrecon" / "numba")
    assert d["prefect"] == str(tmp_path / "home" / ".local" / "share" / "semrecon" / "prefect")
    assert not any(v.startswith(ROOT + os.sep) for v in d.values())  # nothing in the checkout


def test_explicit_variables_win(tmp_path):
    d = _dirs(tmp_path, NUMBA_CACHE_DIR=str(tmp_path / "n"), PREFECT_HOME=str(tmp_path / "p"),
              XDG_CACHE_HOME=str(tmp_path / "cache"), PYTHONPATH=ROOT)  # fmt: skip
    assert d["numba"] == d["numba_config"] == str(tmp_path / "n")
    assert d["prefect"] == str(tmp_path / "p")


def test_an_unusable_home_falls_back_to_a_per_user_temporary_folder(tmp_path):
    home = tmp_path / "not_a_folder"
    home.write_text("")
    d = _dirs(tmp_path, HOME=str(home), PYTHONPATH=ROOT)
    user = f"semrecon-{os.getuid()}"
    assert d["numba"] == str(tmp_path / "tmp" / user / "numba")
    assert d["prefect"] == str(tmp_path / "tmp" / user / "prefect")
