"""The learned 2D segmentation R_rgb / R_p (paper section IV-A): the interface every segmenter
backend implements, and the result it returns.

A segmenter maps a ``tasks.geometry.sequence.Frame`` to a :class:`SegmentationResult`: an instance map
(detections 1..K, 0 = none), one NYU40 class and one probability per detection, and a per-pixel
probability map (R_p). The backends (``oracle`` here, ``simulated`` in
``tasks.segmentation.segmenter_sim``, ``model`` in ``tasks.segmentation.segmenter_model``) import this
module; the factory that picks one by name (``tasks.segmentation.segmenters``) imports them.

Detection ids are numbered per frame by decreasing area (``model``: by decreasing score, its
detector's order): they carry no identity across frames. ``source_ids`` records, for the two ground-truth backends only,
which ground-truth instance each detection came from (the simulator needs it to keep an object's
failure persistent); downstream steps never read it, and :meth:`SegmentationResult.stripped`
removes it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Optional, Protocol

import numpy as np


class Segmenter(Protocol):
    """A segmenter backend: its ``name`` and the segmentation of one frame."""

    name: str

    def __call__(self, frame) -> "SegmentationResult": ...


@dataclass
class SegmentationResult:
    """One frame's learned segmentation.

    instance_map: (H, W) int32, detection ids 1..K, 0 = no detection;
    classes: (K + 1,) uint16 NYU40 class of each detection (entry 0 = 0, so ``classes[instance_map]``
    is the label map); scores: (K + 1,) float32 probability of each detection in [0, 1] (entry 0 = 0);
    probability_map: (H, W) float32 per-pixel probability (R_p), 0 where there is no detection;
    source_ids: (K + 1,) int32 ground-truth instance of each detection (oracle / simulated only,
    0 = none or spurious), or None. Never read by the consistent-mask steps.
    """

    instance_map: np.ndarray
    classes: np.ndarray
    scores: np.ndarray
    probability_map: np.ndarray
    source_ids: Optional[np.ndarray] = None

    def __post_init__(self) -> None:
        inst = np.asarray(self.instance_map)
        if inst.ndim != 2 or not np.issubdtype(inst.dtype, np.integer):
            raise ValueError(f"instance_map must be (H, W) integer ids, got {inst.shape} {inst.dtype}")
        k = len(self.classes)
        if len(self.scores) != k or (self.source_ids is not None and len(self.source_ids) != k):
            raise ValueError("classes, scores (and source_ids) must all have K + 1 entries")
        if inst.size and (inst.min() < 0 or inst.max() >= k):
            raise ValueError(f"instance ids must lie in 0..{k - 1}, got {inst.min()}..{inst.max()}")
        if np.shape(self.probability_map) != inst.shape:
            raise ValueError("probability_map and instance_map differ in shape")

    @property
    def num_instances(self) -> int:
        return len(self.classes) - 1

    def label_map(self) -> np.ndarray:
        """(H, W) uint16 NYU40 label of every pixel, 0 = unlabelled."""
        return np.asarray(self.classes, np.uint16)[self.instance_map]

    def stripped(self) -> "SegmentationResult":
        """The same result without ``source_ids`` (what a real detector gives)."""
        return dataclasses.replace(self, source_ids=None)


def empty_result(height: int, width: int) -> SegmentationResult:
    return SegmentationResult(np.zeros((height, width), np.int32), np.zeros(1, np.uint16),
                              np.zeros(1, np.float32), np.zeros((height, width), np.float32), np.zeros(1, np.int32))


def from_ground_truth(labels: np.ndarray, instances: np.ndarray) -> SegmentationResult:
    """The oracle segmentation of ground-truth ``labels`` (NYU40) and ``instances`` (0 = none).

    Every ground-truth instance with a non-zero label is one detection with probability 1, numbered
    1..K by decreasing area (ties: increasing ground-truth id). A ground-truth instance with
    several labels (not produced by semrecon's datasets) takes its majority label.
    """
    labels = np.asarray(labels).astype(np.int64)
    inst = np.asarray(instances).astype(np.int64)
    if labels.shape != inst.shape or labels.ndim != 2:
        raise ValueError(f"labels {labels.shape} and instances {inst.shape} must be the same (H, W)")
    valid = (inst > 0) & (labels > 0)
    ids, inv = np.unique(inst[valid], return_inverse=True)
    if ids.size == 0:
        return empty_result(*labels.shape)
    # majority label per instance (41 NYU40 ids; larger ids still work through the generic path)
    nl = int(labels.max()) + 1
    votes = np.bincount(inv * nl + labels[valid], minlength=ids.size * nl).reshape(ids.size, nl)
    cls = votes.argmax(axis=1)
    area = np.bincount(inv, minlength=ids.size)
    order = np.lexsort((ids, -area))  # decreasing area, then increasing id
    new_id = np.empty(ids.size, np.int64)
    new_id[order] = np.arange(1, ids.size + 1)
    out = np.zeros(labels.shape, np.int32)
    out[valid] = new_id[inv]
    classes = np.zeros(ids.size + 1, np.uint16)
    classes[new_id] = cls
    source = np.zeros(ids.size + 1, np.int32)
    source[new_id] = ids
    scores = np.ones(ids.size + 1, np.float32)
    scores[0] = 0.0
    return SegmentationResult(out, classes, scores, valid.astype(np.float32), source)


def frame_ground_truth(frame) -> tuple[np.ndarray, np.ndarray]:
    """(labels, instances) of a frame, for the backends built from the ground truth."""
    if frame.labels is None or frame.instances is None:
        raise ValueError(f"{frame.source or 'frame'}: the oracle and simulated segmenters need ground-truth "
                         "labels and instances (a sequence opened without_ground_truth has none)")
    return frame.labels, frame.instances


class OracleSegmenter:
    """``oracle`` backend: the frame's ground truth (paper: "Ours+", ScanNet's 2D labels)."""

    name = "oracle"

    def __call__(self, frame) -> SegmentationResult:
        return from_ground_truth(*frame_ground_truth(frame))
