"""Which Prefect API a run talks to: a standing server (``runner.prefect_api_url``) or one ephemeral
server per driver process, shared with the processes it starts, and gone with that process.

Why share: Prefect starts an ephemeral API server in every process that has no ``PREFECT_API_URL``.
Dask worker processes, process-pool workers and joblib sweep members would each start their own,
all on the one SQLite database under ``PREFECT_HOME``, and lock each other ("database is locked").
So the driver starts (or names) one server and exports its URL, to its settings context (which
Prefect serializes to task runners' workers) and to ``os.environ`` (which child processes inherit).

Why not Prefect's own ephemeral server (``SubprocessASGIServer``): a SIGKILLed run left its
uvicorn child (~230 MB) running under PID 1, and four runs started side by side on 2 loaded cores
failed with "Timed out while attempting to connect to ephemeral Prefect API server", with no
remedy named; a server that exits at start-up (a port taken, a locked database) is waited on for
the whole timeout. Here the same uvicorn command is started so that it dies with this process
(``spawn_tied_to_this_process``: a parent-death signal, and a watchdog on the parent's pid), a
live server is waited on three times Prefect's timeout (``ephemeral_api_url``: slow under load is
not dead), one that exits is started again at once on another port, and the failure names
``runner.prefect_api_url``.

One server shared by all runs of a user (started by the first, found by the others) was not
chosen: it must outlive the run that started it, which is what "no child outlives its run" rules
out, and a standing server (``prefect server start`` + ``runner.prefect_api_url``) already is one.
"""

from __future__ import annotations

import atexit
import contextlib
import os
import random
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from typing import Iterator, Sequence

ATTEMPTS = 3  # server starts tried, and the wait in units of PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS

REMEDY = (
    "Start a standing server once (`prefect server start`, or `prefect server start --port 4200 "
    "--no-ui`) and pass runner.prefect_api_url=http://127.0.0.1:4200/api; or run without Prefect: "
    "runner.orchestrator=none."
)


class PrefectStartupError(RuntimeError):
    def __init__(self, message: str, exited: bool = False):
        super().__init__(message)
        self.exited = exited  # the server process ended (rather than not answering in time)


# Run in the child before the real command (by exec, so the pid stays): the kernel sends SIGKILL
# when the parent dies (prctl PR_SET_PDEATHSIG, Linux; only when the parent's main thread spawned
# it, since the signal follows the spawning thread), and a thread checks the parent pid every
# 0.5 s (every platform, any thread; exec would end it, so the command runs in this interpreter).
_BOOT = r"""
import ctypes, os, runpy, signal, sys, threading, time
parent = int(os.environ.pop("SEMRECON_PARENT_PID"))
if os.environ.pop("SEMRECON_PDEATHSIG", "") == "1" and sys.platform.startswith("linux"):
    ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL), 0, 0, 0)  # 1 = PR_SET_PDEATHSIG
if os.getppid() != parent:  # the parent died before the signal was set
    os._exit(1)
def _watch():
    while os.getppid() == parent:
        time.sleep(0.5)
    os._exit(1)
threading.Thread(target=_watch, daemon=True).start()
kind, target, *args = sys.argv[1:]
sys.argv = [target, *args]
if kind == "-m":
    runpy.run_module(target, run_name="__main__", alter_sys=True)
else:
    runpy.run_path(target, run_name="__main__")
"""


def spawn_tied_to_this_process(python_args: Sequence[str], **popen_kwargs) -> subprocess.Popen:
    """``python <python_args>`` (``["-m", module, ...]`` or ``[script, ...]``) in a child that dies
    with this process, even when this process is SIGKILLed."""
    args = list(python_args)
    if args[0] != "-m":
        args = ["-f", *args]
    env = dict(popen_kwargs.pop("env", None) or os.environ)
    env["SEMRECON_PARENT_PID"] = str(os.getpid())
    if threading.current_thread() is threading.main_thread():
        env["SEMRECON_PDEATHSIG"] = "1"
    return subprocess.Popen([sys.executable, "-c", _BOOT, *args], env=env, **popen_kwargs)


