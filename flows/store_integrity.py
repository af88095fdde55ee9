"""Integrity of stored artifacts: the content digest, per-chunk checksums, and ``semrecon store verify``.

Two checks, at two costs:

* **Chunk checksums.** Every array the store writes ends its codec chain with Zarr v3's ``crc32c``
  codec (``flows.store.chunk_compressors``): each chunk file is its zstd bytes followed by their
  CRC-32C. ``damaged_chunks`` reads the chunk files and compares, without decompressing. It finds
  a truncated, zeroed or bit-flipped chunk. A valid chunk copied over another passes it.
* **The content digest.** ``content_digest`` reads and decodes every array and re-hashes it as the
  writer did (``flows.store_digest.ContentDigest``). It also finds a swapped chunk. It costs a full
  read and decode, so it is the job of ``semrecon store verify``, not of every run.

``flows.steps.run_step`` checks the chunks of each cached artifact before reusing it, and the
inputs of a step whose compute fails on a read (the reasons are in its docstring).

The digest covers the decoded arrays (dtype, shape, bytes) and the attributes, never the encoded
chunk bytes. So adding the checksum codec changed no digest and no cache key: artifacts written
before it stay cached. They carry no checksums, though; ``store verify`` can still re-hash them.
"""

from __future__ import annotations

import logging
import re
import sys
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Mapping, Sequence

import numpy as np
import zarr
from zarr.codecs import Crc32cCodec, ShardingCodec

from flows.store_digest import ContentDigest, row_ranges

if TYPE_CHECKING:
    from flows.store import ArtifactRef, ArtifactStore

log = logging.getLogger("semrecon")

# Attributes the store adds when it commits: not part of the content digest.
META_KEYS = frozenset({"complete", "digest", "step", "key", "timings", "rows", "damaged"})
_BLOCK_ROWS = 32  # rows read at a time when re-hashing a streamed array (bounded memory)
_READ_ERROR = re.compile(r"decompress|checksum|codec|corrupt|truncat|invalid input", re.I)


def describe(ref: "ArtifactRef") -> str:
    """How messages name an artifact: its names and where it lies."""
    return f"{ref.dataset}/{ref.scene}/{ref.step}/{ref.key} ({ref.uri})"


class CorruptArtifactError(RuntimeError):
    """An artifact whose chunks fail their checksums (or do not decode); the message names it."""

    def __init__(self, ref: "ArtifactRef", problems: Sequence[str], action: str) -> None:
        self.ref, self.problems = ref, list(problems)
        super().__init__(f"artifact {describe(ref)} is damaged: {'; '.join(self.problems[:3])}"
                         f"{' ...' if len(self.problems) > 3 else ''}; {action}")


def _checksummed(arr: zarr.Array) -> bool:
    codecs = getattr(arr.metadata, "codecs", ())
    return bool(codecs) and isinstance(codecs[-1], Crc32cCodec) and not any(isinstance(c, ShardingCodec) for c in codecs)


def damaged_chunks(store: "ArtifactStore", ref: "ArtifactRef", decode_unchecked: bool = False) -> list[str]:
    """What is wrong with the artifact's chunks, one line each (empty: intact). Checksummed arrays:
    each chunk file's CRC-32C is compared with its last 4 bytes, nothing is decompressed. Arrays
    without checksums (written before they existed) are decoded when ``decode_unchecked``, else
    skipped."""
    import google_crc32c

    path = store.path(ref.dataset, ref.scene, ref.step, ref.key)
    try:
        group = store.open(ref)
        arrays = sorted(group.arrays())
    except Exception as e:  # zarr.json itself unreadable
        return [f"the group metadata does not read: {type(e).__name__}: {e}"]
    problems = []
    for name, arr in arrays:
        if _checksummed(arr):
            folder = f"{path}/{name}"
            for f in sorted(store.fs.find(folder)):
                if f.endswith("zarr.json"):
                    continue
                data = store.fs.cat_file(f)
                chunk = f[len(folder) + 1 :]
                if len(data) < 4:
                    problems.append(f"array {name!r} chunk {chunk}: {len(data)} bytes, shorter than its checksum")
                elif np.uint32(google_crc32c.value(data[:-4])).tobytes() != data[-4:]:
                    problems.append(f"array {name!r} chunk {chunk}: checksum mismatch ({len(data)} bytes)")
        elif decode_unchecked:
            try:
                for a in range(0, max(arr.shape[0] if arr.ndim else 1, 1), _BLOCK_ROWS):
                    arr[a : a + _BLOCK_ROWS] if arr.ndim else arr[...]
            except Exception as e:
                problems.append(f"array {name!r} does not decode: {type(e).__name__}: {e}")
    return problems


