"""The segmenter backends by name (``SEGMENTERS``, ``make_segmenter``), and R* = R_rgb . R_d.

Every backend implements the interface of ``tasks.segmentation.segmenter_interface`` (a frame to a
``SegmentationResult``):

* ``oracle`` -- the frame's ground-truth labels and instances (the paper's "Ours+" setting):
  every ground-truth instance with a label is one detection, probability 1
  (``segmenter_interface.OracleSegmenter``);
* ``simulated`` -- a seeded corruption of the oracle that reproduces the failures the consistent
  masks are meant to fix (``tasks.segmentation.segmenter_sim``; its default strength is fixed and versioned);
* ``model`` -- a YOLOv8/11-seg ONNX export run by onnxruntime on the CPU, weights from a path the
  user gives, COCO classes mapped to NYU40 by a CSV (``tasks.segmentation.segmenter_model``).

This module imports the backends (the model's only when it is asked for: cv2 and onnxruntime);
no backend imports it.

``filter_segmentation`` is R* = R_rgb . R_d: the detections restricted to the pixels covered by
the depth segmentation (``tasks.segmentation.geometric_segmentation``), detections without geometric support
dropped; dropped pixels are unlabelled (id 0, probability 0).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Callable

import numpy as np

from tasks.segmentation.geometric_segmentation import filter_instances, geometric_mask
from tasks.segmentation.segmenter_interface import OracleSegmenter, SegmentationResult
from tasks.segmentation.segmenter_sim import SimulatedParams, SimulatedSegmenter

VERSION = "1"


def _model_segmenter(params):
    from tasks.segmentation.segmenter_model import ModelSegmenter

    return ModelSegmenter(params)


SEGMENTERS: dict[str, Callable[..., object]] = {"oracle": OracleSegmenter, "simulated": SimulatedSegmenter,
                                                "model": _model_segmenter}
NEEDS_GROUND_TRUTH = ("oracle", "simulated")  # backends built from the frames' 2D labels


def make_segmenter(name: str, **params):
    """A segmenter by backend name; ``params`` go to ``SimulatedParams`` for ``simulated``,
    ``tasks.segmentation.segmenter_model.ModelParams`` for ``model``."""
    if name not in SEGMENTERS:
        raise ValueError(f"segmenter {name!r}: expected one of {sorted(SEGMENTERS)}")
    if name == "simulated":
        return SimulatedSegmenter(SimulatedParams(**params))
    if name == "model":
        from tasks.segmentation.segmenter_model import ModelParams

        return _model_segmenter(ModelParams(**params))
    if params:
        raise ValueError(f"segmenter {name!r} takes no parameters, got {sorted(params)}")
    return SEGMENTERS[name]()


def backend_version(params: dict) -> str:
    """What the segment step's cache key adds for a backend beyond its config: for ``model``, the
    digest of the weights and class-map files (empty for the ground-truth backends)."""
    if params.get("backend") != "model":
        return ""
    from tasks.segmentation.segmenter_model import weights_version

    return "." + weights_version(params.get("path"), params.get("class_map"))


# --------------------------------------------------------------------------- R* = R_rgb . R_d
@dataclass(frozen=True)
class FilterParams:
    """R* filtering. A detection is dropped when less than ``min_support_share`` (default 0.1) of
    its pixels, or fewer than ``min_support_px`` (default 1), lie in R_d; see
    ``tasks.segmentation.geometric_segmentation.filter_instances``."""

    min_support_share: float = 0.1
    min_support_px: int = 1


def filter_segmentation(seg: SegmentationResult, depth_segments: np.ndarray,
                        params: FilterParams = FilterParams()) -> SegmentationResult:
    """R* of ``seg`` given the frame's depth segmentation (``segment_depth`` ids, 0 = none).

    Pixels outside R_d and detections without geometric support become unlabelled (id 0,
    probability 0). Ids, classes and scores are kept (dropped detections keep their table entry
    but own no pixel)."""
    inst = filter_instances(seg.instance_map, geometric_mask(depth_segments), params.min_support_share,
                            params.min_support_px).astype(np.int32)
    prob = np.where(inst > 0, seg.probability_map, 0).astype(np.float32)
    return dataclasses.replace(seg, instance_map=inst, probability_map=prob)
