"""Pure step functions of semrecon (no Prefect, Hydra or Zarr).

Numba kernels here use ``cache=True``; unless ``NUMBA_CACHE_DIR`` is set, their cache lives in
``<repo>/.numba_cache`` (git-ignored), so tests, CI and runs share compiled kernels. It is set
here because numba reads the variable once, at import, and every ``tasks`` module imports this
package first.
"""

import os as _os

_root = _os.path.dirname(_os.path.dirname(_os.path.abspath(__file__)))
if not _os.environ.get("NUMBA_CACHE_DIR") and _os.access(_root, _os.W_OK):
    _os.environ["NUMBA_CACHE_DIR"] = _os.path.join(_root, ".numba_cache")