def set_aside(store: "ArtifactStore", ref: "ArtifactRef", problems: Sequence[str]) -> None:
    """Mark a damaged artifact incomplete (so no run reuses it and the next writer replaces it),
    with a warning that names it."""
    store.mark_incomplete(ref, "; ".join(problems))
    log.warning("[%s] %s", ref.scene, CorruptArtifactError(ref, problems, "marked incomplete; recomputing it"))


def damaged_input(store: "ArtifactStore", inputs: Mapping[str, "ArtifactRef"], error: BaseException) -> CorruptArtifactError | None:
    """After a step's compute failed with ``error``: the first input artifact whose chunks are
    damaged, marked incomplete, as an error naming it (None: the inputs are intact, ``error`` is
    the step's own). Arrays without checksums are decoded only when ``error`` looks like a failed read."""
    decode = bool(_READ_ERROR.search(f"{type(error).__name__} {error}"))
    for ref in inputs.values():
        problems = damaged_chunks(store, ref, decode_unchecked=decode)
        if problems:
            store.mark_incomplete(ref, "; ".join(problems))
            return CorruptArtifactError(ref, problems, "marked incomplete: rerun to recompute it and what depends on it")
    return None


def _stored_layouts(store: "ArtifactStore", path: str, group: zarr.Group) -> list[dict[str, list[list[int]]]]:
    """The streamed rows of each array as recorded at commit (``attrs["rows"]``); for an artifact
    written before they were recorded, the likely layouts: every row-chunked array streamed in
    full, or streamed where a chunk file exists (rows never written have none)."""
    if "rows" in group.attrs:
        return [dict(group.attrs["rows"])]
    full, present = {}, {}
    for name, a in group.arrays():
        if a.ndim >= 2 and tuple(a.chunks) == (1, *a.shape[1:]):
            full[name] = [[0, a.shape[0]]]
            files = store.fs.find(f"{path}/{name}/c")
            present[name] = row_ranges(int(f.split("/c/", 1)[1].split("/")[0]) for f in files)
    return [full] if full == present else [full, present]


def content_digest(group: zarr.Group, rows: Mapping[str, list[list[int]]]) -> str:
    """The digest of the group's content, hashed as ``ArtifactWriter`` hashed it: whole arrays by
    name, streamed arrays row by row (``rows``: name -> ``[start, stop)`` ranges)."""
    d = ContentDigest()
    for name, arr in sorted(group.arrays()):
        if name in rows:
            for start, stop in rows[name]:
                for a in range(start, stop, _BLOCK_ROWS):
                    block = arr[a : min(stop, a + _BLOCK_ROWS)]
                    for j, row in enumerate(block):
                        d.update(f"{name}[{a + j}]", row)
        else:
            d.update(name, arr[...])
    return d.finish({k: v for k, v in group.attrs.items() if k not in META_KEYS})


@dataclass(frozen=True)
class Finding:
    """One artifact's verdict: ``ok``, ``damaged`` (chunks fail their checksums or do not decode),
    ``differs`` (the content re-hashes to another digest than the stored one) or ``unverifiable``
    (written before the streamed rows were recorded, and no likely layout reproduces the digest)."""

    ref: "ArtifactRef"
    status: str
    detail: str = ""
    removed: bool = False


