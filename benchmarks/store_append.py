"""What the store's append path costs per frame of the synthetic room: the content digest alone,
and a streamed frames artifact (colour, depth, labels, instances) written with each zstd level,
with and without the chunks' CRC-32C (CPU seconds of this process, best of 2; bytes on disk).

    .venv/bin/python benchmarks/store_append.py [--frames 10] [--levels 0 1 -1 3]

Level 0 is zstd's default (3). The digest hashes the decoded arrays, so the level changes the
chunk files' bytes and size, never a digest or a cache key; any level decodes with the same codec.
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import tempfile

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import flows.store as S  # noqa: E402
from flows.store_digest import ContentDigest  # noqa: E402

STREAMS = {"color": np.uint8, "depth": np.float32, "labels": np.uint16, "instances": np.int32}


def _cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def write(frames, level: int, crc: bool, reps: int = 2) -> tuple[float, float, str]:
    """(CPU s per frame, bytes per frame, digest) of the frames streamed into a fresh store."""
    from zarr.codecs import Crc32cCodec, ZstdCodec

    saved = S.chunk_compressors
    S.chunk_compressors = lambda: (ZstdCodec(level=level, checksum=False), *((Crc32cCodec(),) if crc else ()))
    best, size, digest = float("inf"), 0, ""
    try:
        for _ in range(reps):
            with tempfile.TemporaryDirectory(prefix="store_append_") as root:
                store = S.ArtifactStore(root)
                c0 = _cpu()
                with store.writer("synthetic", "room0000", "frames", "bench") as w:
                    for name, dtype in STREAMS.items():
                        w.create(name, (len(frames), *getattr(frames[0], name).shape), dtype)
                    for i, f in enumerate(frames):
                        for name in STREAMS:
                            w.append(name, i, getattr(f, name))
                best = min(best, _cpu() - c0)
                size = sum(os.path.getsize(os.path.join(d, x)) for d, _, fs in os.walk(root) for x in fs)
                digest = w.ref.digest
    finally:
        S.chunk_compressors = saved
    return best / len(frames), size / len(frames), digest


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=10, help="frames of the 150-frame demo room, evenly spaced")
    ap.add_argument("--levels", type=int, nargs="+", default=[0, 1, -1, 3])
    a = ap.parse_args()
    from tasks.synthetic import SyntheticConfig, open_synthetic_sequence

    seq = open_synthetic_sequence(SyntheticConfig(num_frames=150))
    frames = [seq.load_frame(int(i)) for i in np.linspace(0, 149, a.frames)]
    print(f"{a.frames} frames at 640x480; {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f}")
    c0 = _cpu()
    for _ in range(3):
        d = ContentDigest()
        for i, f in enumerate(frames):
            for name in STREAMS:
                d.update(f"{name}[{i}]", getattr(f, name))
    print(f"content digest alone: {(_cpu() - c0) / 3 / len(frames) * 1e3:.1f} ms CPU per frame")
    print("| zstd level | CRC-32C | CPU ms / frame | MB / frame | digest |\n|---|---|---|---|---|")
    for level in a.levels:
        for crc in (True, False) if level == a.levels[0] else (True,):
            cpu, size, digest = write(frames, level, crc)
            print(f"| {level} | {'yes' if crc else 'no'} | {cpu * 1e3:.1f} | {size / 1e6:.3f} | {digest[:12]} |")
    print(f"load average after: {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
