"""The store's dealings with the file system, apart from artifacts: the lock of one artifact's
writers, temporary folders of writers that died, a full disk, and fsspec's async wrapper (zarr 3
reads and writes through an async file system).

A writer's temporary folder is ``<artifact>.partial-<host>-<pid>-<random>``: the host and pid
let a later writer on the same host delete it once that process is gone (a SIGKILLed run).
"""

from __future__ import annotations

import errno
import fcntl
import os
import shutil
import socket

import fsspec

TMP_MARK = ".partial-"
HOST = socket.gethostname().replace("-", "_")
NO_SPACE = (errno.ENOSPC, getattr(errno, "EDQUOT", errno.ENOSPC))


class FileLock:
    def __init__(self, path: str) -> None:
        self.path = path

    def __enter__(self) -> "FileLock":
        os.makedirs(os.path.dirname(self.path), exist_ok=True)
        self.fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        fcntl.flock(self.fd, fcntl.LOCK_EX)
        return self

    def __exit__(self, *exc) -> None:
        fcntl.flock(self.fd, fcntl.LOCK_UN)
        os.close(self.fd)


def no_space(exc: BaseException | None) -> bool:
    """True when ``exc`` or an exception it was raised from is a full disk (ENOSPC / EDQUOT)."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        if isinstance(exc, OSError) and exc.errno in NO_SPACE:
            return True
        exc = exc.__cause__ or exc.__context__
    return False


def remove_dead_writers(final: str) -> None:
    """Delete temporary folders of this artifact left by writers on this host that no longer run
    (a SIGKILLed run); a live writer's folder is left alone."""
    folder, name = os.path.split(final)
    if not os.path.isdir(folder):
        return
    for entry in os.listdir(folder):
        if not entry.startswith(name + TMP_MARK):
            continue
        host, _, rest = entry[len(name + TMP_MARK) :].rpartition("-")[0].rpartition("-")
        if host == HOST and rest.isdigit() and not alive(int(rest)):
            shutil.rmtree(os.path.join(folder, entry), ignore_errors=True)


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def protocols(fs: fsspec.AbstractFileSystem) -> tuple[str, ...]:
    p = fs.protocol
    return (p,) if isinstance(p, str) else tuple(p)


def async_fs(fs: fsspec.AbstractFileSystem):
    if getattr(fs, "async_impl", False):
        return fs
    from fsspec.implementations.asyn_wrapper import AsyncFileSystemWrapper

    return AsyncFileSystemWrapper(fs, asynchronous=True)

