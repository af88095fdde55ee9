"""Plumbing shared by the dataset readers: the common options, frame selection, camera overrides and
the per-frame checks, so each reader only says how its layout maps to frames.

Common options (every reader accepts them; ``None`` = the format's own value):

* ``depth_scale``: raw depth units per metre.
* ``intrinsics``: ``{"fx", "fy", "cx", "cy"}`` replaces the depth camera's intrinsics, and the
  colour camera's too when colour and depth images have the same size; ``{"depth": {...},
  "color": {...}}`` sets the two cameras separately (a partial dict keeps the other values).
* ``max_depth``: metres; farther depth pixels become invalid (0).
* ``stride``: take every n-th frame; ``max_frames``: keep at most this many (after the stride).
  Frames are renumbered 0..k-1; ``Frame.source`` keeps the dataset's own frame name.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from tasks.geometry.camera import PinholeCamera
from tasks.geometry.sequence import Frame, RGBDSequence, SceneGroundTruth, empty_sequence_error

DEFAULT_FPS = 30.0  # timestamps of formats without any: frame number / 30 Hz
_INTRINSIC_KEYS = ("fx", "fy", "cx", "cy")


def check_common_options(dataset: str, depth_scale, intrinsics, max_depth, stride, max_frames) -> None:
    """Raise ``ValueError`` / ``TypeError`` naming the option that is out of range or malformed."""
    if depth_scale is not None and not (np.isfinite(depth_scale) and depth_scale > 0):
        raise ValueError(f"{dataset}: depth_scale must be a positive number, got {depth_scale!r}")
    if max_depth is not None and not (max_depth > 0):
        raise ValueError(f"{dataset}: max_depth must be a positive number of metres, got {max_depth!r}")
    if isinstance(stride, bool) or not isinstance(stride, (int, np.integer)) or stride < 1:
        raise ValueError(f"{dataset}: stride must be an integer >= 1, got {stride!r}")
    if max_frames is not None and (
        isinstance(max_frames, bool) or not isinstance(max_frames, (int, np.integer)) or max_frames < 1
    ):
        raise ValueError(f"{dataset}: max_frames must be an integer >= 1 or None, got {max_frames!r}")
    if intrinsics is not None:
        if not isinstance(intrinsics, dict):
            raise TypeError(f"{dataset}: intrinsics must be a dict with keys fx, fy, cx, cy, got {intrinsics!r}")
        nested = {"color", "depth"} & set(intrinsics)
        parts = [intrinsics[k] for k in sorted(nested)] if nested else [intrinsics]
        if nested and set(intrinsics) - nested:
            raise TypeError(f"{dataset}: intrinsics mixes 'color'/'depth' with flat keys {sorted(set(intrinsics) - nested)}")
        for sub, part in zip(sorted(nested) or [None], parts):
            unknown = set(part) - set(_INTRINSIC_KEYS) if isinstance(part, dict) else {"<not a dict>"}
            if unknown:
                raise TypeError(f"{dataset}: unknown intrinsics key(s) {sorted(unknown)}; expected fx, fy, cx, cy")
            for key, value in part.items():
                _check_intrinsic(dataset, "dataset.intrinsics." + (f"{sub}." if sub else "") + key, value)


def _check_intrinsic(dataset: str, option: str, value) -> None:
    """Each intrinsics value is a finite number of pixels, focal lengths positive: ``fx: 0`` would
    otherwise surface as a camera error that names no option."""
    number = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
    if not number or not np.isfinite(value):
        raise ValueError(f"{dataset}: {option} must be a number of pixels, got {value!r}")
    if option.rsplit(".", 1)[-1] in ("fx", "fy") and not value > 0:
        raise ValueError(f"{dataset}: {option} must be a positive focal length in pixels, got {value!r}")


def scene_path(dataset: str, root: Path, scene: Optional[str]) -> Path:
    """``root / scene`` (``root`` for no scene); ``ValueError`` naming ``dataset.scene`` for a scene
    that is not a relative path below ``root``: the scene name also names the run's artifacts, and
    ``../..`` must reach neither other folders' files nor the places outside the store."""
    if scene is None or scene == "":
        return Path(root)
    text = str(scene)
    parts = text.replace("\\", "/").split("/")
    if Path(text).is_absolute() or any(p in ("", ".", "..") for p in parts):
        raise ValueError(f"{dataset}: dataset.scene={text!r} must name a folder under dataset.root "
                         "(a relative path, no '..', '.' or empty parts)")
    return Path(root) / text


