"""The views the SP-Block reads and the projection rules it applies to them (moved out of
``tasks/nn/sp_block.py``, whose module docstring states the rules: B_k membership, pixel
centres at integers, intrinsics scaled to a feature map, bilinear sampling clamped to the map).

``Views`` (encoded semantic images, label maps, poses, intrinsics, depth, scene index per view),
``SurfacePoints`` (the mesh vertices inside the stride-1 voxels), ``scale_intrinsics``,
``voxel_centres``, ``project_to_view`` (one view's B_k) and ``sample_features``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from tasks.nn.resnet18_pyramid import encode_semantic_image


@dataclass
class Views:
    """V views of one or more scenes.

    ``images`` (V, C, H, W) float: encoded semantic images (``encode_semantic_image``);
    ``labels`` (V, H, W) int: R*_k, > 0 = segmented; ``poses`` (V, 4, 4) camera-to-world (m);
    ``intrinsics`` (V, 3, 3) or (3, 3) at H x W; ``depth`` (V, H, W) z-depth in m (0 = invalid)
    or None (no depth test); ``batch`` (V,) the scene (voxel batch index) of each view, None = 0.
    """

    images: torch.Tensor
    labels: torch.Tensor
    poses: torch.Tensor
    intrinsics: torch.Tensor
    depth: torch.Tensor | None = None
    batch: torch.Tensor | None = None

    def __post_init__(self) -> None:
        v, _, h, w = self.images.shape
        if self.intrinsics.dim() == 2:
            self.intrinsics = self.intrinsics.expand(v, 3, 3)
        if self.batch is None:
            self.batch = torch.zeros(v, dtype=torch.long, device=self.images.device)
        shapes = {"labels": (self.labels, (v, h, w)), "poses": (self.poses, (v, 4, 4)),
                  "intrinsics": (self.intrinsics, (v, 3, 3)), "batch": (self.batch, (v,))}
        if self.depth is not None:
            shapes["depth"] = (self.depth, (v, h, w))
        for name, (t, want) in shapes.items():
            if tuple(t.shape) != want:
                raise ValueError(f"Views.{name} has shape {tuple(t.shape)}, expected {want}")

    def __len__(self) -> int:
        return int(self.images.shape[0])

    @property
    def image_size(self) -> tuple[int, int]:
        return int(self.images.shape[2]), int(self.images.shape[3])

    def to(self, device) -> "Views":
        mv = (lambda t: None if t is None else t.to(device))  # noqa: E731
        return Views(mv(self.images), mv(self.labels), mv(self.poses), mv(self.intrinsics),
                     mv(self.depth), mv(self.batch))

    def select(self, index) -> "Views":
        """The views at ``index`` (a list / tensor of view indices)."""
        idx = torch.as_tensor(index, dtype=torch.long, device=self.images.device)
        pick = (lambda t: None if t is None else t[idx])  # noqa: E731
        return Views(pick(self.images), pick(self.labels), pick(self.poses),
                     pick(self.intrinsics), pick(self.depth), pick(self.batch))

    @classmethod
    def from_semantic(cls, labels, probs, poses, intrinsics, depth=None, batch=None,
                      mode: str = "onehot", num_classes: int = 41) -> "Views":
        """Views from label maps (V, H, W) and probability maps (V, H, W) (or None)."""
        labels = torch.as_tensor(labels).long()
        images = encode_semantic_image(labels, probs, num_classes=num_classes, mode=mode)
        as_t = (lambda t: None if t is None else torch.as_tensor(t).to(labels.device))  # noqa
        return cls(images, labels, as_t(poses).float(), as_t(intrinsics).float(),
                   None if depth is None else as_t(depth).float(), as_t(batch))


@dataclass
class SurfacePoints:
    """Points on the reconstructed surface inside the stride-1 voxels (the mesh vertices the
    voxels were made from): ``points`` (P, 3) world (m), ``rows`` (P,) int64 the voxel row (into
    the voxel tensor, whose batch index the point shares) of each point."""

    points: torch.Tensor
    rows: torch.Tensor

    def __post_init__(self) -> None:
        if self.points.dim() != 2 or self.points.shape[1] != 3 or self.rows.shape != self.points.shape[:1]:
            raise ValueError(f"SurfacePoints: points {tuple(self.points.shape)} and rows "
                             f"{tuple(self.rows.shape)} must be (P, 3) and (P,)")


def scale_intrinsics(K: torch.Tensor, sx: float, sy: float, alignment: str = "resize"
                     ) -> torch.Tensor:
    """K (..., 3, 3) of an image scaled by (sx, sy): ``resize``: ``cx' = (cx + 0.5) sx - 0.5``
    (integer pixel centres kept, as ``PinholeCamera.scaled``); ``stride``: ``cx' = cx sx``."""
    K = K.clone()
    half = 0.5 if alignment == "resize" else 0.0
    K[..., 0, 0] *= sx
    K[..., 1, 1] *= sy
    K[..., 0, 2] = (K[..., 0, 2] + half) * sx - half
    K[..., 1, 2] = (K[..., 1, 2] + half) * sy - half
    return K


