"""Thin wiring: the artifact store, cached steps, Prefect flows and the ``semrecon`` command line.

Prefect is configured here, before anything imports it, to run offline and quietly: its home inside
the project, analytics off, and an ephemeral-server start-up timeout that holds on 2 cores
(DESIGN.md measured 7-15 s per start, the first one past Prefect's default 20 s).
"""

import os as _os

_ROOT = _os.path.dirname(_os.path.dirname(_os.path.abspath(__file__)))
for _k, _v in {
    "PREFECT_HOME": _os.path.join(_ROOT, ".prefect"),
    "PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS": "90",
    "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
    "DO_NOT_TRACK": "1",
    "PREFECT_LOGGING_LEVEL": "WARNING",
    "PREFECT_LOGGING_TO_API_ENABLED": "false",
}.items():
    _os.environ.setdefault(_k, _v)