def _replace(cam: PinholeCamera, values: dict) -> PinholeCamera:
    return dataclasses.replace(cam, **{k: float(values[k]) for k in _INTRINSIC_KEYS if k in values})


def override_cameras(
    color: PinholeCamera, depth: PinholeCamera, intrinsics: Optional[dict]
) -> tuple[PinholeCamera, PinholeCamera]:
    """The (colour, depth) cameras with the ``intrinsics`` option applied (see module docstring)."""
    if not intrinsics:
        return color, depth
    if "color" in intrinsics or "depth" in intrinsics:
        return _replace(color, intrinsics.get("color", {})), _replace(depth, intrinsics.get("depth", {}))
    same_size = (color.width, color.height) == (depth.width, depth.height)
    return (_replace(color, intrinsics) if same_size else color), _replace(depth, intrinsics)


def check_principal_point(cam: PinholeCamera, what: str) -> None:
    """``ValueError`` when the principal point lies outside the image: intrinsics of another size."""
    if not (-0.5 <= cam.cx <= cam.width - 0.5 and -0.5 <= cam.cy <= cam.height - 0.5):
        raise ValueError(
            f"{what}: principal point (cx={cam.cx:g}, cy={cam.cy:g}) lies outside the "
            f"{cam.width}x{cam.height} image: the intrinsics do not match the image size"
        )


def selected_indices(n: int, stride: int = 1, max_frames: Optional[int] = None) -> np.ndarray:
    idx = np.arange(0, n, int(stride), dtype=np.int64)
    return idx[:max_frames] if max_frames is not None else idx


def nan_pose() -> np.ndarray:
    """The pose of a frame the dataset marks invalid (ScanNet writes -inf): a 4x4 of NaN."""
    return np.full((4, 4), np.nan)


def make_sequence(
    *,
    dataset: str,
    name: str,
    source: str,
    color_camera: PinholeCamera,
    depth_camera: PinholeCamera,
    timestamps: np.ndarray,
    load_raw: Callable[[int], Frame],
    stride: int = 1,
    max_frames: Optional[int] = None,
    max_depth: Optional[float] = None,
    depth_to_color: Optional[np.ndarray] = None,
    has_poses: bool = False,
    has_labels: bool = False,
    load_ground_truth: Optional[Callable[[], Optional[SceneGroundTruth]]] = None,
    check_first: bool = True,
    attrs: Optional[dict] = None,
) -> RGBDSequence:
    """An ``RGBDSequence`` over the frames ``load_raw(i)`` (i = the dataset's i-th frame).

    Applies stride / max_frames, ``max_depth`` and the size checks (colour and labels against the
    colour camera, depth against the depth camera) to every frame, re-raising errors with the
    frame named. With ``check_first`` the first frame is loaded at open time, so a camera that does
    not fit the images fails at once rather than deep inside a pipeline.
    """
    timestamps = np.asarray(timestamps, dtype=np.float64)
    if len(timestamps) == 0:
        raise empty_sequence_error(dataset, source)
    for cam, what in ((color_camera, "colour camera"), (depth_camera, "depth camera")):
        check_principal_point(cam, f"{dataset}/{name}: {what}")
    idx = selected_indices(len(timestamps), stride, max_frames)
    tag = f"{dataset}/{name}"

    def load(i: int) -> Frame:
        k = int(idx[i])
        try:
            f = load_raw(k)
            color_camera.check_image(f.color, f"{f.source or tag}: colour")
            depth_camera.check_image(f.depth, f"{f.source or tag}: depth")
            for arr, what in ((f.labels, "labels"), (f.instances, "instances")):
                if arr is not None:
                    color_camera.check_image(arr, f"{f.source or tag}: {what} (must match the colour camera)")
        except (FileNotFoundError, ValueError) as e:
            raise type(e)(f"{tag} frame {k}: {e}") from e
        depth = f.depth
        if max_depth is not None:
            depth = np.where(depth > max_depth, np.float32(0), depth).astype(np.float32)
        return dataclasses.replace(f, index=i, timestamp=float(timestamps[k]), depth=depth)

    seq = RGBDSequence(
        dataset=dataset,
        name=name,
        color_camera=color_camera,
        depth_camera=depth_camera,
        timestamps=timestamps[idx],
        load_frame=load,
        depth_to_color=depth_to_color,
        has_poses=has_poses,
        has_labels=has_labels,
        load_ground_truth=load_ground_truth,
        source=source,
        attrs=dict(attrs or {}),
    )
    if check_first:
        load(0)
    return seq


