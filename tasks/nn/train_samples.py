"""What training and validation read per scene: its voxels with their targets (``SceneSample``)
and the keyframes it offers as views (``Keyframes``). Moved out of ``tasks/nn/training.py``."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tasks.geometry.camera import PinholeCamera
from tasks.nn.network_config import NetworkConfig
from tasks.nn.scene_inputs import VoxelInput, make_views
from tasks.nn.views import Views


@dataclass
class Keyframes:
    """The views a scene offers: NYU40 label maps (K, H, W) (0 = unsegmented), probability maps
    (K, H, W) or None, camera-to-world ``poses`` (K, 4, 4), the maps' ``camera``, z-depth
    (K, H, W) or None. Kept at the maps' resolution; ``views`` resizes only the chosen ones, so
    a scene holds a few MB instead of K encoded 41-channel images."""

    labels: np.ndarray
    probabilities: np.ndarray | None
    poses: np.ndarray
    camera: PinholeCamera
    depth: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.labels.shape[0])

    def views(self, index: np.ndarray, config: NetworkConfig) -> Views:
        pick = (lambda a: None if a is None else a[index])  # noqa: E731
        return make_views(self.labels[index], pick(self.probabilities), self.poses[index],
                          self.camera, pick(self.depth), config)


@dataclass
class SceneSample:
    """One training / validation scene: its voxels (``origin`` must be the SP-Block's, 0 by
    default), voxel targets (N,) ScanNet-20 train ids with ``IGNORE_INDEX``, its keyframes."""

    name: str
    voxels: VoxelInput
    targets: np.ndarray
    keyframes: Keyframes | None = None
    points: tuple | None = None  # (P, 3) m, (P, C) features, (P,) train ids: re-voxelised by
    #                              geometric augmentation (None: the voxel centres are)
    mask_keyframes: Keyframes | None = None  # the same keyframes with a segmenter's masks instead
    #                              of ground-truth labels (``TrainParams.mask_views``)

    def __post_init__(self) -> None:
        if len(self.targets) != len(self.voxels):
            raise ValueError(f"{self.name}: {len(self.targets)} targets for {len(self.voxels)} voxels")
        if self.points is not None:
            p, f, t = self.points
            if not (len(p) == len(f) == len(t)) or f.shape[1] != self.voxels.feats.shape[1]:
                raise ValueError(f"{self.name}: points, features and targets do not match")
        if self.mask_keyframes is not None and (
                self.keyframes is None or len(self.mask_keyframes) != len(self.keyframes)
                or not np.array_equal(self.mask_keyframes.poses, self.keyframes.poses)):
            raise ValueError(f"{self.name}: the masks' keyframes are not the label keyframes")
