"""The synthetic room as an ``RGBDSequence`` (dataset "synthetic", scene ``room{seed:04d}``).

The scene and the camera path are made when the sequence is opened (a fraction of a second);
the ray-casting scene is built on the first frame and frames are rendered on demand. Frame i's
noise comes from a generator seeded with (seed, i), so a frame is bit-identical whatever the
order frames are read in.
"""

from __future__ import annotations

import threading

import numpy as np

from tasks.geometry.sequence import Frame, RGBDSequence, SceneGroundTruth
from tasks.synthetic.config import SyntheticConfig
from tasks.synthetic.render import SceneRenderer, SensorModel
from tasks.synthetic.scene import Scene, ground_truth, scene_mesh
from tasks.synthetic.trajectory import CameraPath, camera_path

NOISE_SALT = 0xD3E7


def sensor_model(cfg: SyntheticConfig) -> SensorModel:
    return SensorModel(cfg.min_depth_m, cfg.max_depth_m, cfg.baseline_m, cfg.disparity_subpixel, color_noise_std=cfg.color_noise_std)


def frame_rng(cfg: SyntheticConfig, index: int) -> np.random.Generator:
    """The noise generator of frame ``index`` (independent of every other frame)."""
    return np.random.default_rng([cfg.seed, int(index), NOISE_SALT])


class _Lazy:
    """Renderer and ground truth made once, on first use (thread-safe)."""

    def __init__(self, scene: Scene, cfg: SyntheticConfig):
        self.scene, self.cfg = scene, cfg
        self._lock = threading.Lock()
        self._mesh = self._renderer = None

    def mesh(self):
        with self._lock:
            if self._mesh is None:
                self._mesh = scene_mesh(self.scene)
            return self._mesh

    def renderer(self) -> SceneRenderer:
        m = self.mesh()
        with self._lock:
            if self._renderer is None:
                self._renderer = SceneRenderer(self.scene, self.cfg.camera(), sensor_model(self.cfg), mesh=m)
            return self._renderer


def open_synthetic_sequence(cfg: SyntheticConfig = SyntheticConfig(), scene: Scene | None = None, path: CameraPath | None = None) -> RGBDSequence:
    """The sequence of ``cfg`` (``scene`` / ``path`` pass ones already made for the same cfg)."""
    from tasks.synthetic.layout import generate_scene

    scene = generate_scene(cfg) if scene is None else scene
    path = camera_path(scene, cfg) if path is None else path
    lazy = _Lazy(scene, cfg)
    name = f"room{cfg.seed:04d}"

    def load_frame(i: int) -> Frame:
        if not 0 <= i < len(path.timestamps):
            raise IndexError(f"synthetic/{name}: frame {i} out of range (0..{len(path.timestamps) - 1})")
        out = lazy.renderer().render(path.poses[i], frame_rng(cfg, i) if cfg.noise else None)
        return Frame(i, float(path.timestamps[i]), out.color, out.depth, path.poses[i].copy(), out.labels, out.instances, source=f"synthetic/{name}/frame{i:05d}")

    def load_ground_truth() -> SceneGroundTruth:
        return ground_truth(scene, lazy.mesh())

    cam = cfg.camera()
    return RGBDSequence(
        dataset="synthetic", name=name, color_camera=cam, depth_camera=cam, timestamps=path.timestamps.copy(),
        load_frame=load_frame, depth_to_color=None, has_poses=True, has_labels=True,
        load_ground_truth=load_ground_truth, source=f"synthetic/{name} ({scene.room_type})",
    )  # fmt: skip