def registered_or_none(T: Optional[np.ndarray], tol: float = 1e-6) -> Optional[np.ndarray]:
    """``None`` for an identity (registered) depth-to-colour extrinsic, else the matrix."""
    if T is None:
        return None
    T = np.asarray(T, dtype=np.float64)
    return None if np.allclose(T, np.eye(4), atol=tol) else T


class FileStore:
    """Files of one dataset folder, read from the folder itself or from a zip archive of it.

    ``read(name)`` returns the bytes of ``name`` (a path relative to the folder, '/'-separated);
    ``names()`` lists them; ``where(name)`` says where a file lives, for error messages. The zip
    is opened once, lazily, and members are found whatever folder prefix the archive adds.
    """

    def __init__(self, folder: Optional[Path] = None, zip_path: Optional[Path] = None):
        self.folder = Path(folder) if folder is not None else None
        self.zip_path = Path(zip_path) if zip_path is not None else None
        self._zip = None
        self._members: Optional[dict[str, str]] = None

    def exists(self) -> bool:
        return bool((self.folder and self.folder.is_dir()) or (self.zip_path and self.zip_path.is_file()))

    def _zipfile(self):
        if self._zip is None:
            import zipfile

            try:
                self._zip = zipfile.ZipFile(self.zip_path)
            except (zipfile.BadZipFile, OSError) as e:
                raise ValueError(f"{self.zip_path}: cannot open zip archive ({e})") from None
            # Map the last path components to members: archives add a top folder (or not).
            self._members = {}
            for m in self._zip.namelist():
                if not m.endswith("/"):
                    self._members.setdefault(m.rsplit("/", 1)[-1], m)
        return self._zip

    def names(self) -> list[str]:
        if self.folder is not None and self.folder.is_dir():
            return sorted(p.name for p in self.folder.iterdir() if p.is_file())
        if self.zip_path is not None and self.zip_path.is_file():
            self._zipfile()
            return sorted(self._members)
        return []

    def where(self, name: str) -> str:
        if self.folder is not None and self.folder.is_dir():
            return str(self.folder / name)
        return f"{self.zip_path}:{name}"

    def read(self, name: str, what: str = "file") -> bytes:
        from tasks.io.images import read_bytes

        if self.folder is not None and self.folder.is_dir():
            return read_bytes(self.folder / name, what)
        if self.zip_path is None or not self.zip_path.is_file():
            raise FileNotFoundError(f"{self.where(name)}: {what} not found (no folder or archive)")
        zf = self._zipfile()
        member = self._members.get(name)
        if member is None:
            raise FileNotFoundError(f"{self.where(name)}: {what} not found in the archive")
        data = zf.read(member)
        if not data:
            raise ValueError(f"{self.where(name)}: {what} is empty (0 bytes)")
        return data


def numeric_stem(name: str) -> Optional[int]:
    """The frame number of '12.jpg' / 'frame-000012.color.jpg' / 'depth000012.png', else None."""
    import re

    m = re.search(r"(\d+)", name.split(".", 1)[0] if "." in name else name)
    return int(m.group(1)) if m else None
