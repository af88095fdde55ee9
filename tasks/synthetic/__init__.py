"""Synthetic indoor RGB-D rooms: the embedded default dataset of semrecon.

``generate_scene(cfg)`` makes a room (walls, floor, ceiling, doors, windows and part-built
furniture of NYU40 classes placed without interpenetration); ``open_synthetic_sequence(cfg)``
returns it as an ``RGBDSequence`` whose frames (colour, Kinect-like depth, NYU40 labels, instance
ids, ground-truth camera-to-world poses) are ray-cast on demand, with the dense labelled mesh as
ground truth. Same config, same bytes.
"""

import importlib

from tasks.synthetic.config import FOOTPRINTS, ROOM_TYPES, SyntheticConfig

# The rest is imported on first use (PEP 562): the config checks of ``semrecon run`` read
# ``SyntheticConfig`` only, and the renderer's import (Open3D, cv2, ~3 CPU-s) then happens after
# the run's first line and its Prefect server's spawn, not before.
_LAZY = {
    "frame_rng": "dataset", "open_synthetic_sequence": "dataset", "sensor_model": "dataset",
    "generate_scene": "layout",
    "Render": "render", "SceneRenderer": "render", "SensorModel": "render",
    "Scene": "scene", "SceneMesh": "scene", "SceneObject": "scene", "ground_truth": "scene", "scene_mesh": "scene",
    "CameraPath": "trajectory", "camera_path": "trajectory", "free_space": "trajectory", "look_pose": "trajectory",
}  # fmt: skip


def __getattr__(name: str):
    if name in _LAZY:
        value = getattr(importlib.import_module(f"tasks.synthetic.{_LAZY[name]}"), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'tasks.synthetic' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))


VERSION = "1"

__all__ = [
    "FOOTPRINTS", "ROOM_TYPES", "VERSION", "CameraPath", "Render", "Scene", "SceneMesh", "SceneObject",
    "SceneRenderer", "SensorModel", "SyntheticConfig", "camera_path", "free_space", "frame_rng",
    "generate_scene", "ground_truth", "look_pose", "open_synthetic_sequence", "scene_mesh", "sensor_model",
]  # fmt: skip