def _free_port() -> int:
    with contextlib.closing(socket.socket(socket.AF_INET, socket.SOCK_STREAM)) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class EphemeralServer:
    """Prefect's API (uvicorn, ``prefect.server.api.server:create_app``, as Prefect 3.9's
    ``SubprocessASGIServer`` runs it) in a child tied to this process."""

    def __init__(self) -> None:
        self.process: subprocess.Popen | None = None
        self.port: int | None = None
        self._log = None

    @property
    def api_url(self) -> str:
        return f"http://127.0.0.1:{self.port}/api"

    def _spawn(self) -> None:
        import prefect
        from prefect.settings import get_current_settings

        self.port = _free_port()
        env = {**os.environ, "PREFECT_UI_ENABLED": "0", "PREFECT__SERVER_EPHEMERAL": "1", "PREFECT__SERVER_FINAL": "1",
               **get_current_settings().to_environment_variables(exclude_unset=True)}  # fmt: skip
        env.pop("PREFECT_API_URL", None)
        self._log = tempfile.TemporaryFile()
        self.process = spawn_tied_to_this_process(
            ["-m", "uvicorn", "--app-dir", str(prefect.__module_path__.parent), "--factory",
             "prefect.server.api.server:create_app", "--host", "127.0.0.1", "--port", str(self.port),
             "--log-level", "error", "--lifespan", "on"],
            env=env, stdout=subprocess.DEVNULL, stderr=self._log,
        )  # fmt: skip

    def _output(self) -> str:
        if self._log is None:
            return ""
        self._log.seek(0)
        return self._log.read().decode(errors="replace")[-2000:].strip()

    def start(self, timeout_s: float) -> None:
        """Until /api/health answers; raises ``PrefectStartupError`` after ``timeout_s`` or when the
        server exits (other than for a taken port, which is retried on another port at once)."""
        import httpx

        deadline = time.monotonic() + timeout_s
        if self.process is None:  # else spawned early (``spawn_ephemeral_server``): only waited on here
            self._spawn()
        # One client for all the polls: ``httpx.get`` builds a client (and its SSL context) per
        # call, 49 ms of CPU each, a quarter of a core taken from the starting server at 5 polls/s.
        with httpx.Client(timeout=5) as client:
            self._wait_for_health(client, deadline, timeout_s)

    def _wait_for_health(self, client, deadline: float, timeout_s: float) -> None:
        import httpx

        while time.monotonic() < deadline:
            code = self.process.poll()
            if code == 3:  # uvicorn: the port was taken between the check and its bind
                self._spawn()
                continue
            if code is not None:
                raise PrefectStartupError(f"Prefect's API server exited with code {code} while starting: {self._output()}",
                                          exited=True)  # fmt: skip
            try:
                if client.get(f"{self.api_url}/health").status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        raise PrefectStartupError(f"Prefect's API server did not answer {self.api_url}/health within {timeout_s:.0f} s"
                                  + (f": {self._output()}" if self._output() else ""))  # fmt: skip

    def stop(self) -> None:
        if self.process is not None and self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        self.process = None
        if self._log is not None:
            self._log.close()
            self._log = None


_server: EphemeralServer | None = None
_early: EphemeralServer | None = None  # spawned by ``spawn_ephemeral_server``, not yet waited on
_server_lock = threading.Lock()


def spawn_ephemeral_server(api_url: str | None = None) -> bool:
    """Start this process's ephemeral server now and return at once (True when one was spawned);
    ``ephemeral_api_url`` waits for it later. Nothing is spawned when ``api_url``, Prefect's
    ``PREFECT_API_URL`` setting or the variable names a server, or one is up already.

    Why: the server's start-up is ~7 CPU-s in its own process (its imports, the database): 7-23 s
    of wall time that ``semrecon run`` spent waiting before its first step. Spawned right after the
    config checks, it starts on the other core while this process imports Open3D, torch and the
    steps, and the wait that is left is short. Call from the main thread (the parent-death signal
    follows the spawning thread) and after Prefect's logging is set up (this imports Prefect)."""
    global _early
    from prefect.settings import PREFECT_API_URL

    if api_url or PREFECT_API_URL.value() or os.environ.get("PREFECT_API_URL"):
        return False
    with _server_lock:
        if _early is not None or (_server is not None and _server.process is not None and _server.process.poll() is None):
            return False
        server = EphemeralServer()
        server._spawn()
        atexit.register(server.stop)
        _early = server
        return True


def ephemeral_api_url(attempts: int = ATTEMPTS) -> str:
    """The URL of this process's ephemeral server, started on first use and stopped when the
    process exits.

    A server that is alive is waited on for ``attempts`` x ``PREFECT_SERVER_EPHEMERAL_STARTUP_
    TIMEOUT_SECONDS`` in all (270 s by default), never restarted: four servers starting at once on
    one database on 2 loaded cores (load 8-11) each answered after ~3 min, and a restart after 90 s
    only started over (all four failed three times). A server that exits is started again at once,
    up to ``attempts`` times."""
    global _server, _early
    with _server_lock:
        if _server is not None and _server.process is not None and _server.process.poll() is None:
            return _server.api_url
        timeout = float(os.environ.get("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "90"))
        budget = attempts * timeout
        deadline = time.monotonic() + budget
        errors = []
        for attempt in range(attempts):
            server, _early = (_early or EphemeralServer()), None
            try:
                server.start(max(deadline - time.monotonic(), 0.0))
            except PrefectStartupError as e:
                server.stop()
                errors.append(f"try {attempt + 1}: {e}")
                if not e.exited or time.monotonic() >= deadline:
                    break  # alive but silent for the whole budget: another start would not be faster
                time.sleep(random.uniform(1.0, 3.0))  # runs started together spread out
                continue
            _server = server
            atexit.register(server.stop)
            return server.api_url
        raise PrefectStartupError(
            f"Prefect's ephemeral API server did not start within {budget:.0f} s ({len(errors)} tries; "
            f"{attempts} x PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS={timeout:.0f}). {REMEDY}\n" + "\n".join(errors)
        )


@contextlib.contextmanager
def prefect_api(api_url: str | None) -> Iterator[dict]:
    """Use ``api_url`` (a standing server), or start one ephemeral server for this process and its
    children. Yields ``{"url": ..., "startup_s": ...}`` (start-up 0 when the server was already up)."""
    from prefect.settings import PREFECT_API_URL, temporary_settings

    t0 = time.perf_counter()
    url = api_url or PREFECT_API_URL.value() or os.environ.get("PREFECT_API_URL")
    if not url:
        url = ephemeral_api_url()
    info = {"url": str(url), "startup_s": time.perf_counter() - t0}
    previous = os.environ.get("PREFECT_API_URL")
    os.environ["PREFECT_API_URL"] = str(url)
    try:
        with temporary_settings(updates={PREFECT_API_URL: str(url)}):
            yield info
    finally:
        if previous is None:
            os.environ.pop("PREFECT_API_URL", None)
        else:
            os.environ["PREFECT_API_URL"] = previous
