"""Keyframe selection: which frames the semantic steps (masks, SP-Block views) consume.

``every_n``: every n-th tracked frame. ``motion``: a frame becomes a keyframe when the camera has
moved ``min_translation_m`` or turned ``min_rotation_deg`` since the last keyframe (the usual SLAM
rule; overlap falls roughly with both). Frames without a pose are never keyframes.
"""

from __future__ import annotations

import numpy as np

from tasks.metrics.trajectory import rotation_angle

VERSION = "1"


def _rotation_deg(R: np.ndarray) -> float:
    return float(np.degrees(rotation_angle(R)))


def select_keyframes(
    poses: np.ndarray,
    mode: str = "motion",
    every_n: int = 10,
    min_translation_m: float = 0.3,
    min_rotation_deg: float = 15.0,
) -> np.ndarray:
    """Indices (K,) int64 of keyframes among ``poses`` (N, 4, 4) camera-to-world, NaN = untracked."""
    tracked = np.flatnonzero(np.all(np.isfinite(poses.reshape(len(poses), -1)), axis=1))
    if len(tracked) == 0:
        return np.zeros(0, dtype=np.int64)
    if mode == "every_n":
        if every_n < 1:
            raise ValueError(f"keyframes.every_n must be >= 1, got {every_n}")
        return tracked[::every_n].astype(np.int64)
    if mode != "motion":
        raise ValueError(f"keyframes.mode must be 'every_n' or 'motion', got {mode!r}")
    keys = [tracked[0]]
    for i in tracked[1:]:
        rel = np.linalg.inv(poses[keys[-1]]) @ poses[i]
        if np.linalg.norm(rel[:3, 3]) >= min_translation_m or _rotation_deg(rel[:3, :3]) >= min_rotation_deg:
            keys.append(i)
    return np.asarray(keys, dtype=np.int64)
