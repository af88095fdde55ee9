"""Image files of RGB-D datasets: colour, depth and label images, decoded to semrecon's conventions.

* colour: (H, W, 3) uint8 RGB (OpenCV decodes BGR; converted here, once). A 4-channel image loses
  its alpha channel; a grey, 2-channel or 16-bit image is an error, never silently expanded.
* depth: (H, W) float32 metres, 0 = invalid. Raw values are divided by ``depth_scale`` (units per
  metre: 1000 for millimetres, 5000 for TUM, 6553.5 for the NICE-SLAM Replica renders); raw 0,
  the dataset's ``invalid_values`` (7-Scenes writes 65535), NaN, inf and negative values become 0.
  16-bit PNG and 16-bit PGM (big-endian per the Netpbm spec, as 3RScan writes it) are read
  exactly; single-channel float32 images (TIFF/EXR) are accepted and scaled the same way.
* labels / instances: single-channel 8- or 16-bit integer images, returned unchanged as integers.

Every reader takes either a path or the encoded bytes (``decode_*``, for ``.sens`` frames and zip
members) and raises ``FileNotFoundError`` / ``ValueError`` naming the file and what is wrong.
EXIF orientation tags are ignored: dataset intrinsics refer to the pixels as stored.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterable

import cv2
import numpy as np

__all__ = [
    "read_bytes",
    "read_color",
    "read_depth",
    "read_label_image",
    "decode_color",
    "decode_depth",
    "decode_label_image",
    "depth_to_metres",
]


def read_bytes(path: str | Path, what: str = "file") -> bytes:
    """The bytes of ``path``; ``FileNotFoundError`` / ``ValueError`` (empty file) name it."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: {what} not found")
    data = path.read_bytes()
    if not data:
        raise ValueError(f"{path}: {what} is empty (0 bytes)")
    return data


def _decode(data: bytes, where: str) -> np.ndarray:
    buf = np.frombuffer(data, dtype=np.uint8)
    img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED) if buf.size else None
    if img is None:
        raise ValueError(f"{where}: cannot decode image (corrupt or not an image file)")
    return img


def decode_color(data: bytes, where: str = "<bytes>") -> np.ndarray:
    """(H, W, 3) uint8 RGB of an encoded image (JPEG, PNG, ...)."""
    img = _decode(data, where)
    if img.dtype != np.uint8:
        raise ValueError(f"{where}: colour image has dtype {img.dtype}, expected 8-bit (uint8)")
    channels = 1 if img.ndim == 2 else img.shape[2]
    if channels == 3:
        return np.ascontiguousarray(img[:, :, ::-1])
    if channels == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    raise ValueError(f"{where}: colour image has {channels} channel(s), expected 3 (RGB)")


def read_color(path: str | Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB of a colour image file."""
    return decode_color(read_bytes(path, "colour image"), str(path))


def depth_to_metres(
    raw: np.ndarray, depth_scale: float, invalid_values: Iterable[float] = (), where: str = "<array>"
) -> np.ndarray:
    """float32 metres (0 = invalid) of a raw single-channel depth array (see module docstring)."""
    if not (np.isfinite(depth_scale) and depth_scale > 0):
        raise ValueError(f"{where}: depth_scale must be a positive number, got {depth_scale}")
    if raw.ndim != 2:
        channels = raw.shape[2] if raw.ndim == 3 else raw.ndim
        raise ValueError(f"{where}: depth image has {channels} channels, expected 1")
    if raw.dtype == np.uint8:
        raise ValueError(f"{where}: depth image is 8-bit, expected 16-bit (uint16) depth")
    if raw.dtype not in (np.uint16, np.float32, np.float64):
        raise ValueError(f"{where}: depth image has dtype {raw.dtype}, expected uint16 (or float32)")
    invalid = raw == 0
    for v in invalid_values:
        invalid |= raw == v
    with np.errstate(invalid="ignore"):
        depth = raw.astype(np.float64) / float(depth_scale)
        invalid |= ~np.isfinite(depth) | (depth < 0)
    depth[invalid] = 0.0
    return depth.astype(np.float32)


def decode_depth(
    data: bytes, depth_scale: float, invalid_values: Iterable[float] = (), where: str = "<bytes>"
) -> np.ndarray:
    """float32 metres of an encoded depth image (16-bit PNG / PGM, float TIFF)."""
    return depth_to_metres(_decode(data, where), depth_scale, invalid_values, where)


def read_depth(path: str | Path, depth_scale: float, invalid_values: Iterable[float] = ()) -> np.ndarray:
    """float32 metres (0 = invalid) of a depth image file; raw values / ``depth_scale``."""
    return decode_depth(read_bytes(path, "depth image"), depth_scale, invalid_values, str(path))


def decode_label_image(data: bytes, where: str = "<bytes>") -> np.ndarray:
    """(H, W) integer ids of an encoded single-channel 8- or 16-bit label / instance image."""
    img = _decode(data, where)
    if img.ndim != 2:
        raise ValueError(f"{where}: label image has {img.shape[2]} channels, expected 1")
    if img.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"{where}: label image has dtype {img.dtype}, expected uint8 or uint16")
    return img


def read_label_image(path: str | Path) -> np.ndarray:
    """(H, W) integer ids (uint8 or uint16, as stored) of a label or instance image file."""
    return decode_label_image(read_bytes(path, "label image"), str(path))
