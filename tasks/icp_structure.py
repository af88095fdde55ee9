"""Manhattan structure for the ICP tracker: a drift-free rotation prior from dominant plane normals.

Indoor scenes are mostly built of three mutually perpendicular plane directions (floor and
ceiling, two wall directions): the Manhattan frame, the structure Manhattan-SLAM (the paper's
tracker) uses as parallel / perpendicular plane constraints. Here it is estimated once, in the
world frame, from the normal map of a keyframe; every later frame's normals, rotated into the
world by the ICP estimate, are clustered on the axes they lie near, and the cluster directions
must map onto their axes: a constraint on the absolute rotation that does not accumulate drift.
It enters ICP's Gauss-Newton as extra rotation rows (``manhattan_normal_equations``).

Normals are taken from a coarse pyramid level (80x60 by default): clustering needs directions,
not resolution. Conventions as in ``tasks.icp_tracker`` (camera-to-world rotations, OpenCV axes).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import numpy as np


@dataclass
class AxisCluster:
    """Normals of one frame that lie near a Manhattan axis: mean unit direction in the camera
    frame, the world axis it should map to (sign matched), and the share of normals in it."""

    direction_cam: np.ndarray
    axis_world: np.ndarray
    share: float


def _valid_normals(N: np.ndarray) -> np.ndarray:
    n = N.reshape(-1, 3).astype(np.float64)
    return n[np.any(n != 0.0, axis=1)]


def _dominant_direction(n: np.ndarray, cos_tol: float, rng: np.random.Generator, tries: int = 64):
    """Direction (unit, sign-free) with the most normals within acos(cos_tol), refined as the
    mean of its inliers; (direction, inlier count)."""
    if len(n) == 0:
        return None, 0
    cand = n[rng.choice(len(n), size=min(tries, len(n)), replace=False)]
    support = (np.abs(n @ cand.T) > cos_tol).sum(0)
    d = cand[int(np.argmax(support))]
    for _ in range(3):
        dots = n @ d
        inl = np.abs(dots) > cos_tol
        if not inl.any():
            return None, 0
        m = (n[inl] * np.sign(dots[inl])[:, None]).sum(0)
        d = m / np.linalg.norm(m)
    return d, int((np.abs(n @ d) > cos_tol).sum())


def manhattan_frame(normals_world: np.ndarray, angle_deg: float = 10.0, min_share: float = 0.05) -> Optional[np.ndarray]:
    """3x3 rotation whose columns are the scene's Manhattan axes (world frame), or None.

    ``normals_world``: (..., 3) unit normals (rows of zeros are ignored). The first axis is the
    direction with the most normals within ``angle_deg``; the second the same among normals
    perpendicular to it; the third their cross product. None when either of the first two has
    fewer than ``min_share`` of the normals (a single wall does not fix a frame).
    """
    n = _valid_normals(normals_world)
    if len(n) < 50:
        return None
    rng = np.random.default_rng(0)
    cos_tol = math.cos(math.radians(angle_deg))
    d1, c1 = _dominant_direction(n, cos_tol, rng)
    if d1 is None or c1 < min_share * len(n):
        return None
    perp = n[np.abs(n @ d1) < math.sin(math.radians(angle_deg))]
    d2, c2 = _dominant_direction(perp, cos_tol, rng)
    if d2 is None or c2 < min_share * len(n):
        return None
    d2 = d2 - (d2 @ d1) * d1
    d2 /= np.linalg.norm(d2)
    return np.stack([d1, d2, np.cross(d1, d2)], axis=1)


def axis_clusters(
    normals_cam: np.ndarray, R_wc: np.ndarray, M: np.ndarray, angle_deg: float = 10.0, min_share: float = 0.03
) -> list[AxisCluster]:
    """Clusters of a frame's normals on the Manhattan axes ``M`` (columns, world), assigning each
    normal by its direction under the estimated rotation ``R_wc``; axes with fewer than
    ``min_share`` of the valid normals are left out."""
    n = _valid_normals(normals_cam)
    if len(n) == 0:
        return []
    dots = (n @ R_wc.T) @ M  # (N, 3): cosines with the three axes
    best = np.argmax(np.abs(dots), axis=1)
    cos_best = np.abs(dots[np.arange(len(n)), best])
    ok = cos_best > math.cos(math.radians(angle_deg))
    out = []
    for k in range(3):
        sel = ok & (best == k)
        if sel.sum() < max(min_share * len(n), 10):
            continue
        sign = np.sign(dots[sel, k])
        m = (n[sel] * sign[:, None]).sum(0)
        out.append(AxisCluster(m / np.linalg.norm(m), M[:, k].copy(), float(sel.sum()) / len(n)))
    return out


def manhattan_normal_equations(
    clusters: list[AxisCluster], T: np.ndarray, R_wr: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(H 6x6, g 6) of the residuals e_k = R_wr R(T) d_k - m_k, expressed in the reference frame,
    for the left update T <- exp(xi) T of the source -> reference transform ``T`` (xi =
    translation, rotation). Each cluster is weighted by its share; the caller scales the sum."""
    H = np.zeros((6, 6))
    g = np.zeros(6)
    for c in clusters:
        a = T[:3, :3] @ c.direction_cam  # the cluster direction in the reference frame
        b = R_wr.T @ c.axis_world  # its axis in the reference frame
        ax = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
        J = -ax  # d(exp(w) a)/dw = -[a]x
        H[3:, 3:] += c.share * (J.T @ J)
        g[3:] += c.share * (J.T @ (a - b))
    return H, g