def voxel_centres(coords: torch.Tensor, stride: int, voxel_size: float,
                  origin=(0.0, 0.0, 0.0)) -> torch.Tensor:
    """World centres (N, 3) float64 of voxels ``coords`` (N, 4) at tensor ``stride``."""
    org = torch.as_tensor(origin, dtype=torch.float64, device=coords.device)
    return org + (coords[:, 1:].double() + stride / 2.0) * voxel_size


def project_to_view(centres: torch.Tensor, pose: torch.Tensor, K: torch.Tensor,
                    labels: torch.Tensor, depth: torch.Tensor | None, tolerance: float,
                    min_depth: float) -> tuple[torch.Tensor, torch.Tensor]:
    """B_k of one view: indices (M,) into ``centres`` (N, 3) world (m) passing the tests of the
    module docstring, and their camera-frame points (M, 3) float64."""
    pose, K = pose.double(), K.double()
    R, t = pose[:3, :3], pose[:3, 3]
    cam = (centres - t) @ R  # R^T (p - t), row vectors
    z = cam[:, 2]
    zs = torch.where(z > min_depth, z, torch.ones_like(z))
    u = K[0, 0] * cam[:, 0] / zs + K[0, 2]
    v = K[1, 1] * cam[:, 1] / zs + K[1, 2]
    h, w = labels.shape
    ui, vi = torch.floor(u + 0.5), torch.floor(v + 0.5)
    ok = (z > min_depth) & (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h)
    idx = ok.nonzero(as_tuple=True)[0]
    pix = vi[idx].long() * w + ui[idx].long()
    keep = labels.reshape(-1)[pix] > 0
    if depth is not None:
        d = depth.reshape(-1)[pix].double()
        keep &= (d > 0) & ((z[idx] - d).abs() <= tolerance)
    idx = idx[keep]
    return idx, cam[idx]


def sample_features(fmap: torch.Tensor, u: torch.Tensor, v: torch.Tensor,
                    mode: str = "bilinear") -> torch.Tensor:
    """Rows (M, C) of ``fmap`` (C, h, w) at pixel coordinates (u, v) (M,) (centres at integers;
    clamped to the map)."""
    c, h, w = fmap.shape
    flat = fmap.reshape(c, h * w)
    u, v = u.clamp(0, w - 1), v.clamp(0, h - 1)
    if mode == "nearest":
        ui, vi = torch.floor(u + 0.5).long(), torch.floor(v + 0.5).long()
        return flat[:, vi * w + ui].t()
    u0 = torch.floor(u).clamp(max=max(w - 2, 0))
    v0 = torch.floor(v).clamp(max=max(h - 2, 0))
    du, dv = (u - u0).to(fmap.dtype), (v - v0).to(fmap.dtype)
    u0, v0 = u0.long(), v0.long()
    u1, v1 = (u0 + 1).clamp(max=w - 1), (v0 + 1).clamp(max=h - 1)
    out = (flat[:, v0 * w + u0] * ((1 - du) * (1 - dv)) + flat[:, v0 * w + u1] * (du * (1 - dv))
           + flat[:, v1 * w + u0] * ((1 - du) * dv) + flat[:, v1 * w + u1] * (du * dv))
    return out.t()
