"""What the store's per-chunk CRC-32C checksums cost: writing a run's artifacts again with and
without the codec (alternating, CPU time, best and median of 7), and checking them when cached.

Run from the repository root on a store a run has filled, e.g.
    .venv/bin/semrecon run runner.orchestrator=none dataset.num_frames=60 paths.store=/tmp/crc/store
    .venv/bin/python benchmarks/store_checksums.py /tmp/crc/store
"""

from __future__ import annotations

import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import flows.store as S  # noqa: E402
from flows.store import ArtifactStore  # noqa: E402
from flows.store_integrity import damaged_chunks, verify_store  # noqa: E402


def read_all(store: ArtifactStore) -> list:
    out = []
    for r in store.list():
        g = store.open(r)
        out.append((r, {n: a[...] for n, a in g.arrays()}, dict(g.attrs["rows"]) if "rows" in g.attrs else {}))
    return out


def write_all(root: str, arts: list) -> None:
    st = ArtifactStore(root)
    for r, arrays, rows in arts:
        with st.writer(r.dataset, r.scene, r.step, r.key) as w:
            for n, a in arrays.items():
                if n in rows:  # streamed as the step streams it, one chunk per row
                    w.create(n, a.shape, a.dtype)
                    for s0, s1 in rows[n]:
                        for i in range(s0, s1):
                            w.append(n, i, a[i])
                else:
                    w.put(n, a)


def main() -> None:
    if len(sys.argv) != 2:
        raise SystemExit(__doc__)
    arts = read_all(ArtifactStore(sys.argv[1]))
    mb = sum(a.nbytes for _, d, _ in arts for a in d.values()) / 1e6
    cpu = {True: [], False: []}
    for _ in range(7):
        for crc in (True, False):
            S.CHUNK_CHECKSUMS = crc
            root = tempfile.mkdtemp(prefix="semrecon-crc-")
            t = time.process_time()
            write_all(root, arts)
            cpu[crc].append(time.process_time() - t)
            shutil.rmtree(root)
    print(f"{len(arts)} artifacts, {mb:.0f} MB decoded")
    for crc in (True, False):
        print(f"  crc32c={crc}: writing best {min(cpu[crc]):.2f} s CPU, median {statistics.median(cpu[crc]):.2f} s")
    S.CHUNK_CHECKSUMS = True
    store = ArtifactStore(sys.argv[1])
    refs = store.list()
    t = time.perf_counter()
    problems = sum(len(damaged_chunks(store, r)) for r in refs)
    print(f"  the cached-artifact check of all {len(refs)}: {time.perf_counter() - t:.2f} s ({problems} problems)")
    t = time.perf_counter()
    statuses = sorted({f.status for f in verify_store(store)})
    print(f"  semrecon store verify: {time.perf_counter() - t:.2f} s ({statuses})")


if __name__ == "__main__":
    main()
