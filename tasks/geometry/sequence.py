"""The one data model of an RGB-D sequence, returned by every reader in ``tasks.io``.

A sequence streams its frames lazily: ``seq[i]`` decodes frame ``i`` only when asked, so a 5000-frame
ScanNet scene never sits in memory. Conventions (pose, pixel centres, depth units) are those of
``tasks.geometry.camera``; labels are NYU40 ids (``tasks.segmentation.labels``), 0 = unlabelled.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Callable, Iterator, Optional

import numpy as np

from tasks.geometry.camera import PinholeCamera


@dataclass
class Frame:
    """One RGB-D frame.

    color: (H, W, 3) uint8 RGB in the colour camera; depth: (H, W) float32 metres in the depth
    camera, 0 = invalid; pose: camera-to-world 4x4 of the depth camera (ground truth, or None);
    labels / instances: per-pixel NYU40 ids (uint16) and instance ids (int32, 0 = none) in the
    colour camera, when the dataset has them. ``source`` names the file(s) it came from, for errors.
    """

    index: int
    timestamp: float
    color: np.ndarray
    depth: np.ndarray
    pose: Optional[np.ndarray] = None
    labels: Optional[np.ndarray] = None
    instances: Optional[np.ndarray] = None
    source: str = ""


@dataclass
class SceneGroundTruth:
    """Scene-level ground truth: a mesh (world frame, metres) with per-vertex NYU40 labels and
    instance ids (0 = none). ``faces`` may be empty for a labelled point cloud."""

    vertices: np.ndarray  # (N, 3) float64
    faces: np.ndarray  # (M, 3) int64
    vertex_labels: Optional[np.ndarray] = None  # (N,) uint16 NYU40
    vertex_instances: Optional[np.ndarray] = None  # (N,) int32
    vertex_colors: Optional[np.ndarray] = None  # (N, 3) uint8
    source: str = ""


@dataclass
class RGBDSequence:
    """An RGB-D sequence: cameras, a lazy frame loader and optional ground truth.

    ``depth_to_color`` is the 4x4 extrinsic from the depth to the colour camera (None when the two
    are registered, i.e. share a centre and orientation and differ at most in intrinsics/size).
    ``load_frame(i)`` returns frame ``i``; it raises ``ValueError`` / ``FileNotFoundError`` naming
    the file and frame on bad input. ``load_ground_truth()`` returns the scene ground truth or None.
    ``attrs`` holds what the reader found out about the files, for the frames artifact's attributes
    and metrics.json (JSON values; e.g. 7-Scenes' ``pose_correction_max``).
    """

    dataset: str
    name: str
    color_camera: PinholeCamera
    depth_camera: PinholeCamera
    timestamps: np.ndarray
    load_frame: Callable[[int], Frame] = field(repr=False)
    depth_to_color: Optional[np.ndarray] = None
    has_poses: bool = False
    has_labels: bool = False
    load_ground_truth: Optional[Callable[[], Optional[SceneGroundTruth]]] = field(default=None, repr=False)
    source: str = ""
    attrs: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.timestamps)

    def __getitem__(self, i: int) -> Frame:
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"{self.dataset}/{self.name}: frame {i} out of range (0..{n - 1})")
        return self.load_frame(i % n)

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self[i]

    def ground_truth(self) -> Optional[SceneGroundTruth]:
        return self.load_ground_truth() if self.load_ground_truth is not None else None

    def subset(self, indices) -> "RGBDSequence":
        """A view on some frames (e.g. ``range(0, n, 2)``); frame indices are renumbered 0..k-1."""
        idx = np.asarray(list(indices), dtype=np.int64)
        base = self.load_frame

        def load(i: int) -> Frame:
            f = base(int(idx[i]))
            return dataclasses.replace(f, index=i)

        return dataclasses.replace(self, timestamps=self.timestamps[idx], load_frame=load)

    def without_ground_truth(self) -> "RGBDSequence":
        """The same sequence with every ground-truth field removed (poses, labels, scene mesh).

        The tracker and the semantic steps are tested on this view: their outputs must not change.
        """
        base = self.load_frame

        def load(i: int) -> Frame:
            f = base(i)
            return dataclasses.replace(f, pose=None, labels=None, instances=None)

        return dataclasses.replace(self, load_frame=load, has_poses=False, has_labels=False, load_ground_truth=None)


def empty_sequence_error(dataset: str, root: str) -> ValueError:
    return ValueError(f"{dataset}: no frames found under {root}")
