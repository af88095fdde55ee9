"""The network's inputs built from plain arrays: voxels of a point set (a TSDF mesh's vertices),
ScanNet-20 training targets, the choice of keyframes and the ``Views`` of them.

Conventions (shared with ``tasks.nn.sparse_tensor.voxelize`` and ``tasks.nn.sp_block``):

* a point ``p`` falls in voxel ``floor((p - origin) / voxel_size)``; the voxel with coordinate
  ``c`` at tensor stride ``s`` has centre ``origin + (c + s/2) * voxel_size`` (``voxel_centres``),
  so the SP-Block must be given the same ``origin``. The default origin is the points' min corner
  floored to the voxel grid (a multiple of ``voxel_size``): coordinates start at 0 and stay far
  inside the key range whatever the scene's world position;
* voxel features: mean colour per voxel in [-0.5, 0.5] (MinkowskiNet's ``color - 0.5``
  convention), then, when given, the mean unit normal (renormalised);
* targets: ScanNet-20 train ids 0..19 (the order of ``tasks.segmentation.labels.SCANNET20_IDS``),
  ``IGNORE_INDEX`` (-100, torch's ``cross_entropy`` default) where there is no target.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch

from tasks.geometry.camera import PinholeCamera
from tasks.segmentation.labels import SCANNET20_IDS
from tasks.nn.network_config import NetworkConfig
from tasks.nn.sp_block import Views
from tasks.nn.sparse import SparseTensor

IGNORE_INDEX = -100
NUM_TRAIN_CLASSES = len(SCANNET20_IDS)
_TRAIN_ID_OF_NYU40 = np.full(256, IGNORE_INDEX, np.int64)
_TRAIN_ID_OF_NYU40[list(SCANNET20_IDS)] = np.arange(NUM_TRAIN_CLASSES)


@dataclass
class VoxelInput:
    """Voxels of one scene at stride 1: ``coords`` (N, 4) int64 (batch 0, x, y, z), ``feats``
    (N, C) float32, ``point_to_voxel`` (P,) int64 row of each input point, ``voxel_size`` (m),
    ``origin`` (3,) float64 (m)."""

    coords: np.ndarray
    feats: np.ndarray
    point_to_voxel: np.ndarray
    voxel_size: float
    origin: np.ndarray

    def __len__(self) -> int:
        return int(self.coords.shape[0])

    def sparse_tensor(self, device="cpu", dtype=torch.float32) -> SparseTensor:
        """The voxels as the network's input (a fresh ``CoordinateManager``)."""
        return SparseTensor(torch.as_tensor(self.feats, dtype=dtype, device=device),
                            torch.as_tensor(self.coords, dtype=torch.long, device=device))


def _colors01(colors: np.ndarray) -> np.ndarray:
    """Colours as float in [0, 1]: uint8 is divided by 255, floats are taken as [0, 1]."""
    c = np.asarray(colors)
    if c.dtype == np.uint8:
        return c.astype(np.float64) / 255.0
    c = c.astype(np.float64)
    if c.size and (c.min() < -1e-6 or c.max() > 1 + 1e-6):
        raise ValueError(f"float colours must be in [0, 1], got [{c.min():.3g}, {c.max():.3g}] "
                         "(pass uint8 for 0..255)")
    return c


