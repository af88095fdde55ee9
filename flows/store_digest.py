"""The content digest of an artifact, as the store's writer computes it while arrays stream in
and ``semrecon store verify`` recomputes it (``flows.store_integrity``): both import it from here,
so the writer does not depend on the verifier.

The digest covers the decoded arrays (dtype, shape, bytes) and the attributes, never the encoded
chunk bytes (see ``flows.store_integrity``).
"""

from __future__ import annotations

import hashlib
import json
from typing import Any, Mapping, Sequence

import numpy as np


def json_default(o: Any) -> Any:
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"cannot hash config value of type {type(o).__name__}: {o!r}")


class ContentDigest:
    """Incremental content hash of an artifact (blake2b, order-independent across arrays)."""

    def __init__(self) -> None:
        self._parts: dict[str, "hashlib._Hash"] = {}

    def update(self, name: str, data: np.ndarray) -> None:
        h = self._parts.setdefault(name, hashlib.blake2b(digest_size=16))
        data = np.ascontiguousarray(data)
        h.update(f"{data.dtype.str}{data.shape}".encode())
        h.update(data.tobytes())

    def finish(self, attrs: Mapping[str, Any]) -> str:
        h = hashlib.blake2b(digest_size=16)
        for name in sorted(self._parts):
            h.update(name.encode())
            h.update(self._parts[name].digest())
        h.update(json.dumps(attrs, sort_keys=True, default=json_default).encode())
        return h.hexdigest()


def row_ranges(rows: Sequence[int]) -> list[list[int]]:
    """Sorted row indices as ``[start, stop)`` ranges: how the store records the rows streamed into an array."""
    out: list[list[int]] = []
    for r in sorted(set(int(r) for r in rows)):
        if out and out[-1][1] == r:
            out[-1][1] = r + 1
        else:
            out.append([r, r + 1])
    return out
