"""Thin wiring: the artifact store, cached steps, Prefect flows and the ``semrecon`` command line.

Prefect is configured here, before anything imports it, to run offline and quietly: its home (run
history database, profiles) in the user's data folder, ``$XDG_DATA_HOME/semrecon/prefect``
(``~/.local/share/semrecon/prefect``), not in the checkout, so an installed package or a read-only
checkout runs; analytics off; and an ephemeral-server start-up timeout that holds on 2 cores
(DESIGN.md measured 7-15 s per start, the first one past Prefect's default 20 s). A variable
already set wins.
"""

import os as _os

from tasks import user_data_dir as _user_data_dir

for _k, _v in {
    "PREFECT_HOME": _os.environ.get("PREFECT_HOME") or _user_data_dir("prefect"),
    "PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS": "90",
    "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
    "DO_NOT_TRACK": "1",
    "PREFECT_LOGGING_LEVEL": "WARNING",
    "PREFECT_LOGGING_TO_API_ENABLED": "false",
}.items():
    _os.environ.setdefault(_k, _v)

# numpy's OpenBLAS on one thread unless the user says otherwise: its idle threads busy-wait, and
# the frames step (two frames rendered at once, the store writing beside them) lost a third of its
# CPU to them: 19.4 s wall / 36.4 CPU-s with OpenBLAS's default threads, 15.5 s / 26.4 CPU-s with
# one, the same bytes (benchmarks/frames_profile.py; docs/decisions.md "numpy's BLAS threads").
# The BLAS products here are small (3x3 transforms of many points), which threads do not speed up.
if not (_os.environ.get("OPENBLAS_NUM_THREADS") or _os.environ.get("OMP_NUM_THREADS")):
    _os.environ["OPENBLAS_NUM_THREADS"] = "1"

# Open3D-ML (scikit-learn, scipy.stats: ~1.9 s of ``import open3d``) loads only if something uses it.
from flows.open3d_import import defer_unused_open3d_modules as _defer_open3d_ml  # noqa: E402

_defer_open3d_ml()
