"""Training-time augmentation of a ``SceneSample`` and its views (``Augment``, ``augment_sample``),
every draw from the training ``torch.Generator``. Moved out of ``tasks/nn/training.py``."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from tasks.nn.network_config import NetworkConfig
from tasks.nn.scene_inputs import IGNORE_INDEX, NUM_TRAIN_CLASSES, VoxelInput
from tasks.nn.train_samples import SceneSample
from tasks.nn.views import Views


@dataclass(frozen=True)
class Augment:
    """Training-time augmentation (MinkowskiNet-style), every draw from the training
    ``torch.Generator`` (so a resumed run stays bit-identical). The defaults are conf/train.yaml's
    ``train.augment``, the shipped checkpoint's recipe (rotation + scale); ``NO_AUGMENT`` is none.

    ``rotate``: a uniform angle in [0, 2 pi) about the vertical (z) axis through the scene's
    centre (mean voxel centre in x, y); ``scale``: a uniform factor in [1 - scale, 1 + scale]
    about the same point on z = 0. Both move the world: the scene's points (``SceneSample.points``
    when kept, else the voxel centres, 2x2x2 sub-points each) and the views' camera-to-world
    poses by the same similarity (camera rotations stay rotations, translations follow, depth is
    multiplied by the scale, intrinsics unchanged: every voxel projects to the same pixel), then
    the points are voxelised again (mean features, majority target). ``color_shift``: a
    per-channel translation uniform in [-color_shift, color_shift] (colours in [0, 1] units);
    ``color_noise``: per-voxel Gaussian noise of that std; ``color_drop``: the probability that
    the scene's voxel colours are all replaced by their mean (geometry and views left to
    classify); colours clamped to [-0.5, 0.5]. ``random_view_count``: each scene gets a uniform
    number of views in 1..num_views instead of num_views."""

    rotate: bool = True
    scale: float = 0.1
    color_shift: float = 0.0
    color_noise: float = 0.0
    color_drop: float = 0.0
    random_view_count: bool = False

    def __post_init__(self) -> None:
        if not (0.0 <= self.scale < 1.0 and self.color_shift >= 0 and self.color_noise >= 0
                and 0.0 <= self.color_drop <= 1.0):
            raise ValueError(f"bad augmentation {self}")

    @property
    def geometric(self) -> bool:
        return self.rotate or self.scale > 0

    @property
    def colour(self) -> bool:
        return self.color_shift > 0 or self.color_noise > 0 or self.color_drop > 0


# No augmentation: the scenes as they are (also the training identity of the runs before it).
NO_AUGMENT = Augment(rotate=False, scale=0.0)


def _uniform(gen: torch.Generator, size: int = 1) -> np.ndarray:
    return torch.rand(size, generator=gen, dtype=torch.float64).numpy()


def _revoxelize(points: np.ndarray, feats: np.ndarray, targets: np.ndarray, voxel_size: float,
                origin: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Voxels (coords (N, 4), mean feats (N, C), majority targets (N,), the voxel row (P,) of
    each point) of points with their features and train ids (``IGNORE_INDEX`` allowed), as
    ``voxelize_points`` / ``voxel_targets`` (ties: the smaller id)."""
    grid = np.floor((points - origin) / voxel_size).astype(np.int64)
    lo = grid.min(axis=0)
    g = grid - lo
    dims = g.max(axis=0) + 1
    keys = (g[:, 0] * dims[1] + g[:, 1]) * dims[2] + g[:, 2]
    uniq, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
    n = len(uniq)
    sums = np.zeros((n, feats.shape[1]))
    np.add.at(sums, inverse, feats)
    out_feats = sums / counts[:, None]
    if feats.shape[1] >= 6:  # normals: renormalised
        nrm = out_feats[:, 3:6]
        length = np.linalg.norm(nrm, axis=1, keepdims=True)
        out_feats[:, 3:6] = np.where(length > 1e-9, nrm / np.maximum(length, 1e-9), 0.0)
    ok = (targets >= 0) & (targets < NUM_TRAIN_CLASSES)
    votes = np.bincount(inverse[ok] * NUM_TRAIN_CLASSES + targets[ok],
                        minlength=n * NUM_TRAIN_CLASSES).reshape(n, NUM_TRAIN_CLASSES)
    out_targets = np.where(votes.sum(axis=1) > 0, votes.argmax(axis=1), IGNORE_INDEX)
    z = uniq % dims[2]
    y = (uniq // dims[2]) % dims[1]
    x = uniq // (dims[2] * dims[1])
    coords = np.stack([np.zeros(n, np.int64), x + lo[0], y + lo[1], z + lo[2]], axis=1)
    return coords, out_feats.astype(np.float32), out_targets.astype(np.int64), inverse.reshape(-1)


def _scene_points(sample: SceneSample, origin: np.ndarray):
    """(points, feats, targets) to re-voxelise: the kept points, else 2x2x2 sub-points per voxel."""
    if sample.points is not None:
        return sample.points
    vs = sample.voxels.voxel_size
    centres = (sample.voxels.coords[:, 1:].astype(np.float64) + 0.5) * vs + origin
    sub = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)]) * (vs / 4)
    pts = (centres[:, None, :] + sub[None]).reshape(-1, 3)
    rep = (lambda a: np.repeat(a, len(sub), axis=0))  # noqa: E731
    return pts, rep(sample.voxels.feats), rep(sample.targets)


