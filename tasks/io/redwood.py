"""Redwood / Open3D RGB-D folders (Augmented ICL-NUIM, Redwood indoor scenes, Open3D's test data).

Layout (``root/scene`` or ``root``): colour images in ``image/`` (or ``color/``, ``rgb/``), 16-bit
depth in ``depth/`` (millimetres, ``depth_scale`` 1000, 0 = invalid). Frames are paired by
``rgbd.match`` when present (one ``depth/x.png color/x.jpg`` pair per line, either order),
otherwise by sorted file order (the two folders must then hold the same number of images).

* poses (optional): a Redwood ``.log`` of camera-to-world poses, one per frame in frame order.
  Found automatically only under ground-truth names: ``trajectory.log``, ``groundtruth.log``,
  ``*-traj.txt`` / ``*-traj.log`` (the Augmented ICL-NUIM release). Other logs are estimates or
  relative odometry (``odometry.log``, ``open3d_estimated_trajectory.log``) and are read only when
  passed as ``trajectory=``. Without one, ``Frame.pose`` is None and ``has_poses`` False.
* camera (optional): an Open3D ``PinholeCameraIntrinsic`` JSON (``width``, ``height``,
  ``intrinsic_matrix`` as 9 numbers in column-major order), ``camera_primesense.json`` or any
  JSON in the folder with an ``intrinsic_matrix``, or ``camera=``. Default: PrimeSense
  fx = fy = 525, cx = 319.5, cy = 239.5 with the size of the first frame. Colour and depth
  are registered (``depth_to_color`` None); a colour image of another size than the depth is
  taken as the same view resampled (``PinholeCamera.scaled``).
* no timestamps: frame i gets i / 30 s.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import numpy as np

from tasks.geometry.camera import PinholeCamera
from tasks.io import _common as C
from tasks.io.images import read_color, read_depth
from tasks.io.trajectory import read_redwood_log
from tasks.geometry.sequence import Frame, RGBDSequence

PRIMESENSE = (640, 480, 525.0, 525.0, 319.5, 239.5)
COLOR_DIRS = ("image", "color", "rgb")
_IMAGE_EXT = (".png", ".jpg", ".jpeg")


def read_open3d_intrinsics(path: str | Path) -> PinholeCamera:
    """The camera of an Open3D intrinsic JSON (``intrinsic_matrix`` column-major, as Open3D writes)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: camera JSON not found")
    try:
        d = json.loads(path.read_text())
        K = np.asarray(d["intrinsic_matrix"], dtype=np.float64).reshape(3, 3).T
        return PinholeCamera.from_K(K, int(d["width"]), int(d["height"]))
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{path}: not an Open3D intrinsic JSON with width, height, intrinsic_matrix[9] ({e})") from None


def _find_camera_json(d: Path) -> Optional[Path]:
    if (d / "camera_primesense.json").is_file():
        return d / "camera_primesense.json"
    for p in sorted(d.glob("*.json")):
        try:
            if "intrinsic_matrix" in json.loads(p.read_text()):
                return p
        except (json.JSONDecodeError, UnicodeDecodeError, OSError):
            continue
    return None


def _find_trajectory(d: Path) -> Optional[Path]:
    for pattern in ("trajectory.log", "groundtruth.log", "*-traj.txt", "*-traj.log"):
        hits = sorted(d.glob(pattern))
        if hits:
            return hits[0]
    return None


def _images(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.suffix.lower() in _IMAGE_EXT) if folder.is_dir() else []


