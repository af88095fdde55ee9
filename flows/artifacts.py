"""Readers of stored artifacts: what a step, the catalog, the report or a notebook needs to turn a
step's Zarr group back into the object it stands for. They sit beside the store (``flows.store``)
and import no step module, so reading an artifact never pulls in the code that computed it.

    read_camera(frames)               the depth camera of a ``frames`` artifact
    read_segmentation(segment, k)     the k-th keyframe's R_rgb of a ``segment`` artifact
"""

from __future__ import annotations

import zarr

from tasks.geometry.camera import PinholeCamera
from tasks.segmentation.segmenter_interface import SegmentationResult


def read_camera(frames: zarr.Group) -> PinholeCamera:
    """The pinhole camera the ``frames`` step recorded (``attrs["camera"]``)."""
    return PinholeCamera.from_dict(frames.attrs["camera"])


def read_segmentation(segment: zarr.Group, k: int) -> SegmentationResult:
    """Keyframe ``k`` of a ``segment`` artifact: its instance map and probability map, and its rows
    of the flat detection tables (classes, scores), which ``offsets`` delimit per keyframe."""
    a, b = segment["offsets"][k], segment["offsets"][k + 1]
    return SegmentationResult(segment["instance_map"][k], segment["classes"][a:b], segment["scores"][a:b],
                              segment["probability_map"][k])  # fmt: skip