def voxelize_points(points: np.ndarray, colors: np.ndarray, voxel_size: float,
                    normals: np.ndarray | None = None, origin=None) -> VoxelInput:
    """Quantise ``points`` (P, 3) m with ``colors`` (P, 3) (uint8 or float in [0, 1]) and
    optional ``normals`` (P, 3) into voxels (see the module docstring)."""
    pts = np.asarray(points, np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise ValueError(f"points must be a non-empty (P, 3) array, got {pts.shape}")
    if voxel_size <= 0:
        raise ValueError(f"voxel_size must be > 0, got {voxel_size}")
    cols = _colors01(colors)
    if cols.shape != pts.shape:
        raise ValueError(f"colors {cols.shape} do not match points {pts.shape}")
    org = (np.floor(pts.min(axis=0) / voxel_size) * voxel_size if origin is None
           else np.asarray(origin, np.float64).reshape(3))
    grid = np.floor((pts - org) / voxel_size).astype(np.int64)
    uniq, inverse, counts = np.unique(grid, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)

    def mean(values: np.ndarray) -> np.ndarray:
        sums = np.zeros((len(uniq), values.shape[1]))
        np.add.at(sums, inverse, values)
        return sums / counts[:, None]

    feats = [mean(cols) - 0.5]
    if normals is not None:
        nrm = np.asarray(normals, np.float64)
        if nrm.shape != pts.shape:
            raise ValueError(f"normals {nrm.shape} do not match points {pts.shape}")
        n = mean(nrm)
        length = np.linalg.norm(n, axis=1, keepdims=True)
        feats.append(np.where(length > 1e-9, n / np.maximum(length, 1e-9), 0.0))
    coords = np.concatenate([np.zeros((len(uniq), 1), np.int64), uniq], axis=1)
    return VoxelInput(coords, np.concatenate(feats, axis=1).astype(np.float32),
                      inverse.astype(np.int64), float(voxel_size), org)


def nyu40_to_train_ids(labels_nyu40: np.ndarray) -> np.ndarray:
    """NYU40 ids -> ScanNet-20 train ids 0..19, ``IGNORE_INDEX`` for every other id."""
    lab = np.asarray(labels_nyu40).astype(np.int64)
    ok = (lab >= 0) & (lab < len(_TRAIN_ID_OF_NYU40))
    return np.where(ok, _TRAIN_ID_OF_NYU40[np.where(ok, lab, 0)], IGNORE_INDEX)


def train_ids_to_nyu40(ids) -> np.ndarray:
    """ScanNet-20 train ids -> NYU40 ids (for writing labels); anything else (ignore) -> 0."""
    ids = np.asarray(ids).astype(np.int64)
    ok = (ids >= 0) & (ids < NUM_TRAIN_CLASSES)
    table = np.asarray(SCANNET20_IDS, np.int64)
    return np.where(ok, table[np.where(ok, ids, 0)], 0)


# Every indoor room has a floor and walls, and an instance segmenter's masks need not show them
# (COCO's 80 classes have neither): the view-bounded labels always allow them.
STRUCTURE_NYU40 = (1, 2)  # wall, floor


def classes_in_views(view_labels_nyu40) -> np.ndarray:
    """Which ScanNet-20 train ids (NUM_TRAIN_CLASSES,) bool the views' label maps show, plus wall
    and floor (``STRUCTURE_NYU40``); ignore and unscored ids are not classes."""
    ids = nyu40_to_train_ids(np.union1d(np.unique(np.asarray(view_labels_nyu40)), STRUCTURE_NYU40))
    shown = np.zeros(NUM_TRAIN_CLASSES, bool)
    shown[ids[ids != IGNORE_INDEX]] = True
    return shown


def argmax_over(logits: np.ndarray, allowed: np.ndarray | None) -> np.ndarray:
    """Train id (N,) of each row's highest logit among the ``allowed`` classes (bool over the
    columns); every class when ``allowed`` is None or allows none (nothing to restrict to)."""
    logits = np.asarray(logits)
    if allowed is None or not np.any(allowed):
        return logits.argmax(axis=1)
    return np.where(allowed[None, :], logits, -np.inf).argmax(axis=1)


def point_targets(points: np.ndarray, gt_vertices: np.ndarray, gt_labels_nyu40: np.ndarray,
                  max_distance: float) -> np.ndarray:
    """Train id (P,) int64 of each point: that of the nearest ground-truth vertex within
    ``max_distance`` m, ``IGNORE_INDEX`` when there is none or its class is not scored."""
    from tasks.segmentation.label_fusion import nearest_vertex  # scipy's KD-tree, imported where used

    gt_labels = np.asarray(gt_labels_nyu40)
    if len(gt_labels) != len(gt_vertices):
        raise ValueError(f"{len(gt_labels)} ground-truth labels for {len(gt_vertices)} vertices")
    near = nearest_vertex(gt_vertices, points, max_distance)
    out = np.full(len(near), IGNORE_INDEX, np.int64)
    hit = near >= 0
    out[hit] = nyu40_to_train_ids(gt_labels[near[hit]])
    return out


def voxel_targets(vox: VoxelInput, point_targets: np.ndarray) -> np.ndarray:
    """Train id (N,) int64 per voxel: the majority of its points' targets (ties: the smaller
    id), ``IGNORE_INDEX`` when none of its points has one."""
    t = np.asarray(point_targets, np.int64)
    if t.shape != vox.point_to_voxel.shape:
        raise ValueError(f"{len(t)} point targets for {len(vox.point_to_voxel)} points")
    ok = (t >= 0) & (t < NUM_TRAIN_CLASSES)
    votes = np.bincount(vox.point_to_voxel[ok] * NUM_TRAIN_CLASSES + t[ok],
                        minlength=len(vox) * NUM_TRAIN_CLASSES).reshape(len(vox), NUM_TRAIN_CLASSES)
    return np.where(votes.sum(axis=1) > 0, votes.argmax(axis=1), IGNORE_INDEX).astype(np.int64)


def select_views(num_keyframes: int, num_views: int, mode: str = "spread", generator=None
                 ) -> np.ndarray:
    """Indices (sorted, int64) of ``min(num_views, num_keyframes)`` keyframes.

    ``spread`` (evaluation): fixed, the centres of ``num_views`` equal runs of the sequence, so
    the views cover it evenly and the choice is reproducible. ``random`` (training): distinct
    indices drawn with ``generator`` (a ``numpy.random.Generator``, a ``torch.Generator`` or a
    seed; None: fresh entropy)."""
    if num_keyframes < 0 or num_views < 0:
        raise ValueError(f"counts must be >= 0, got {num_keyframes} keyframes, {num_views} views")
    n, v = int(num_keyframes), min(int(num_views), int(num_keyframes))
    if mode == "spread":
        return np.floor((np.arange(v) + 0.5) * n / max(v, 1)).astype(np.int64)
    if mode == "random":
        if isinstance(generator, torch.Generator):
            pick = torch.randperm(n, generator=generator)[:v].numpy()
        else:
            pick = np.random.default_rng(generator).choice(n, v, replace=False)
        return np.sort(pick).astype(np.int64)
    raise ValueError(f"view selection mode must be 'spread' or 'random', got {mode!r}")


def coverage_views(visible: Sequence[np.ndarray], num_views: int, num_items: int) -> np.ndarray:
    """Indices (sorted, int64) of ``min(num_views, len(visible))`` keyframes chosen greedily to
    see the most items (voxels) together: each pick is the keyframe that adds the most items not
    yet seen (ties: the earliest keyframe), so 5 views cover the scene as far as 5 can, where an
    even spread over time can spend views on one wall the camera lingered at. ``visible[k]``: the
    item ids (in ``0..num_items-1``) keyframe ``k`` sees. Once every item is seen, the remaining
    picks go to the keyframes that see the most items, which adds second looks where they count."""
    v = min(int(num_views), len(visible))
    if v < 0 or num_items < 0:
        raise ValueError(f"counts must be >= 0, got {num_views} views, {num_items} items")
    sets = [np.unique(np.asarray(s, np.int64)) for s in visible]
    seen = np.zeros(int(num_items), bool)
    picked: list[int] = []
    for _ in range(v):
        gain = np.array([-1 if k in picked else int((~seen[s]).sum()) for k, s in enumerate(sets)])
        if gain.max() <= 0:  # nothing new to see: the largest views not yet picked
            gain = np.array([-1 if k in picked else len(s) for k, s in enumerate(sets)])
        k = int(np.argmax(gain))  # first maximum: the earliest keyframe on ties
        picked.append(k)
        seen[sets[k]] = True
    return np.sort(np.asarray(picked, np.int64))


def _nearest_rows_cols(src_hw: tuple[int, int], dst_hw: tuple[int, int]):
    """Source row / column of each destination pixel for a nearest resize that keeps pixel
    centres at integers (the convention of ``PinholeCamera.scaled``): destination pixel ``j``
    has its centre at source coordinate ``(j + 0.5) * src / dst - 0.5``."""
    (sh, sw), (dh, dw) = src_hw, dst_hw
    rows = np.minimum(np.floor((np.arange(dh) + 0.5) * sh / dh), sh - 1).astype(np.int64)
    cols = np.minimum(np.floor((np.arange(dw) + 0.5) * sw / dw), sw - 1).astype(np.int64)
    return rows, cols


def make_views(labels_nyu40: np.ndarray, probabilities: np.ndarray | None, poses: np.ndarray,
               camera: PinholeCamera, depth: np.ndarray | None, config: NetworkConfig) -> Views:
    """``Views`` of V keyframes for ``config``'s network: label maps (V, H, W) NYU40 ids (0 =
    unsegmented), probability maps (V, H, W) or None, camera-to-world ``poses`` (V, 4, 4), the
    maps' ``camera`` (H x W), z-depth (V, H, W) m or None (no depth test). Maps are resized to
    ``config.image_size`` by nearest neighbour (labels and their probabilities stay paired, depth
    is not blended across edges) and K is scaled to match."""
    labels = np.asarray(labels_nyu40)
    if labels.ndim != 3:
        raise ValueError(f"label maps must be (V, H, W), got {labels.shape}")
    v, h, w = labels.shape
    if (h, w) != (camera.height, camera.width):
        raise ValueError(f"label maps are {w}x{h} but the camera is {camera.width}x{camera.height}")
    poses = np.asarray(poses, np.float64)
    if poses.shape != (v, 4, 4) or not np.isfinite(poses).all():
        raise ValueError(f"poses must be finite (V={v}, 4, 4), got {poses.shape}")
    th, tw = config.image_size
    rows, cols = _nearest_rows_cols((h, w), (th, tw))

    def resize(maps, what):
        if maps is None:
            return None
        m = np.asarray(maps)
        if m.shape != labels.shape:
            raise ValueError(f"{what} maps {m.shape} do not match the label maps {labels.shape}")
        return m[:, rows][:, :, cols]

    K = camera.scaled(tw, th).K
    probs, dep = resize(probabilities, "probability"), resize(depth, "depth")
    return Views.from_semantic(
        torch.as_tensor(resize(labels, "label").astype(np.int64)),
        None if probs is None else torch.as_tensor(probs.astype(np.float32)),
        torch.as_tensor(poses), torch.as_tensor(K),
        depth=None if dep is None else torch.as_tensor(dep.astype(np.float32)),
        mode=config.semantic_encoding, num_classes=config.num_semantic_classes)


__all__ = ["IGNORE_INDEX", "NUM_TRAIN_CLASSES", "VoxelInput", "make_views", "nyu40_to_train_ids",
           "point_targets", "select_views", "coverage_views", "train_ids_to_nyu40", "voxel_targets",
           "voxelize_points"]
