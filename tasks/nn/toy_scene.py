"""A synthetic box room for the network's tests and benchmarks: voxels with colours and labels,
and views (semantic images, ray-cast depth, poses) of it. No files, no randomness beyond a seed.

The room is an axis-aligned box (floor z = 0, ceiling z = height) holding axis-aligned boxes
(furniture). Surface points are sampled on a grid of ``spacing`` metres, jittered, and voxelised
with ``voxelize`` (origin 0). Views look from inside the room at points on its walls; depth is
z-depth from an exact ray cast; the label image holds the NYU40 id of the surface hit, except
the ceiling, left unlabelled (0) so that B_k masks have holes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from tasks.segmentation.labels import NYU40_ID, NYU40_PALETTE, SCANNET20_IDS
from tasks.nn.sparse import SparseTensor, voxelize
from tasks.nn.sp_block import Views

WALL, FLOOR, CEILING = NYU40_ID["wall"], NYU40_ID["floor"], NYU40_ID["ceiling"]
FURNITURE = (NYU40_ID["table"], NYU40_ID["cabinet"], NYU40_ID["bed"], NYU40_ID["chair"])


@dataclass
class ToyScene:
    voxels: SparseTensor  # colour features (N, 3) in [0, 1]
    targets: torch.Tensor  # (N,) ScanNet-20 train ids 0..19, -100 = ignore
    views: Views | None  # None for num_views = 0
    room: tuple
    boxes: list


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> torch.Tensor:
    """Camera-to-world 4x4 (OpenCV axes: x right, y down, z forward) at ``eye`` facing
    ``target``."""
    eye, target, up = (torch.as_tensor(a, dtype=torch.float64) for a in (eye, target, up))
    f = target - eye
    f = f / f.norm()
    r = torch.linalg.cross(f, up)
    r = r / r.norm()
    d = torch.linalg.cross(f, r)
    T = torch.eye(4, dtype=torch.float64)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = r, d, f, eye
    return T


def box_surface_points(lo, hi, spacing: float, gen: torch.Generator, skip_bottom: bool = False
                       ) -> tuple[torch.Tensor, torch.Tensor]:
    """Points on the faces of box [lo, hi] and each point's face (0..5: -x, +x, -y, +y, -z,
    +z)."""
    lo, hi = torch.as_tensor(lo, dtype=torch.float64), torch.as_tensor(hi, dtype=torch.float64)
    pts, face = [], []
    for axis in range(3):
        a, b = [i for i in range(3) if i != axis]
        na = max(int(math.ceil((hi[a] - lo[a]) / spacing)), 1)
        nb = max(int(math.ceil((hi[b] - lo[b]) / spacing)), 1)
        ga = torch.linspace(float(lo[a]), float(hi[a]), na + 1, dtype=torch.float64)
        gb = torch.linspace(float(lo[b]), float(hi[b]), nb + 1, dtype=torch.float64)
        ma, mb = torch.meshgrid(ga, gb, indexing="ij")
        for side, val in enumerate((lo[axis], hi[axis])):
            if skip_bottom and axis == 2 and side == 0:
                continue
            p = torch.empty(ma.numel(), 3, dtype=torch.float64)
            p[:, a], p[:, b], p[:, axis] = ma.reshape(-1), mb.reshape(-1), val
            pts.append(p)
            face.append(torch.full((p.shape[0],), 2 * axis + side))
    p, face = torch.cat(pts), torch.cat(face)
    # jitter within each face's plane only, so that a face fills one voxel layer
    jitter = (torch.rand(p.shape, generator=gen, dtype=torch.float64) - 0.5) * 0.2 * spacing
    normal_axis = torch.div(face, 2, rounding_mode="floor")
    jitter[torch.arange(p.shape[0]), normal_axis] = 0
    return p + jitter, face


def ray_cast_depth(pose: torch.Tensor, K: torch.Tensor, h: int, w: int, room, boxes
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """z-depth (h, w) float32 and NYU40 label (h, w) of the surface hit by each pixel's ray (from
    inside the room; ``boxes`` are (lo, hi, label) furniture)."""
    pose, K = pose.double(), K.double()
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float64),
                          torch.arange(w, dtype=torch.float64), indexing="ij")
    d_cam = torch.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1],
                         torch.ones_like(u)], -1).reshape(-1, 3)
    d = d_cam @ pose[:3, :3].T  # world direction with camera z = 1, so t = z-depth
    o = pose[:3, 3]
    safe = torch.where(d.abs() < 1e-12, torch.full_like(d, 1e-12), d)
    lo, hi = (torch.as_tensor(a, dtype=torch.float64) for a in room)
    t1, t2 = (lo - o) / safe, (hi - o) / safe
    t_axis = torch.maximum(t1, t2)  # exit distance per axis
    t, axis = t_axis.min(1)
    ceiling = (axis == 2) & (d[:, 2] > 0)
    label = torch.where(axis == 2, torch.full_like(axis, FLOOR), torch.full_like(axis, WALL))
    label = torch.where(ceiling, torch.full_like(axis, 0), label)
    for blo, bhi, lab in boxes:
        blo, bhi = (torch.as_tensor(a, dtype=torch.float64) for a in (blo, bhi))
        b1, b2 = (blo - o) / safe, (bhi - o) / safe
        near = torch.minimum(b1, b2).max(1).values
        far = torch.maximum(b1, b2).min(1).values
        hit = (near <= far) & (near > 0) & (near < t)
        t = torch.where(hit, near, t)
        label = torch.where(hit, torch.full_like(label, lab), label)
    return t.reshape(h, w).float(), label.reshape(h, w)


def make_toy_scene(voxel_size: float = 0.1, num_views: int = 3, image_hw=(48, 64),
                   room=((0.0, 0.0, 0.0), (4.0, 3.0, 2.5)), seed: int = 0,
                   spacing: float | None = None, furniture: int = 3) -> ToyScene:
    """The room with ``furniture`` boxes, voxelised at ``voxel_size`` (points every
    ``spacing``, default voxel_size / 2), and ``num_views`` views of ``image_hw``."""
    gen = torch.Generator().manual_seed(seed)
    spacing = spacing or voxel_size / 2
    (x0, y0, z0), (x1, y1, z1) = room
    sx, sy = x1 - x0, y1 - y0
    templates = [((0.35, 0.3), (0.6, 0.55), 0.75), ((0.05, 0.7), (0.2, 0.95), 1.8),
                 ((0.65, 0.05), (0.95, 0.4), 0.5), ((0.15, 0.15), (0.3, 0.3), 0.9)]
    boxes = []
    for j, ((a0, b0), (a1, b1), top) in enumerate(templates[:furniture]):
        boxes.append(((x0 + a0 * sx, y0 + b0 * sy, z0), (x0 + a1 * sx, y0 + b1 * sy, z0 + top),
                      FURNITURE[j % len(FURNITURE)]))
    pts, face = box_surface_points(room[0], room[1], spacing, gen)
    labels = torch.where(face == 4, FLOOR, torch.where(face == 5, CEILING, WALL))
    all_pts, all_lab = [pts], [labels]
    for blo, bhi, lab in boxes:
        p, _ = box_surface_points(blo, bhi, spacing, gen, skip_bottom=True)
        all_pts.append(p)
        all_lab.append(torch.full((p.shape[0],), lab))
    pts, labels = torch.cat(all_pts), torch.cat(all_lab)
    # drop wall/floor points hidden inside furniture
    inside = torch.zeros(pts.shape[0], dtype=torch.bool)
    for blo, bhi, lab in boxes:
        blo, bhi = torch.tensor(blo), torch.tensor(bhi)
        inside |= ((pts > blo + 1e-6) & (pts < bhi - 1e-6)).all(1) & (labels != lab)
    pts, labels = pts[~inside], labels[~inside]
    colour = torch.as_tensor(NYU40_PALETTE, dtype=torch.float64)[labels] / 255.0
    onehot = torch.nn.functional.one_hot(labels, 41).double()
    vox = voxelize(pts.float(), voxel_size, feats=torch.cat([colour, onehot], 1).float())
    feats = vox.tensor.feats
    vox_label = feats[:, 3:].argmax(1)
    train_id = torch.full((41,), -100, dtype=torch.long)
    train_id[list(SCANNET20_IDS)] = torch.arange(len(SCANNET20_IDS))
    voxels = SparseTensor(feats[:, :3].contiguous(), vox.tensor.coords)
    views = make_views(num_views, image_hw, room, boxes, gen) if num_views > 0 else None
    return ToyScene(voxels, train_id[vox_label], views, room, boxes)


def make_views(num_views: int, image_hw, room, boxes, gen: torch.Generator,
               batch: int = 0) -> Views:
    """Cameras at 1.2-1.6 m height near the room centre looking at points on the walls, 0.6 rad
    apart (at most 2 pi / V), aimed down at 0.6 m except every third (k % 3 == 2), aimed up at
    2.2 m; a ScanNet-like field of view (fx = 0.9 W); depth and labels by ray casting."""
    h, w = image_hw
    lo, hi = torch.tensor(room[0], dtype=torch.float64), torch.tensor(room[1], dtype=torch.float64)
    centre, size = (lo + hi) / 2, hi - lo
    K = torch.tensor([[0.9 * w, 0, (w - 1) / 2], [0, 0.9 * w, (h - 1) / 2], [0, 0, 1]],
                     dtype=torch.float64)
    poses, depths, labels = [], [], []
    step = min(2 * math.pi / max(num_views, 1), 0.6)  # neighbours overlap (~1 rad field of view)
    for k in range(num_views):
        ang = step * k + float(torch.rand(1, generator=gen)) * 0.2
        eye = centre + torch.tensor([0.15 * size[0] * math.cos(ang + 2.0),
                                     0.15 * size[1] * math.sin(ang + 2.0), 0.0])
        eye[2] = lo[2] + 1.2 + 0.4 * float(torch.rand(1, generator=gen))
        target = centre + torch.tensor([0.5 * size[0] * math.cos(ang),
                                        0.5 * size[1] * math.sin(ang), 0.0])
        target[2] = lo[2] + (2.2 if k % 3 == 2 else 0.6)  # every third view sees the ceiling
        pose = look_at(eye, target)
        d, lab = ray_cast_depth(pose, K, h, w, room, boxes)
        poses.append(pose.float())
        depths.append(d)
        labels.append(lab)
    labels = torch.stack(labels)
    probs = torch.where(labels > 0, 0.9, 0.0)
    return Views.from_semantic(labels, probs, torch.stack(poses), K.float(), torch.stack(depths),
                               batch=torch.full((num_views,), batch, dtype=torch.long))


__all__ = ["ToyScene", "box_surface_points", "look_at", "make_toy_scene", "make_views",
           "ray_cast_depth"]
