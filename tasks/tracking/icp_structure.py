"""Manhattan structure for the ICP tracker: a drift-free rotation prior from dominant plane normals.

Indoor scenes are mostly built of three mutually perpendicular plane directions (floor and
ceiling, two wall directions): the Manhattan frame, the structure Manhattan-SLAM (the paper's
tracker) uses as parallel / perpendicular plane constraints. Here it is estimated once, in the
world frame, from the normal map of a keyframe; every later frame's normals, rotated into the
world by the ICP estimate, are clustered on the axes they lie near, and the cluster directions
must map onto their axes: a constraint on the absolute rotation that does not accumulate drift.
It enters ICP's Gauss-Newton as extra rotation rows (``manhattan_normal_equations``).

A second, relative form (``extract_planes``, ``plane_normal_equations``): the dominant planes of
the frame and of its keyframe, matched under the current estimate, give same-plane (normal and
offset), parallel and perpendicular residuals.

Normals are taken from a coarse pyramid level (80x60 by default): clustering needs directions,
not resolution. Conventions as in ``tasks.tracking.icp_tracker`` (camera-to-world rotations, OpenCV axes).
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


# --------------------------------------------------------------------------- planes
@dataclass
class Plane:
    """A dominant plane of one frame, in its camera frame: unit ``normal`` facing the camera and
    ``offset`` d with normal . x + d = 0 (d > 0: the distance to the camera), ``share`` of the
    frame's valid normals on it."""

    normal: np.ndarray
    offset: float
    share: float


def extract_planes(
    V: np.ndarray, N: np.ndarray, angle_deg: float = 10.0, offset_m: float = 0.03, min_share: float = 0.05,
    max_directions: int = 3,
) -> list[Plane]:
    """Dominant planes of a vertex / normal map (a coarse pyramid level: 80x60 is plenty): up to
    ``max_directions`` normal directions (most populated first), each split by facing sign and by
    offset (a 1D mode search with an ``offset_m`` window); planes with fewer than ``min_share`` of
    the valid normals are dropped."""
    n_all = N.reshape(-1, 3).astype(np.float64)
    ok = np.any(n_all != 0.0, axis=1) & (V.reshape(-1, 3)[:, 2] > 0)
    n, p = n_all[ok], V.reshape(-1, 3)[ok].astype(np.float64)
    if len(n) < 50:
        return []
    total = len(n)
    cos_tol = math.cos(math.radians(angle_deg))
    rng = np.random.default_rng(0)
    free = np.ones(len(n), bool)
    planes: list[Plane] = []
    for _ in range(max_directions):
        d, count = _dominant_direction(n[free], cos_tol, rng)
        if d is None or count < min_share * total:
            break
        dots = n @ d
        for sign in (1.0, -1.0):
            members = free & (sign * dots > cos_tol)
            normal = sign * d
            offs = -(p[members] @ normal)
            idx = np.flatnonzero(members)
            while len(offs) >= min_share * total:
                hist_edges = np.arange(offs.min(), offs.max() + offset_m, offset_m)
                if len(hist_edges) < 2:
                    hist_edges = np.array([offs.min(), offs.min() + offset_m])
                counts, edges = np.histogram(offs, bins=hist_edges)
                centre = 0.5 * (edges[np.argmax(counts)] + edges[np.argmax(counts) + 1])
                near = np.abs(offs - centre) < offset_m
                centre = float(np.median(offs[near]))
                near = np.abs(offs - centre) < offset_m
                if near.sum() < min_share * total:
                    break
                planes.append(Plane(normal.copy(), centre, float(near.sum()) / total))
                free[idx[near]] = False
                offs, idx = offs[~near], idx[~near]
        free &= np.abs(dots) <= cos_tol  # this direction is used up
    return planes


def plane_normal_equations(
    src: list[Plane], ref: list[Plane], T: np.ndarray, angle_deg: float = 10.0, offset_m: float = 0.05
) -> tuple[np.ndarray, np.ndarray, int]:
    """(H 6x6, g 6, constraints) of plane-to-plane residuals between a frame's planes ``src`` and
    the keyframe's ``ref`` under ``T`` (source -> reference), for the left update T <- exp(xi) T
    (xi = translation, rotation). A source plane moves to n' = R n, d' = d - n'.t. With a
    reference plane parallel to it (within ``angle_deg``): n' - n_r (rotation), plus d' - d_r
    (translation along n_r) when the offsets agree within ``offset_m`` (the same plane);
    perpendicular to it: n' . n_r. Each constraint is weighted by the smaller plane share."""
    H = np.zeros((6, 6))
    g = np.zeros(6)
    m = 0
    cos_tol, sin_tol = math.cos(math.radians(angle_deg)), math.sin(math.radians(angle_deg))
    R, t = T[:3, :3], T[:3, 3]
    for s in src:
        n1 = R @ s.normal
        d1 = s.offset - n1 @ t
        nx = np.array([[0.0, -n1[2], n1[1]], [n1[2], 0.0, -n1[0]], [-n1[1], n1[0], 0.0]])
        for r in ref:
            w = min(s.share, r.share)
            c = float(n1 @ r.normal)
            if c > cos_tol:  # parallel, same facing: d(n')/dw = -[n']x
                J = -nx
                H[3:, 3:] += w * (J.T @ J)
                g[3:] += w * (J.T @ (n1 - r.normal))
                m += 1
                if abs(d1 - r.offset) < offset_m:  # the same plane: d(d')/dv = -n'
                    H[:3, :3] += w * np.outer(n1, n1)
                    g[:3] += w * (-n1) * (d1 - r.offset)
                    m += 1
            elif abs(c) < sin_tol:  # perpendicular: d(n'.n_r)/dw = n' x n_r
                j = np.cross(n1, r.normal)
                H[3:, 3:] += w * np.outer(j, j)
                g[3:] += w * j * c
                m += 1
    return H, g, m