def verify_artifact(store: "ArtifactStore", ref: "ArtifactRef") -> Finding:
    """Checks the chunk checksums, then re-hashes the content against the stored digest."""
    problems = damaged_chunks(store, ref)
    if problems:
        return Finding(ref, "damaged", "; ".join(problems))
    path = store.path(ref.dataset, ref.scene, ref.step, ref.key)
    try:
        group = store.open(ref)
        layouts = _stored_layouts(store, path, group)
        digests = [content_digest(group, rows) for rows in layouts]
    except Exception as e:  # a chunk without checksum that does not decode
        return Finding(ref, "damaged", f"does not read: {type(e).__name__}: {e}")
    if ref.digest in digests:
        return Finding(ref, "ok")
    if "rows" not in group.attrs:
        return Finding(ref, "unverifiable", "written before the streamed rows were recorded; no likely layout "
                       f"reproduces the stored digest {ref.digest} (damaged, or frames were skipped)")
    return Finding(ref, "differs", f"stored digest {ref.digest}, the content hashes to {digests[0]}")


def verify_store(store: "ArtifactStore", remove: bool = False) -> list[Finding]:
    """Every complete artifact of the store verified (``verify_artifact``); with ``remove``, the
    damaged and differing ones deleted, so the next run recomputes them."""
    findings = []
    for ref in store.list():
        f = verify_artifact(store, ref)
        if remove and f.status in ("damaged", "differs"):
            store.fs.rm(store.path(ref.dataset, ref.scene, ref.step, ref.key), recursive=True)
            f = Finding(f.ref, f.status, f.detail, removed=True)
        findings.append(f)
    return findings


STORE_USAGE = """usage: semrecon store verify [paths.store=PATH] [--remove | store.remove=true]

Re-hashes every complete artifact of the store against its stored digest and checks its chunk
checksums; lists the ones that differ (exit status 1), or with --remove deletes them (a rerun
recomputes them). Other overrides (paths.root=...) compose the config as `semrecon run` would.
"""


def store_command(argv: Sequence[str]) -> int:
    """``semrecon store verify ...``: the exit status (0: all intact or removed, 1: damaged ones
    left, 2: a usage error)."""
    argv = list(argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(STORE_USAGE)
        return 0 if argv else 2
    if argv[0] != "verify":
        print(f"semrecon store: unknown subcommand {argv[0]!r}\n\n{STORE_USAGE}", file=sys.stderr)
        return 2
    remove, overrides = False, []
    for a in argv[1:]:
        if a == "--remove":
            remove = True
        elif a.split("=", 1)[0] == "store.remove":
            value = a.split("=", 1)[1].lower()
            if value not in ("true", "false"):
                print(f"semrecon store verify: store.remove must be true or false, got {value!r}", file=sys.stderr)
                return 2
            remove = value == "true"
        else:
            overrides.append(a)
    from flows.config import compose
    from flows.store import ArtifactStore

    try:
        root = str(compose(overrides).paths.store)
    except Exception as e:  # an unknown key, a malformed override
        print(f"semrecon store verify: {e}\n\n{STORE_USAGE}", file=sys.stderr)
        return 2
    findings = verify_store(ArtifactStore(root), remove=remove)
    counts: dict[str, int] = {}
    for f in findings:
        counts[f.status] = counts.get(f.status, 0) + 1
        if f.status != "ok":
            done = " -> removed" if f.removed else ""
            print(f"{f.status.upper()} {describe(f.ref)}: {f.detail}{done}", flush=True)
    summary = ", ".join(f"{counts.get(s, 0)} {s}" for s in ("ok", "damaged", "differs", "unverifiable"))
    removed = sum(f.removed for f in findings)
    print(f"verified {len(findings)} artifacts in {root}: {summary}{f', {removed} removed' if remove else ''}")
    return 1 if any(f.status in ("damaged", "differs") and not f.removed for f in findings) else 0
