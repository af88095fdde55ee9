"""The artifact store: the one catalog of what semrecon has computed, and the source of truth for caching.

Layout: ``<root>/<dataset>/<scene>/<step>/<key>.zarr`` (Zarr v3 groups), ``root`` a local path or any
fsspec URL (``s3://bucket/semrecon``, ``memory://...``).

* Names are single safe path components (``flows.store_names``), so a scene such as
  ``../../escape`` is refused, naming it; a 7-Scenes scene ``chess/seq-01`` lives in the folder
  ``chess+seq-01`` (refs keep the scene's own name). Every artifact path is also checked to lie
  under the root before anything is read or written there, on local disk and fsspec URLs alike.
* A full disk while writing ends in an ``OSError`` (ENOSPC) naming the store and saying that a
  rerun resumes: what was complete stays complete, the partial artifact is removed.

* The cache ``key`` of an artifact is a hash of (step name, step VERSION, the config subtree the step
  reads, the digests of its upstream artifacts): change one step's parameter and only that step and
  what depends on it get new keys.
* An artifact's ``digest`` is a hash of its content (array bytes, shapes, dtypes and attributes),
  computed while it is written. Downstream keys use digests, so a recomputed upstream that gives
  the same bytes keeps its downstream valid. Every chunk also ends with a CRC-32C of its bytes;
  ``flows.store_integrity`` checks both (``semrecon store verify``).
* Completion protocol: on local disk an artifact is written under a temporary name and renamed into
  place when fully written (rename is atomic on POSIX). On object stores, which cannot rename, it is
  written in place and ``attrs["complete"]`` is set last. Either way only groups with
  ``attrs["complete"] == True`` count as done; anything else is a crashed writer's leftover, which
  ``lookup`` ignores and the next writer replaces.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import posixpath
import shutil
import uuid
from dataclasses import dataclass
from typing import Any, Mapping

import fsspec
import numpy as np
import zarr
from zarr.codecs import Crc32cCodec, ZstdCodec
from zarr.storage import FsspecStore, LocalStore

from flows.store_digest import ContentDigest, json_default, row_ranges
from flows.store_files import HOST, TMP_MARK, FileLock, async_fs, no_space, protocols, remove_dead_writers
from flows.store_names import check_name, scene_folder, scene_of_folder

FORMAT_VERSION = 1  # bump when the layout of the store itself changes
CHUNK_CHECKSUMS = True


@dataclass(frozen=True)
class ArtifactRef:
    """A small reference to a complete artifact: what tasks pass around instead of arrays."""

    dataset: str
    scene: str
    step: str
    key: str
    uri: str
    digest: str


def cache_key(step: str, version: str, config: Any, upstream: Mapping[str, str]) -> str:
    """Hash of (step, VERSION, config subtree, upstream digests): 20 hex characters."""
    payload = {"format": FORMAT_VERSION, "step": step, "version": version, "config": config, "upstream": dict(upstream)}
    text = json.dumps(payload, sort_keys=True, default=json_default)
    return hashlib.sha256(text.encode()).hexdigest()[:20]


def chunk_compressors() -> tuple:
    """Every array's bytes-to-bytes codecs: zstd at level 1, then a CRC-32C of the compressed
    chunk. ``CHUNK_CHECKSUMS = False`` only to measure what the checksums cost.

    Level 1, not zstd's default 3 (``level=0``): a demo frame (colour, depth, labels, instances)
    is written in 25.7 instead of 31.9 ms CPU for 3 % more bytes (``benchmarks/store_append.py``).
    The level changes chunk bytes only: digests and cache keys are of the decoded arrays, and
    chunks of any level (the stores written at level 3) decode alike."""
    zstd = ZstdCodec(level=1, checksum=False)
    return (zstd, Crc32cCodec()) if CHUNK_CHECKSUMS else (zstd,)


class ArtifactWriter:
    """Writes one artifact's arrays; use through ``ArtifactStore.writer`` (a context manager).

    ``put(name, array)`` writes a whole array; ``create(name, shape, dtype)`` then ``append(name, i,
    value)`` streams an array along its first axis (frames), so a step never holds all frames.
    ``attrs`` are part of the content digest; ``timings`` (seconds, fps) are stored beside them as
    ``attrs["timings"]`` but not hashed, since they change from run to run for the same content.
    """

    def __init__(self, group: zarr.Group) -> None:
        self.group = group
        self.attrs: dict[str, Any] = {}
        self.timings: dict[str, Any] = {}
        self.ref: ArtifactRef | None = None  # set when the transaction commits
        self._digest = ContentDigest()
        self._streams: dict[str, zarr.Array] = {}
        self._rows: dict[str, set[int]] = {}  # streamed rows written, recorded so a verify can re-hash them

    def put(self, name: str, data: np.ndarray, chunks: tuple[int, ...] | None = None) -> None:
        data = np.asarray(data)
        arr = self.group.create_array(name, shape=data.shape, dtype=data.dtype, chunks=chunks or "auto",
                                      compressors=chunk_compressors())
        if data.size:
            arr[...] = data
        self._digest.update(name, data)

    def create(self, name: str, shape: tuple[int, ...], dtype: Any, fill_value: Any = 0) -> None:
        """An array streamed one row (frame) at a time along axis 0; rows never written keep fill_value."""
        chunks = (1,) + tuple(shape[1:])
        self._streams[name] = self.group.create_array(
            name, shape=shape, dtype=dtype, chunks=chunks, fill_value=fill_value, compressors=chunk_compressors()
        )
        self._rows[name] = set()

    def append(self, name: str, index: int, value: np.ndarray) -> None:
        arr = self._streams[name]
        value = np.asarray(value, dtype=arr.dtype)
        if index in self._rows[name]:  # a second update would hash both values
            raise ValueError(f"row {index} of {name!r} was already written")
        arr[index] = value
        self._rows[name].add(int(index))
        self._digest.update(f"{name}[{index}]", value)

    def finish(self) -> str:
        return self._digest.finish(self.attrs)

    def rows(self) -> dict[str, list[list[int]]]:
        return {name: row_ranges(rows) for name, rows in self._rows.items()}


class ArtifactStore:
    """Named, content-addressed Zarr artifacts under one root (a local path or an fsspec URL)."""

    def __init__(self, root: str) -> None:
        self.root = str(root)
        self.fs, self._base = fsspec.core.url_to_fs(self.root)
        self.local = "file" in protocols(self.fs)
        if self.local:
            self._base = os.path.abspath(self._base)

    # -- naming ---------------------------------------------------------------------------------
    def path(self, dataset: str, scene: str, step: str, key: str) -> str:
        """Where the artifact lives; ``ValueError`` naming the value for a name that would leave the root."""
        parts = (check_name(dataset, "dataset"), scene_folder(scene), check_name(step, "step"), check_name(key, "key"))
        return self._inside_root("/".join((self._base, *parts[:3], f"{parts[3]}.zarr")), f"{dataset}/{scene}/{step}/{key}")

    def _inside_root(self, path: str, what: str) -> str:
        # The names above cannot leave the root; this checks the joined path itself, so no other
        # route to it (a future caller, an odd root) can either.
        norm = os.path.normpath if self.local else posixpath.normpath
        base = norm(self._base)
        if os.path.commonpath([base, norm(path)]) != base:
            raise ValueError(f"artifact {what!r} resolves to {path}, outside the store {self.root}: refused")
        return path

    def _zarr_store(self, path: str, read_only: bool):
        if self.local:
            return LocalStore(path, read_only=read_only)
        return FsspecStore(async_fs(self.fs), path=path, read_only=read_only)

    def uri(self, path: str) -> str:
        return path if self.local else self.fs.unstrip_protocol(path)

    # -- reading --------------------------------------------------------------------------------
    def lookup(self, dataset: str, scene: str, step: str, key: str) -> ArtifactRef | None:
        """The complete artifact with this key, or None (absent, or a crashed writer's leftover)."""
        path = self.path(dataset, scene, step, key)
        if not self.fs.exists(path):
            return None
        try:
            attrs = zarr.open_group(self._zarr_store(path, True), mode="r").attrs
        except Exception:  # an unreadable group is a leftover, never an artifact
            return None
        if attrs.get("complete") is not True:
            return None
        return ArtifactRef(dataset, scene, step, key, self.uri(path), str(attrs["digest"]))

    def open(self, ref: ArtifactRef) -> zarr.Group:
        """The artifact's Zarr group, read-only."""
        path = self.path(ref.dataset, ref.scene, ref.step, ref.key)
        group = zarr.open_group(self._zarr_store(path, True), mode="r")
        if group.attrs.get("complete") is not True:
            raise FileNotFoundError(f"artifact {ref.uri} is not complete")
        return group

    def mark_incomplete(self, ref: ArtifactRef, reason: str) -> None:
        """A damaged artifact no longer counts as complete (``lookup`` ignores it, the next writer
        replaces it); ``attrs["damaged"]`` says why."""
        path = self.path(ref.dataset, ref.scene, ref.step, ref.key)
        zarr.open_group(self._zarr_store(path, False), mode="r+").attrs.update({"complete": False, "damaged": reason})

    def list(self, dataset: str | None = None, scene: str | None = None, step: str | None = None) -> list[ArtifactRef]:
        """Complete artifacts matching the given names (None = any), sorted by path."""
        refs = []
        for path in sorted(self.fs.glob(self._pattern(dataset, scene, step, "*.zarr"))):
            parts = path.rstrip("/").split("/")
            if TMP_MARK in parts[-1] or parts[-1].endswith(".lock"):
                continue
            names = self._names_of(path)
            ref = self.lookup(*names) if names is not None else None
            if ref is not None:
                refs.append(ref)
        return refs

    def _pattern(self, dataset: str | None, scene: str | None, step: str | None, name: str) -> str:
        names = [check_name(dataset, "dataset") if dataset else "*", scene_folder(scene) if scene else "*",
                 check_name(step, "step") if step else "*"]
        return "/".join([self._base, *names, name])

    @staticmethod
    def _names_of(path: str) -> tuple[str, str, str, str] | None:
        """(dataset, scene, step, key) of a folder a glob found, or None for one the store did not
        name (an older layout, a stray folder)."""
        parts = path.rstrip("/").split("/")
        key = parts[-1].split(".zarr", 1)[0]
        try:
            scene = scene_of_folder(parts[-3])
            scene_folder(scene)
            return check_name(parts[-4], "dataset"), scene, check_name(parts[-2], "step"), check_name(key, "key")
        except (ValueError, IndexError):
            return None

    # -- writing --------------------------------------------------------------------------------
    def writer(self, dataset: str, scene: str, step: str, key: str) -> "_WriteTransaction":
        """Context manager yielding an ``ArtifactWriter``; on normal exit the artifact is committed
        (and ``tx.ref`` set), on an exception nothing is left that counts as complete."""
        return _WriteTransaction(self, dataset, scene, step, key)

    def write(self, dataset: str, scene: str, step: str, key: str, arrays: Mapping[str, np.ndarray], attrs: Mapping[str, Any]) -> ArtifactRef:
        with self.writer(dataset, scene, step, key) as w:
            for name, data in arrays.items():
                w.put(name, data)
            w.attrs.update(attrs)
        return w.ref

    def lock(self, dataset: str, scene: str, step: str, key: str):
        """An exclusive lock on computing one artifact, so concurrent runs compute it once: the
        second waits, then finds it complete. Local disk: ``fcntl.flock`` on ``<key>.zarr.lock``
        (released by the kernel if the holder dies). Object stores have no such primitive: there
        concurrent writers may both compute; the last complete write wins and nothing incomplete
        is ever read."""
        if not self.local:
            return contextlib.nullcontext()
        return FileLock(self.path(dataset, scene, step, key) + ".lock")

    def remove_leftovers(self, dataset: str | None = None, scene: str | None = None) -> list[str]:
        """Delete temporary and incomplete artifact folders (crashed writers). Returns their paths."""
        removed = []
        for path in self.fs.glob(self._pattern(dataset, scene, None, "*.zarr*")):
            name = path.rstrip("/").split("/")[-1]
            names = self._names_of(path)
            if name.endswith(".lock") or names is None:
                continue
            if TMP_MARK in name or self.lookup(*names) is None:
                self.fs.rm(path, recursive=True)
                removed.append(path)
        return removed


class _WriteTransaction:
    def __init__(self, store: ArtifactStore, dataset: str, scene: str, step: str, key: str) -> None:
        self.store, self.names = store, (dataset, scene, step, key)
        self.final = store.path(dataset, scene, step, key)
        self.ref: ArtifactRef | None = None
        # Local disk: write beside the final name, rename at the end. Object store: write in place.
        self.tmp = f"{self.final}{TMP_MARK}{HOST}-{os.getpid()}-{uuid.uuid4().hex[:8]}" if store.local else self.final

    def __enter__(self) -> ArtifactWriter:
        if self.store.local:
            remove_dead_writers(self.final)
        elif self.store.fs.exists(self.final):
            self.store.fs.rm(self.final, recursive=True)  # an incomplete leftover: lookup said so
        try:
            group = zarr.open_group(self.store._zarr_store(self.tmp, False), mode="w")
            group.attrs["complete"] = False
        except OSError as e:
            self._discard()
            self._raise_if_no_space(e)
            raise
        self.writer = ArtifactWriter(group)
        return self.writer

    def _discard(self) -> None:
        if self.store.local:
            shutil.rmtree(self.tmp, ignore_errors=True)

    def _raise_if_no_space(self, exc: BaseException) -> None:
        """A full disk (or quota) while writing: say which store, and that nothing is lost."""
        if no_space(exc):
            raise OSError(
                errno.ENOSPC,
                f"no space left on the device of the store {self.store.root} while writing "
                f"{self.store.uri(self.final)}: free some space (or set paths.store to another disk) and "
                "rerun the same command; the artifacts already complete are kept and the rerun resumes from them",
            ) from exc

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self._discard()
            self._raise_if_no_space(exc)
            return
        try:
            self._commit()
        except OSError as e:
            self._discard()
            self._raise_if_no_space(e)
            raise

    def _commit(self) -> None:
        attrs = dict(self.writer.attrs)
        digest = self.writer.finish()
        meta = {"digest": digest, "step": self.names[2], "key": self.names[3], "timings": dict(self.writer.timings),
                "rows": self.writer.rows()}
        clash = sorted(set(attrs) & set(meta))
        if clash:  # they would overwrite the hashed value, and no verify could re-hash it
            raise ValueError(f"attributes {clash} of {self.store.uri(self.final)} are names the store reserves")
        self.writer.group.attrs.update({**attrs, **meta})
        if self.store.local:
            self.writer.group.attrs["complete"] = True
            try:
                os.makedirs(os.path.dirname(self.final), exist_ok=True)
                if os.path.exists(self.final):
                    # A leftover or a concurrent writer's result: a complete one wins, else replace.
                    if self.store.lookup(*self.names) is not None:
                        shutil.rmtree(self.tmp, ignore_errors=True)
                        self.ref = self.writer.ref = self.store.lookup(*self.names)
                        return
                    shutil.rmtree(self.final, ignore_errors=True)
                os.rename(self.tmp, self.final)
            except BaseException:
                shutil.rmtree(self.tmp, ignore_errors=True)
                raise
        else:
            self.writer.group.attrs["complete"] = True  # last write: the commit point
        self.ref = self.writer.ref = self.store.lookup(*self.names)
        if self.ref is None:
            raise RuntimeError(f"artifact {self.final} was written but does not read back as complete")
