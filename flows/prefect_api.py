"""Which Prefect API a run talks to: a standing server (``runner.prefect_api_url``) or one ephemeral
server per driver process, shared with the processes it starts.

Why share: Prefect starts an ephemeral API server in every process that has no ``PREFECT_API_URL``.
Dask worker processes, process-pool workers and joblib sweep members would each start their own,
all on the one SQLite database under ``PREFECT_HOME``, and lock each other ("database is locked").
So the driver starts (or names) one server and exports its URL, to its settings context (which
Prefect serializes to task runners' workers) and to ``os.environ`` (which child processes inherit).
"""

from __future__ import annotations

import contextlib
import os
import time
from typing import Iterator


@contextlib.contextmanager
def prefect_api(api_url: str | None) -> Iterator[dict]:
    """Use ``api_url`` (a standing server), or start one ephemeral server for this process and its
    children. Yields ``{"url": ..., "startup_s": ...}`` (start-up 0 when the server was already up)."""
    from prefect.settings import PREFECT_API_URL, temporary_settings

    t0 = time.perf_counter()
    url = api_url or PREFECT_API_URL.value() or os.environ.get("PREFECT_API_URL")
    if not url:
        from prefect.server.api.server import SubprocessASGIServer

        server = SubprocessASGIServer()  # one per process (Prefect keeps it until the process exits)
        server.start(timeout=int(os.environ.get("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "90")))
        url = server.api_url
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
