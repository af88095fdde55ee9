"""Trajectory files in the formats other systems write: TUM text, Redwood ``.log``, ScanNet ``pose/``.

All poses are camera-to-world 4x4 (metres), as in ``tasks.geometry.camera``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tasks.geometry.camera import check_pose, matrix_to_quaternion, nearest_rigid, quaternion_to_matrix


def read_tum_trajectory(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Timestamps (N,) and camera-to-world poses (N, 4, 4) of a TUM ``timestamp tx ty tz qx qy qz qw``
    file. Lines starting with ``#`` and blank lines are skipped."""
    path = Path(path)
    stamps, poses = [], []
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        if len(parts) != 8:
            raise ValueError(f"{path}:{lineno}: expected 8 values (timestamp tx ty tz qx qy qz qw), got {len(parts)}")
        try:
            vals = [float(p) for p in parts]
        except ValueError as e:
            raise ValueError(f"{path}:{lineno}: not a number ({e})") from None
        T = np.eye(4)
        T[:3, :3] = quaternion_to_matrix(*vals[4:8])
        T[:3, 3] = vals[1:4]
        stamps.append(vals[0])
        poses.append(check_pose(T, f"{path}:{lineno}"))
    if not poses:
        raise ValueError(f"{path}: no poses in file")
    return np.asarray(stamps, dtype=np.float64), np.stack(poses)


def write_tum_trajectory(path: str | Path, timestamps: np.ndarray, poses: np.ndarray) -> None:
    """Write camera-to-world poses as TUM text (frames with non-finite poses are left out)."""
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for t, T in zip(timestamps, poses):
        if not np.all(np.isfinite(T)):
            continue
        q = matrix_to_quaternion(T[:3, :3])
        x, y, z = T[:3, 3]
        lines.append(f"{t:.6f} {x:.6f} {y:.6f} {z:.6f} {q[0]:.6f} {q[1]:.6f} {q[2]:.6f} {q[3]:.6f}")
    Path(path).write_text("\n".join(lines) + "\n")


def read_redwood_log(path: str | Path, check: bool = True) -> np.ndarray:
    """Poses (N, 4, 4) of a Redwood / Open3D ``.log`` file (per frame: ``i j n`` then 4 matrix rows).

    The frame order of the file is kept; ``check=False`` reads relative poses (odometry logs).
    """
    path = Path(path)
    rows = [ln.split() for ln in path.read_text().splitlines() if ln.strip()]
    if len(rows) % 5:
        raise ValueError(f"{path}: {len(rows)} non-empty lines is not a multiple of 5 (header + 4 matrix rows)")
    poses = []
    for k in range(0, len(rows), 5):
        try:
            T = np.array([[float(x) for x in r] for r in rows[k + 1 : k + 5]])
        except ValueError as e:
            raise ValueError(f"{path}: block {k // 5} (line {k + 2}): not a number ({e})") from None
        if T.shape != (4, 4):
            raise ValueError(f"{path}: block {k // 5} (line {k + 2}): matrix is not 4x4")
        poses.append(check_pose(T, f"{path}: block {k // 5}") if check else T)
    if not poses:
        raise ValueError(f"{path}: no poses in file")
    return np.stack(poses)


def write_redwood_log(path: str | Path, poses: np.ndarray) -> None:
    n = len(poses)
    out = []
    for i, T in enumerate(poses):
        out.append(f"{i} {i} {n}")
        out.extend(" ".join(f"{v:.8f}" for v in row) for row in T)
    Path(path).write_text("\n".join(out) + "\n")


def read_matrix_pose(path: str | Path) -> tuple[np.ndarray, float]:
    """``(pose, correction)`` of a text file of 4 rows of 4 numbers, camera-to-world (ScanNet
    ``pose/N.txt``, 7-Scenes ``frame-N.pose.txt``): the rotation re-orthonormalised as
    ``tasks.geometry.camera.nearest_rigid`` does, and the largest change it made to a rotation entry.
    Invalid poses, which ScanNet writes as ``-inf``, come back as a matrix of NaN (correction 0)
    so callers can count and skip them."""
    path = Path(path)
    try:
        T = np.loadtxt(path, dtype=np.float64)
    except (ValueError, OSError) as e:
        raise ValueError(f"{path}: cannot parse pose ({e})") from None
    if T.shape != (4, 4):
        raise ValueError(f"{path}: pose has shape {T.shape}, expected 4x4")
    if not np.all(np.isfinite(T)):
        return np.full((4, 4), np.nan), 0.0
    return nearest_rigid(T, str(path))


def read_scannet_pose(path: str | Path) -> np.ndarray:
    """One ScanNet ``pose/N.txt`` (see ``read_matrix_pose``)."""
    return read_matrix_pose(path)[0]


def read_trajectory(path: str | Path) -> tuple[np.ndarray | None, np.ndarray]:
    """(timestamps or None, poses) of a trajectory file or ScanNet ``pose/`` folder, by its format:
    a folder = ScanNet ``pose/`` (frame order = numeric file name), ``.log`` = Redwood, else TUM."""
    path = Path(path)
    if path.is_dir():
        files = sorted(path.glob("*.txt"), key=lambda p: int(p.stem) if p.stem.isdigit() else p.stem)
        if not files:
            raise ValueError(f"{path}: no pose files (*.txt) in folder")
        return None, np.stack([read_scannet_pose(f) for f in files])
    if path.suffix == ".log":
        return None, read_redwood_log(path)
    return read_tum_trajectory(path)