def _pairs(d: Path) -> list[tuple[str, str]]:
    """[(colour file, depth file)] relative to ``d``."""
    if (d / "rgbd.match").is_file():
        out = []
        for lineno, line in enumerate((d / "rgbd.match").read_text().splitlines(), start=1):
            tok = line.split()
            if not tok:
                continue
            if len(tok) < 2:
                raise ValueError(f"{d / 'rgbd.match'}:{lineno}: expected two image paths, got {line!r}")
            a, b = tok[-2], tok[-1]
            out.append((b, a) if "depth" in a.lower() else (a, b))
        return out
    color_dir = next((d / c for c in COLOR_DIRS if (d / c).is_dir()), None)
    if color_dir is None or not (d / "depth").is_dir():
        raise FileNotFoundError(f"redwood: {d} needs depth/ and one of {', '.join(c + '/' for c in COLOR_DIRS)}")
    colors, depths = _images(color_dir), _images(d / "depth")
    if len(colors) != len(depths):
        raise ValueError(f"redwood: {color_dir} has {len(colors)} images but {d / 'depth'} has {len(depths)}; "
                         "pair them with an rgbd.match file")  # fmt: skip
    return [(f"{color_dir.name}/{c}", f"depth/{z}") for c, z in zip(colors, depths)]


def open_redwood(
    root: str | Path,
    scene: Optional[str] = None,
    *,
    trajectory: Optional[str | Path] = None,
    camera: Optional[str | Path] = None,
    depth_scale: Optional[float] = None,
    intrinsics: Optional[dict] = None,
    max_depth: Optional[float] = None,
    stride: int = 1,
    max_frames: Optional[int] = None,
) -> RGBDSequence:
    """A Redwood / Open3D RGB-D folder as an ``RGBDSequence`` (see module docstring)."""
    C.check_common_options("redwood", depth_scale, intrinsics, max_depth, stride, max_frames)
    root = Path(root)
    d = C.scene_path("redwood", root, scene)
    if not d.is_dir():
        raise FileNotFoundError(f"redwood: folder {d} not found")
    name = scene or d.name
    pairs = _pairs(d)
    if not pairs:
        raise C.empty_sequence_error("redwood", str(d))
    scale = depth_scale or 1000.0
    traj_p = Path(trajectory) if trajectory is not None else _find_trajectory(d)
    poses = read_redwood_log(traj_p) if traj_p is not None else None
    if poses is not None and len(poses) != len(pairs):
        raise ValueError(f"{traj_p}: {len(poses)} poses for {len(pairs)} frames in {d}")
    cam_p = Path(camera) if camera is not None else _find_camera_json(d)
    try:
        color0, depth0 = read_color(d / pairs[0][0]), read_depth(d / pairs[0][1], scale)
    except (FileNotFoundError, ValueError) as e:
        raise type(e)(f"redwood/{name} frame 0: {e}") from e
    if cam_p is not None:
        cam = read_open3d_intrinsics(cam_p)
    else:
        cam = PinholeCamera(depth0.shape[1], depth0.shape[0], *PRIMESENSE[2:])
    color_cam = PinholeCamera(color0.shape[1], color0.shape[0], cam.fx, cam.fy, cam.cx, cam.cy)
    if (color_cam.width, color_cam.height) != (cam.width, cam.height):
        color_cam = cam.scaled(color_cam.width, color_cam.height)  # same lens, resampled image
    color_cam, depth_cam = C.override_cameras(color_cam, cam, intrinsics)

    def load_raw(k: int) -> Frame:
        c, z = pairs[k]
        pose = poses[k] if poses is not None else None
        return Frame(k, 0.0, read_color(d / c), read_depth(d / z, scale), pose, source=f"{d / c} + {z}")

    return C.make_sequence(
        dataset="redwood", name=name, source=str(d), color_camera=color_cam, depth_camera=depth_cam,
        timestamps=np.arange(len(pairs)) / C.DEFAULT_FPS, load_raw=load_raw, stride=stride,
        max_frames=max_frames, max_depth=max_depth, has_poses=poses is not None,
    )  # fmt: skip


def list_redwood_scenes(root: str | Path, split: Optional[str] = None) -> list[str]:
    """Sub-folders of ``root`` holding a ``depth/`` folder. Redwood has no splits."""
    if split is not None:
        raise ValueError(f"redwood has no splits (got split={split!r})")
    return sorted(p.name for p in Path(root).iterdir() if (p / "depth").is_dir())
