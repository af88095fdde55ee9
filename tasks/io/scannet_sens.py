"""ScanNet's raw ``.sens`` stream (the layout of ScanNet's ``SensReader/python/SensorData.py`` and
``sensorData.h``), read without exporting it.

``<scene>.sens`` (ScanNet's SensorData layout, version 4, little-endian): header = version
uint32, sensor name (uint64 length + bytes), intrinsic_color, extrinsic_color, intrinsic_depth,
extrinsic_depth (4x4 float32 each), colour / depth compression (int32: colour -1 unknown,
0 raw, 1 png, 2 jpeg; depth 0 raw_ushort, 1 zlib_ushort, 2 occi_ushort), colour w, h, depth
w, h (uint32), depth_shift (float32), frame count (uint64); then per frame camera_to_world
(16 float32), colour and depth timestamps (uint64, microseconds), colour and depth byte sizes
(uint64) and the two payloads. Opening indexes the frame offsets by seeking over the per-frame
headers once; ``seq[i]`` then reads and decodes frame i only. Timestamps are the depth stamps
(s), or N / 30 when the file has none. A file shorter than its headers say raises ``ValueError``
naming the file and the frame where it ends. (IMU frames after the RGB-D frames are ignored.)
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tasks.io._common import nan_pose
from tasks.io.images import decode_color

COLOR_COMPRESSION = {-1: "unknown", 0: "raw", 1: "png", 2: "jpeg"}
DEPTH_COMPRESSION = {-1: "unknown", 0: "raw_ushort", 1: "zlib_ushort", 2: "occi_ushort"}
_SENS_FRAME_HEADER = struct.Struct("<16f4Q")  # camera_to_world, ts colour, ts depth, sizes


@dataclass(frozen=True)
class SensIndex:
    """Header and frame index of a ``.sens`` file (matrices float64, as stored in float32)."""

    path: Path
    version: int
    sensor_name: str
    intrinsic_color: np.ndarray
    extrinsic_color: np.ndarray
    intrinsic_depth: np.ndarray
    extrinsic_depth: np.ndarray
    color_compression: str
    depth_compression: str
    color_size: tuple  # (width, height)
    depth_size: tuple
    depth_shift: float
    offsets: np.ndarray  # byte offset of each frame's colour payload
    color_bytes: np.ndarray
    depth_bytes: np.ndarray
    poses: np.ndarray  # (N, 4, 4) camera-to-world, NaN where ScanNet wrote -inf
    timestamps_color: np.ndarray  # (N,) uint64, typically microseconds
    timestamps_depth: np.ndarray


def read_sens_index(path: str | Path) -> SensIndex:
    """Parse the header of a ``.sens`` file and index its frames (payloads are not read)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: .sens file not found")
    size = path.stat().st_size
    with open(path, "rb") as f:

        def take(n: int, what: str) -> bytes:
            b = f.read(n)
            if len(b) != n:
                raise ValueError(f"{path}: truncated in the header ({what}); file has {size} bytes")
            return b

        (version,) = struct.unpack("<I", take(4, "version"))
        if version != 4:
            raise ValueError(f"{path}: .sens version {version}, expected 4")
        (n_name,) = struct.unpack("<Q", take(8, "sensor name length"))
        if n_name > 4096:
            raise ValueError(f"{path}: sensor name length {n_name} is implausible (not a .sens file?)")
        name = take(n_name, "sensor name").decode("utf-8", errors="replace")
        mats = [np.frombuffer(take(64, "calibration"), "<f4").reshape(4, 4).astype(np.float64) for _ in range(4)]
        c_comp, d_comp = struct.unpack("<ii", take(8, "compression types"))
        cw, ch, dw, dh = struct.unpack("<4I", take(16, "image sizes"))
        (shift,) = struct.unpack("<f", take(4, "depth shift"))
        (n_frames,) = struct.unpack("<Q", take(8, "frame count"))
        offsets, cbytes, dbytes, poses, tsc, tsd = [], [], [], [], [], []
        pos = f.tell()
        for i in range(n_frames):
            f.seek(pos)
            hdr = f.read(_SENS_FRAME_HEADER.size)
            if len(hdr) != _SENS_FRAME_HEADER.size:
                raise ValueError(f"{path}: truncated at frame {i} of {n_frames} (frame header missing at byte {pos}, file has {size} bytes)")
            vals = _SENS_FRAME_HEADER.unpack(hdr)
            cs, ds = vals[18], vals[19]
            pos += _SENS_FRAME_HEADER.size
            if pos + cs + ds > size:
                raise ValueError(f"{path}: truncated at frame {i} of {n_frames} (frame data ends at byte {pos + cs + ds}, file has {size} bytes)")
            T = np.asarray(vals[:16], dtype=np.float64).reshape(4, 4)
            poses.append(T if np.all(np.isfinite(T)) else nan_pose())
            offsets.append(pos)
            cbytes.append(cs)
            dbytes.append(ds)
            tsc.append(vals[16])
            tsd.append(vals[17])
            pos += cs + ds
    return SensIndex(
        path, version, name, mats[0], mats[1], mats[2], mats[3],
        COLOR_COMPRESSION.get(c_comp, f"invalid({c_comp})"), DEPTH_COMPRESSION.get(d_comp, f"invalid({d_comp})"),
        (cw, ch), (dw, dh), float(shift), np.asarray(offsets, np.int64), np.asarray(cbytes, np.int64),
        np.asarray(dbytes, np.int64), np.asarray(poses).reshape(-1, 4, 4), np.asarray(tsc, np.uint64),
        np.asarray(tsd, np.uint64),
    )  # fmt: skip


def read_sens_frame(index: SensIndex, i: int) -> tuple[np.ndarray, np.ndarray]:
    """(colour RGB uint8, raw depth uint16) of frame ``i`` of an indexed ``.sens`` file."""
    where = f"{index.path} frame {i}"
    with open(index.path, "rb") as f:
        f.seek(int(index.offsets[i]))
        cdata = f.read(int(index.color_bytes[i]))
        ddata = f.read(int(index.depth_bytes[i]))
    (cw, ch), (dw, dh) = index.color_size, index.depth_size
    if index.color_compression in ("jpeg", "png"):
        color = decode_color(cdata, f"{where} (colour)")
    elif index.color_compression == "raw" and len(cdata) == cw * ch * 3:
        color = np.frombuffer(cdata, np.uint8).reshape(ch, cw, 3).copy()
    else:
        raise ValueError(f"{where}: cannot decode colour ({index.color_compression}, {len(cdata)} bytes)")
    if index.depth_compression == "zlib_ushort":
        try:
            ddata = zlib.decompress(ddata)
        except zlib.error as e:
            raise ValueError(f"{where}: depth is not valid zlib data ({e})") from None
    elif index.depth_compression != "raw_ushort":
        raise ValueError(f"{where}: unsupported depth compression {index.depth_compression!r}")
    if len(ddata) != dw * dh * 2:
        raise ValueError(f"{where}: depth has {len(ddata)} bytes, expected {dw}x{dh} uint16 = {dw * dh * 2}")
    return color, np.frombuffer(ddata, "<u2").reshape(dh, dw)
