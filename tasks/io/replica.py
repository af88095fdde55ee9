"""Replica as rendered for NICE-SLAM: ``<root>/<scene>/results/frameNNNNNN.jpg``,
``depthNNNNNN.png`` (16-bit, ``scale`` = 6553.5 units per metre), ``<root>/<scene>/traj.txt`` (one
row of 16 numbers per frame: the row-major 4x4 camera-to-world, OpenCV axes x right, y down, z
forward, as NICE-SLAM reads it before its own OpenGL flip) and ``<root>/cam_params.json``
(``{"camera": {"w", "h", "fx", "fy", "cx", "cy", "scale"}}``; without it, NICE-SLAM's values for
these renders: 1200x680, fx = fy = 600, cx = 599.5, cy = 339.5, scale 6553.5).

Pixel centres: these renders put pixel centres at ``u + 0.5`` (DESIGN.md: on Replica that half
pixel alone moved the mean surface error from 0.6 mm to 1.7 mm). semrecon puts them at integer
``u`` (``tasks.geometry.camera``), so the reader subtracts ``pixel_center_offset`` (default 0.5) from the
file's cx and cy; pass ``pixel_center_offset=0`` to keep the published numbers. An ``intrinsics``
override is taken as already in semrecon's convention (no offset applied to it).
No timestamps: frame i gets i / 30 s.

Ground truth mesh: ``<root>/<scene>_mesh.ply`` beside the scene folder (NICE-SLAM's layout:
``Replica/room0/`` and ``Replica/room0_mesh.ply``), in the world frame of ``traj.txt``, read when
present (``seq.ground_truth()``; no labels, colours when the file has them). A mesh elsewhere:
``gt_mesh=`` of ``semrecon score``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import numpy as np

from tasks.geometry.camera import PinholeCamera, check_pose
from tasks.io import _common as C
from tasks.io.images import read_color, read_depth
from tasks.io.meshfiles import read_ply_mesh
from tasks.geometry.sequence import Frame, RGBDSequence, SceneGroundTruth

NICE_SLAM_CAMERA = {"w": 1200, "h": 680, "fx": 600.0, "fy": 600.0, "cx": 599.5, "cy": 339.5, "scale": 6553.5}


def read_replica_camera(path: str | Path) -> dict:
    """``{"w", "h", "fx", "fy", "cx", "cy", "scale"}`` of a NICE-SLAM ``cam_params.json``."""
    path = Path(path)
    try:
        cam = json.loads(path.read_text())["camera"]
        return {k: float(cam[k]) for k in ("w", "h", "fx", "fy", "cx", "cy", "scale")}
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: camera file not found") from None
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{path}: expected {{'camera': {{w, h, fx, fy, cx, cy, scale}}}} ({e!r})") from None


def read_replica_trajectory(path: str | Path) -> np.ndarray:
    """(N, 4, 4) camera-to-world poses of a ``traj.txt`` (16 numbers per row, row-major)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: trajectory not found")
    poses = []
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            vals = np.array([float(x) for x in line.split()])
        except ValueError:
            raise ValueError(f"{path}:{lineno}: not a number in {line[:60]!r}") from None
        if vals.size != 16:
            raise ValueError(f"{path}:{lineno}: expected 16 numbers (a 4x4 pose), got {vals.size}")
        T = vals.reshape(4, 4)
        poses.append(check_pose(T, f"{path}:{lineno}") if np.all(np.isfinite(T)) else C.nan_pose())
    return np.asarray(poses).reshape(-1, 4, 4)


def read_replica_ground_truth(path: str | Path) -> SceneGroundTruth:
    """The mesh of a NICE-SLAM ``<scene>_mesh.ply`` (vertices in metres, world frame; polygons
    fan-split into triangles) as unlabelled scene ground truth."""
    path = Path(path)
    verts, faces, colors, _ = read_ply_mesh(path)
    if len(faces) and (faces.min() < 0 or faces.max() >= len(verts)):
        raise ValueError(f"{path}: face index out of range (file has {len(verts)} vertices)")
    return SceneGroundTruth(verts, faces, vertex_colors=colors, source=str(path))


def replica_mesh_path(scene_dir: str | Path) -> Path:
    """Where NICE-SLAM's layout keeps a scene's mesh: ``<scene>_mesh.ply`` beside its folder."""
    scene_dir = Path(scene_dir).resolve()
    return scene_dir.parent / f"{scene_dir.name}_mesh.ply"


def open_replica(
    root: str | Path,
    scene: Optional[str] = None,
    *,
    pixel_center_offset: float = 0.5,
    depth_scale: Optional[float] = None,
    intrinsics: Optional[dict] = None,
    max_depth: Optional[float] = None,
    stride: int = 1,
    max_frames: Optional[int] = None,
) -> RGBDSequence:
    """A NICE-SLAM Replica scene (``root/scene`` or ``root``) as an ``RGBDSequence``."""
    C.check_common_options("replica", depth_scale, intrinsics, max_depth, stride, max_frames)
    root = Path(root)
    d = C.scene_path("replica", root, scene)
    if not (d / "results").is_dir():
        raise FileNotFoundError(f"replica: {d / 'results'} not found")
    name = scene or d.name
    cam_p = next((p for p in (root / "cam_params.json", d / "cam_params.json", d.parent / "cam_params.json") if p.is_file()), None)
    cam = read_replica_camera(cam_p) if cam_p is not None else dict(NICE_SLAM_CAMERA)
    numbers = sorted(n for p in (d / "results").glob("frame*.jpg") if (n := C.numeric_stem(p.name)) is not None)
    poses = read_replica_trajectory(d / "traj.txt") if (d / "traj.txt").is_file() else None
    if poses is not None and numbers and len(poses) < numbers[-1] + 1:
        raise ValueError(f"{d / 'traj.txt'}: {len(poses)} poses, but frames go up to {numbers[-1]}")
    scale = depth_scale or cam["scale"]
    off = float(pixel_center_offset)
    base = PinholeCamera(int(cam["w"]), int(cam["h"]), cam["fx"], cam["fy"], cam["cx"] - off, cam["cy"] - off)
    color_cam, depth_cam = C.override_cameras(base, base, intrinsics)
    mesh_p = replica_mesh_path(d)

    def load_raw(k: int) -> Frame:
        n = numbers[k]
        color = read_color(d / "results" / f"frame{n:06d}.jpg")
        depth = read_depth(d / "results" / f"depth{n:06d}.png", scale)
        pose = poses[n] if poses is not None else None
        return Frame(k, 0.0, color, depth, pose, source=str(d / "results" / f"frame{n:06d}"))

    return C.make_sequence(
        dataset="replica", name=name, source=str(d), color_camera=color_cam, depth_camera=depth_cam,
        timestamps=np.asarray(numbers, np.float64) / C.DEFAULT_FPS, load_raw=load_raw, stride=stride,
        max_frames=max_frames, max_depth=max_depth, has_poses=poses is not None,
        load_ground_truth=(lambda: read_replica_ground_truth(mesh_p)) if mesh_p.is_file() else None,
    )  # fmt: skip


def list_replica_scenes(root: str | Path, split: Optional[str] = None) -> list[str]:
    """Scene folders under ``root`` with a ``results/`` folder. Replica has no splits."""
    if split is not None:
        raise ValueError(f"replica has no splits (got split={split!r})")
    return sorted(p.name for p in Path(root).iterdir() if (p / "results").is_dir())
