"""Prefect's ephemeral API server under load and under SIGKILL (issue 13, item 5): the server is a
child that dies with its run, even a SIGKILLed one; a start that fails is retried, and the error
names runner.prefect_api_url."""

import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from flows import prefect_api
from flows.config import ROOT
from tests.flows.conftest import SMALL


def _state(pid: int) -> str | None:
    """The /proc state letter of ``pid`` (R, S, Z, ...), None when it is gone."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return None


def _alive(pid: int) -> bool:
    return _state(pid) not in (None, "Z", "X")  # a zombie has no memory left, only its entry


def _children(pid: int, word: str) -> list[int]:
    found = []
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat") as f:
                ppid = int(f.read().rsplit(")", 1)[1].split()[1])
            with open(f"/proc/{d}/cmdline", "rb") as f:
                cmd = f.read().replace(b"\0", b" ").decode(errors="replace")
        except (FileNotFoundError, ProcessLookupError, IndexError, ValueError):
            continue
        if ppid == pid and word in cmd:
            found.append(int(d))
    return found


def _wait(cond, timeout_s: float) -> bool:
    """Poll ``cond`` until it holds; the timeout only bounds a failing test, it decides nothing."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.1)
    return cond()


_LAUNCHER = textwrap.dedent(
    """
    import sys, threading, time
    from flows.prefect_api import spawn_tied_to_this_process

    script, from_thread = sys.argv[1], sys.argv[2] == "thread"
    box = []
    if from_thread:  # a thread that stays: the watchdog, not the parent-death signal, ends the child
        t = threading.Thread(target=lambda: (box.append(spawn_tied_to_this_process([script])), time.sleep(600)), daemon=True)
        t.start()
        while not box:
            time.sleep(0.01)
    else:
        box.append(spawn_tied_to_this_process([script]))
    print(box[0].pid, flush=True)
    time.sleep(600)
    """
)


@pytest.mark.parametrize("spawned_from", ["main", "thread"])
def test_a_tied_child_dies_when_its_parent_is_sigkilled(tmp_path, spawned_from):
    script = tmp_path / "sleeper.py"
    script.write_text("import time\ntime.sleep(600)\n")
    launcher = subprocess.Popen([sys.executable, "-c", _LAUNCHER, str(script), spawned_from], cwd=ROOT,
                                stdout=subprocess.PIPE, text=True)  # fmt: skip
    try:
        child = int(launcher.stdout.readline())
        assert _wait(lambda: _alive(child) and "sleeper.py" in open(f"/proc/{child}/cmdline").read(), 60)
        time.sleep(0.5)  # past the child's start-up: it runs the sleeper, its guards are set
        launcher.send_signal(signal.SIGKILL)
        launcher.wait()
        assert _wait(lambda: not _alive(child), 30), f"child {child} outlived its SIGKILLed parent"
    finally:
        launcher.kill()
        launcher.wait()


def test_a_server_that_exits_at_start_is_retried_and_the_error_names_the_remedy(tmp_path, monkeypatch):
    # The server command (python -m uvicorn) finds this uvicorn first: it exits at once, code 7.
    (tmp_path / "uvicorn.py").write_text("raise SystemExit(7)\n")
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")]))
    monkeypatch.setenv("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "600")
    monkeypatch.delenv("PREFECT_API_URL", raising=False)
    monkeypatch.setattr(prefect_api, "_server", None)  # not the server an earlier test of this process started
    with pytest.raises(prefect_api.PrefectStartupError) as err:
        prefect_api.ephemeral_api_url(attempts=2)
    msg = str(err.value)
    assert "runner.prefect_api_url=" in msg and "runner.orchestrator=none" in msg
    assert "try 1: " in msg and "try 2: " in msg and msg.count("exited with code 7") == 2  # seen exiting, not waited out


def test_a_live_server_is_waited_on_not_restarted_and_stopped_when_the_wait_ends(monkeypatch):
    monkeypatch.setenv("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "0.01")  # less than its imports take
    monkeypatch.delenv("PREFECT_API_URL", raising=False)
    monkeypatch.setattr(prefect_api, "_server", None)
    before = set(_children(os.getpid(), "uvicorn"))  # an earlier test's server of this process
    with pytest.raises(prefect_api.PrefectStartupError) as err:
        prefect_api.ephemeral_api_url(attempts=2)
    msg = str(err.value)
    assert "did not start within 0 s (1 tries; 2 x PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS=0)" in msg
    assert "runner.prefect_api_url=" in msg and msg.count("did not answer") == 1  # one server, waited on
    assert not [p for p in set(_children(os.getpid(), "uvicorn")) - before if _alive(p)]  # every try's server stopped


@pytest.mark.slow
def test_a_sigkilled_run_leaves_no_prefect_server(tmp_path):
    env = {**os.environ, "PREFECT_HOME": str(tmp_path / "prefect_home")}
    env.pop("PREFECT_API_URL", None)
    cmd = [sys.executable, "-m", "flows.cli", "run", *SMALL, "dataset.num_frames=400", f"paths.store={tmp_path / 'store'}",
           f"paths.outputs={tmp_path / 'out'}"]  # fmt: skip
    run = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        assert _wait(lambda: bool(_children(run.pid, "uvicorn")) or run.poll() is not None, 300)
        servers = _children(run.pid, "uvicorn")
        assert servers and run.poll() is None, "the run ended before its Prefect server was seen"
        run.send_signal(signal.SIGKILL)
        run.wait()
        assert _wait(lambda: not any(_alive(p) for p in servers), 30), f"uvicorn {servers} outlived its run"
    finally:
        run.kill()
        run.wait()


_FAKE_UVICORN = textwrap.dedent(
    """
    # Stands in for `python -m uvicorn ... --port N`: answers every GET with 200 on that port.
    import http.server, sys
    port = int(sys.argv[sys.argv.index("--port") + 1])
    class Ok(http.server.BaseHTTPRequestHandler):
        def do_GET(self):
            self.send_response(200)
            self.end_headers()
        def log_message(self, *a):
            pass
    http.server.HTTPServer(("127.0.0.1", port), Ok).serve_forever()
    """
)


@pytest.fixture
def no_standing_server(monkeypatch):
    """No server named anywhere: not in the environment, and not in Prefect's settings, which an
    earlier test of the same process may have left holding its server's URL."""
    from prefect.settings import PREFECT_API_URL, temporary_settings

    monkeypatch.delenv("PREFECT_API_URL", raising=False)
    with temporary_settings(restore_defaults={PREFECT_API_URL}):
        yield


def test_a_server_spawned_early_is_the_one_the_run_waits_for(tmp_path, monkeypatch, no_standing_server):
    (tmp_path / "uvicorn.py").write_text(_FAKE_UVICORN)
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")]))
    monkeypatch.setattr(prefect_api, "_server", None)
    monkeypatch.setattr(prefect_api, "_early", None)
    assert not prefect_api.spawn_ephemeral_server("http://127.0.0.1:4200/api")  # a standing server: nothing spawned
    assert prefect_api._early is None
    assert prefect_api.spawn_ephemeral_server(None)
    early = prefect_api._early
    try:
        assert early.process.poll() is None and not prefect_api.spawn_ephemeral_server(None)  # one server, not two
        url = prefect_api.ephemeral_api_url(attempts=1)
        assert url == early.api_url and prefect_api._server is early and prefect_api._early is None
        assert not prefect_api.spawn_ephemeral_server(None)  # the one that is up serves the rest of the process
    finally:
        early.stop()
