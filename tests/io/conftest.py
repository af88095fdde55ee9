"""Writers of tiny dataset files in the official formats, shared by the reader tests (``write``)."""

from __future__ import annotations

import struct
import types
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

# A few exact values every test can check against: depth rows in raw units, colours in RGB.
W, H = 8, 6


def png(path: Path, img: np.ndarray) -> Path:
    """Write ``img`` losslessly (uint8 RGB is converted to OpenCV's BGR; uint16 single channel kept)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if img.ndim == 3:
        img = img[:, :, ::-1]
    assert cv2.imwrite(str(path), img), path
    return path


def jpg(path: Path, rgb: np.ndarray, quality: int = 100) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, quality]), path
    return path


def pgm16(path: Path, img: np.ndarray) -> Path:
    """A binary 16-bit PGM (P5, maxval 65535, big-endian samples per the Netpbm spec), as 3RScan."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = img.shape
    path.write_bytes(f"P5\n{w} {h}\n65535\n".encode() + img.astype(">u2").tobytes())
    return path


def matrix_txt(path: Path, M: np.ndarray) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(" ".join(f"{v:f}" if np.isfinite(v) else str(v) for v in row) for row in M) + "\n")
    return path


def ply(path: Path, vertex: dict, faces=None, fmt: str = "binary_little_endian") -> Path:
    """A PLY with vertex properties ``{name: (ply type, values)}`` in order and triangle ``faces``."""
    types_ = {"float": "f4", "uchar": "u1", "ushort": "u2", "int": "i4", "uint": "u4", "double": "f8"}
    n = len(next(iter(vertex.values()))[1])
    faces = np.zeros((0, 3), np.int32) if faces is None else np.asarray(faces, np.int32)
    head = [f"ply", f"format {fmt} 1.0", "comment written by semrecon tests", f"element vertex {n}"]
    head += [f"property {t} {name}" for name, (t, _) in vertex.items()]
    head += [f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header"]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if fmt == "ascii":
        rows = [" ".join(str(vals[i]) for _, vals in vertex.values()) for i in range(n)]
        rows += [f"3 {a} {b} {c}" for a, b, c in faces]
        path.write_text("\n".join(head + rows) + "\n")
        return path
    end = "<" if fmt == "binary_little_endian" else ">"
    vdt = np.dtype([(name, end + types_[t]) for name, (t, _) in vertex.items()])
    va = np.zeros(n, vdt)
    for name, (_, vals) in vertex.items():
        va[name] = vals
    fdt = np.dtype([("n", "u1"), ("i", end + "i4", (3,))])
    fa = np.zeros(len(faces), fdt)
    fa["n"], fa["i"] = 3, faces
    path.write_bytes(("\n".join(head) + "\n").encode() + va.tobytes() + fa.tobytes())
    return path


def sens(path: Path, colors, depths, poses, *, K_color, K_depth, E_color=None, E_depth=None,
         depth_shift=1000.0, timestamps=None, sensor="StructureSensor", truncate_to=None) -> Path:
    """A ``.sens`` file laid out as ScanNet's SensorData.py reads it (version 4, jpeg + zlib_ushort)."""
    E_color = np.eye(4) if E_color is None else E_color
    E_depth = np.eye(4) if E_depth is None else E_depth
    ch, cw = colors[0].shape[:2]
    dh, dw = depths[0].shape
    out = [struct.pack("<I", 4), struct.pack("<Q", len(sensor)), sensor.encode()]
    out += [np.asarray(M, "<f4").tobytes() for M in (K_color, E_color, K_depth, E_depth)]
    out += [struct.pack("<ii", 2, 1), struct.pack("<4I", cw, ch, dw, dh), struct.pack("<f", depth_shift)]
    out.append(struct.pack("<Q", len(colors)))
    for i, (c, d, T) in enumerate(zip(colors, depths, poses)):
        ok, jpeg = cv2.imencode(".jpg", c[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 100])
        zd = zlib.compress(np.asarray(d, "<u2").tobytes())
        ts = timestamps[i] if timestamps is not None else 0
        out += [np.asarray(T, "<f4").tobytes(), struct.pack("<QQQQ", ts, ts, len(jpeg), len(zd)), jpeg.tobytes(), zd]
    out.append(struct.pack("<Q", 0))  # IMU frame count, as SensorData writes after the frames
    data = b"".join(out)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data[:truncate_to] if truncate_to else data)
    return path


def pose(tx: float = 0.0, ty: float = 0.0, tz: float = 0.0, yaw_deg: float = 0.0) -> np.ndarray:
    """A camera-to-world pose: rotation about z by ``yaw_deg``, then translation."""
    a = np.deg2rad(yaw_deg)
    T = np.eye(4)
    T[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    T[:3, 3] = tx, ty, tz
    return T


def solid(rgb, w: int = W, h: int = H) -> np.ndarray:
    return np.tile(np.asarray(rgb, np.uint8), (h, w, 1))


def ramp(start: int, w: int = W, h: int = H, step: int = 1) -> np.ndarray:
    """uint16 depth ``start + step * (v * w + u)``: every pixel distinct, so flips and shifts show."""
    return (start + step * np.arange(w * h).reshape(h, w)).astype(np.uint16)


@pytest.fixture
def write():
    """The writers above as one namespace: ``write.png(path, img)``, ``write.sens(...)``, ..."""
    return types.SimpleNamespace(
        png=png, jpg=jpg, pgm16=pgm16, matrix_txt=matrix_txt, ply=ply, sens=sens, pose=pose,
        solid=solid, ramp=ramp, W=W, H=H,
    )  # fmt: skip


REAL_DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"


@pytest.fixture
def real_data() -> Path:
    """``../shared/data`` relative to the repository root; tests using it skip when it is absent."""
    return REAL_DATA
