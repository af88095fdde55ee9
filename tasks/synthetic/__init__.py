"""Synthetic indoor RGB-D rooms: the embedded default dataset of semrecon.

``generate_scene(cfg)`` makes a room (walls, floor, ceiling, doors, windows and part-built
furniture of NYU40 classes placed without interpenetration); ``open_synthetic_sequence(cfg)``
returns it as an ``RGBDSequence`` whose frames (colour, Kinect-like depth, NYU40 labels, instance
ids, ground-truth camera-to-world poses) are ray-cast on demand, with the dense labelled mesh as
ground truth. Same config, same bytes.
"""

from tasks.synthetic.config import FOOTPRINTS, ROOM_TYPES, SyntheticConfig
from tasks.synthetic.dataset import frame_rng, open_synthetic_sequence, sensor_model
from tasks.synthetic.layout import generate_scene
from tasks.synthetic.render import Render, SceneRenderer, SensorModel
from tasks.synthetic.scene import Scene, SceneMesh, SceneObject, ground_truth, scene_mesh
from tasks.synthetic.trajectory import CameraPath, camera_path, free_space, look_pose

VERSION = "1"

__all__ = [
    "FOOTPRINTS", "ROOM_TYPES", "VERSION", "CameraPath", "Render", "Scene", "SceneMesh", "SceneObject",
    "SceneRenderer", "SensorModel", "SyntheticConfig", "camera_path", "free_space", "frame_rng",
    "generate_scene", "ground_truth", "look_pose", "open_synthetic_sequence", "scene_mesh", "sensor_model",
]  # fmt: skip
