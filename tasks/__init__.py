"""Pure step functions of semrecon (no Prefect, Hydra or Zarr).

Numba kernels here use ``cache=True``; unless ``NUMBA_CACHE_DIR`` is set, their cache lives in the
user's cache folder, ``$XDG_CACHE_HOME/semrecon/numba`` (``~/.cache/semrecon/numba``), not in the
checkout: an installed package or a read-only checkout caches too, and the checkouts of one user
share the folder (numba keeps each source file's kernels apart by its full path and checks them
against the file). It is set here because numba reads the variable once, at import, and every
``tasks`` module imports this package first. ``flows`` puts ``PREFECT_HOME`` under the user's
data folder the same way (``user_data_dir``).
"""

import os as _os


def _user_dir(xdg_var: str, fallback: str, *parts: str) -> str:
    """``$<xdg_var>/semrecon/<parts>``, else ``~/<fallback>/semrecon/<parts>`` (the XDG base
    directories); a folder under the system's temporary folder, per user, where neither can be
    written (no home, or a read-only one)."""
    base = _os.environ.get(xdg_var) or _os.path.join(_os.path.expanduser("~"), fallback)
    path = _os.path.join(base, "semrecon", *parts)
    try:
        _os.makedirs(path, exist_ok=True)
        if _os.access(path, _os.W_OK):
            return path
    except OSError:
        pass
    import tempfile

    uid = _os.getuid() if hasattr(_os, "getuid") else _os.environ.get("USERNAME", "user")
    path = _os.path.join(tempfile.gettempdir(), f"semrecon-{uid}", *parts)
    _os.makedirs(path, exist_ok=True)
    return path


def user_cache_dir(*parts: str) -> str:
    """A folder of this user's caches (rebuilt when deleted): ``$XDG_CACHE_HOME/semrecon/...``."""
    return _user_dir("XDG_CACHE_HOME", ".cache", *parts)


def user_data_dir(*parts: str) -> str:
    """A folder of this user's data (kept): ``$XDG_DATA_HOME/semrecon/...`` (``~/.local/share``)."""
    return _user_dir("XDG_DATA_HOME", _os.path.join(".local", "share"), *parts)


if not _os.environ.get("NUMBA_CACHE_DIR"):
    _os.environ["NUMBA_CACHE_DIR"] = user_cache_dir("numba")
    import sys as _sys

    if "numba.core.config" in _sys.modules:  # numba imported first: its config read the variable already
        _sys.modules["numba.core.config"].CACHE_DIR = _os.environ["NUMBA_CACHE_DIR"]