def augment_sample(sample: SceneSample, views: Views | None, aug: Augment, config: NetworkConfig,
                   gen: torch.Generator) -> tuple[SceneSample, Views | None]:
    """``sample`` and its ``views`` under one draw of ``aug`` (see ``Augment``); the inputs are
    not modified. Draw order (fixed): angle, scale, colour shift, colour drop, colour noise."""
    if not (aug.geometric or aug.colour):
        return sample, views
    origin = np.asarray(config.sp_block.origin, np.float64)
    coords, feats, targets = sample.voxels.coords, sample.voxels.feats, sample.targets
    point_to_voxel, points = sample.voxels.point_to_voxel, sample.points
    if aug.geometric:
        angle = float(_uniform(gen)[0]) * 2 * np.pi if aug.rotate else 0.0
        s = 1.0 + (2 * float(_uniform(gen)[0]) - 1) * aug.scale if aug.scale > 0 else 1.0
        c, sn = np.cos(angle), np.sin(angle)
        R = np.array([[c, -sn, 0.0], [sn, c, 0.0], [0.0, 0.0, 1.0]])
        vs = sample.voxels.voxel_size
        centre = ((sample.voxels.coords[:, 1:].astype(np.float64) + 0.5) * vs + origin).mean(axis=0)
        centre[2] = 0.0
        pts, pfeats, ptargets = _scene_points(sample, origin)
        pts = s * (np.asarray(pts, np.float64) - centre) @ R.T + centre
        pfeats = np.asarray(pfeats, np.float64)
        if pfeats.shape[1] >= 6:
            pfeats = pfeats.copy()
            pfeats[:, 3:6] = pfeats[:, 3:6] @ R.T
        coords, feats, targets, inverse = _revoxelize(pts, pfeats, np.asarray(ptargets, np.int64),
                                                      vs, origin)
        # kept points stay the scene's surface (SurfacePoints); sub-points of voxels do not
        point_to_voxel, points = ((inverse, (pts, pfeats, ptargets)) if sample.points is not None
                                  else (np.arange(len(coords)), None))
        if views is not None:
            Rt = torch.as_tensor(R, dtype=views.poses.dtype)
            ct = torch.as_tensor(centre, dtype=views.poses.dtype)
            poses = views.poses.clone()
            poses[:, :3, :3] = Rt @ views.poses[:, :3, :3]
            poses[:, :3, 3] = s * (views.poses[:, :3, 3] - ct) @ Rt.T + ct
            depth = None if views.depth is None else views.depth * s
            views = Views(views.images, views.labels, poses, views.intrinsics, depth, views.batch)
    if aug.colour:
        feats = feats.copy()
        rgb = feats[:, :3].astype(np.float64)
        if aug.color_shift > 0:
            rgb = rgb + (2 * _uniform(gen, 3) - 1) * aug.color_shift
        if aug.color_drop > 0 and float(_uniform(gen)[0]) < aug.color_drop:
            rgb = np.broadcast_to(rgb.mean(axis=0), rgb.shape).copy()
        if aug.color_noise > 0:
            rgb = rgb + aug.color_noise * torch.randn(rgb.shape, generator=gen,
                                                      dtype=torch.float64).numpy()
        feats[:, :3] = np.clip(rgb, -0.5, 0.5).astype(np.float32)
    vox = VoxelInput(coords, feats, point_to_voxel, sample.voxels.voxel_size, sample.voxels.origin)
    return SceneSample(sample.name, vox, targets, sample.keyframes, points=points), views
