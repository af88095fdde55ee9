"""Geometry kernels of the synthetic rooms: oriented boxes, 2D polygons, dense triangle patches.

Units are metres. World frame of a room: z up, floor at z = 0. Every solid of the generator is an
oriented box (``OBB``) or lies inside one (cylinders, ellipsoids and sheets are tested by their
bounding box, which is conservative), so "no interpenetration" is a box-box test.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np


@dataclass(frozen=True)
class OBB:
    """An oriented box: ``center`` (3,), ``R`` (3, 3) whose columns are the box axes, ``half`` (3,)."""

    center: np.ndarray
    R: np.ndarray
    half: np.ndarray

    def corners(self) -> np.ndarray:
        s = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], dtype=np.float64)
        return self.center + (s * self.half) @ self.R.T

    def contains(self, pts: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """(N,) bool: points strictly inside the box grown by ``margin`` (negative shrinks)."""
        local = (np.asarray(pts, dtype=np.float64) - self.center) @ self.R
        return np.all(np.abs(local) < self.half + margin, axis=-1)

    def transformed(self, T: np.ndarray) -> "OBB":
        return OBB(T[:3, :3] @ self.center + T[:3, 3], T[:3, :3] @ self.R, self.half)

    def zrange(self) -> tuple[float, float]:
        ext = np.abs(self.R[2]) @ self.half
        return float(self.center[2] - ext), float(self.center[2] + ext)


def stack_obbs(boxes: list[OBB]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Arrays (K, 3), (K, 3, 3), (K, 3) of a list of boxes, for the vectorised tests."""
    if not boxes:
        return np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros((0, 3))
    return (np.stack([b.center for b in boxes]), np.stack([b.R for b in boxes]), np.stack([b.half for b in boxes]))


def obb_overlap(ca, Ra, ha, cb, Rb, hb, tol: float = 5e-4) -> np.ndarray:
    """Separating-axis test of box pairs (broadcast over a leading axis): True where the volumes
    overlap by more than ``tol`` (both boxes shrunk by ``tol``, so touching boxes do not overlap)."""
    ha = np.maximum(np.asarray(ha) - tol, 0.0)
    hb = np.maximum(np.asarray(hb) - tol, 0.0)
    R = np.einsum("...ji,...jk->...ik", Ra, Rb)  # B's axes in A's frame
    t = np.einsum("...ji,...j->...i", Ra, np.asarray(cb) - np.asarray(ca))
    A = np.abs(R) + 1e-9
    sep = np.zeros(np.broadcast_shapes(t.shape[:-1], hb.shape[:-1]), dtype=bool)
    for i in range(3):
        sep |= np.abs(t[..., i]) > ha[..., i] + (hb * A[..., i, :]).sum(-1)
    for j in range(3):
        sep |= np.abs((t * R[..., :, j]).sum(-1)) > (ha * A[..., :, j]).sum(-1) + hb[..., j]
    for i in range(3):
        i1, i2 = (i + 1) % 3, (i + 2) % 3
        for j in range(3):
            j1, j2 = (j + 1) % 3, (j + 2) % 3
            ra = ha[..., i1] * A[..., i2, j] + ha[..., i2] * A[..., i1, j]
            rb = hb[..., j1] * A[..., i, j2] + hb[..., j2] * A[..., i, j1]
            sep |= np.abs(t[..., i2] * R[..., i1, j] - t[..., i1] * R[..., i2, j]) > ra + rb
    return ~sep


def yaw_matrix(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def pose_matrix(R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


# ---------------------------------------------------------------- 2D polygons (room footprints)


def polygon_area(poly: np.ndarray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def points_in_polygon(pts: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """(N,) bool, even-odd rule."""
    pts = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
    x, y = pts[:, 0:1], pts[:, 1:2]
    x0, y0 = poly[:, 0], poly[:, 1]
    x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
    cond = (y0 > y) != (y1 > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        xint = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
    return (np.sum(cond & (x < xint), axis=1) % 2) == 1


def distance_to_polygon_edges(pts: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """(N,) distance of 2D points to the polygon boundary."""
    p = np.asarray(pts, dtype=np.float64).reshape(-1, 1, 2)
    a, b = poly[None], np.roll(poly, -1, axis=0)[None]
    ab = b - a
    t = np.clip(((p - a) * ab).sum(-1) / (ab * ab).sum(-1), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[..., None] * ab), axis=-1).min(axis=1)


def segments_intersect(p, q, a, b) -> bool:
    """Proper intersection of 2D segments pq and ab."""

    def cross(o, u, v):
        return (u[0] - o[0]) * (v[1] - o[1]) - (u[1] - o[1]) * (v[0] - o[0])

    d1, d2, d3, d4 = cross(a, b, p), cross(a, b, q), cross(p, q, a), cross(p, q, b)
    return (d1 * d2 < 0) and (d3 * d4 < 0)


def footprint_inside_polygon(corners2d: np.ndarray, poly: np.ndarray) -> bool:
    """A convex 2D footprint (4 corners, in order) lies inside the polygon: all corners inside, no
    polygon vertex inside it, no edge crossing."""
    if not points_in_polygon(corners2d, poly).all():
        return False
    rect_closed = np.vstack([corners2d, corners2d[:1]])
    if points_in_polygon(poly, corners2d).any():
        return False
    n = len(poly)
    for i in range(4):
        for k in range(n):
            if segments_intersect(rect_closed[i], rect_closed[i + 1], poly[k], poly[(k + 1) % n]):
                return False
    return True


def triangulate_polygon(poly: np.ndarray) -> np.ndarray:
    """Ear-clipping triangulation of a simple counter-clockwise polygon: (T, 3) vertex indices."""
    idx = list(range(len(poly)))
    tris = []

    def convex(i0, i1, i2):
        a, b, c = poly[i0], poly[i1], poly[i2]
        return (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]) > 1e-12

    while len(idx) > 3:
        for k in range(len(idx)):
            i0, i1, i2 = idx[k - 1], idx[k], idx[(k + 1) % len(idx)]
            if not convex(i0, i1, i2):
                continue
            others = [j for j in idx if j not in (i0, i1, i2)]
            if others and points_in_polygon(poly[others], poly[[i0, i1, i2]]).any():
                continue
            tris.append((i0, i1, i2))
            idx.pop(k)
            break
        else:
            raise ValueError("polygon is not simple or not counter-clockwise")
    tris.append(tuple(idx))
    return np.asarray(tris, dtype=np.int64)


# ---------------------------------------------------------------- dense patches


@lru_cache(maxsize=4096)
def _grid_faces(nu: int, nv: int) -> np.ndarray:
    i, j = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
    a = (i * (nv + 1) + j).ravel()
    b, c, d = a + nv + 1, a + 1, a + nv + 2
    f = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    f.setflags(write=False)
    return f


def grid_faces(nu: int, nv: int) -> np.ndarray:
    """Triangles (2 nu nv, 3) of a (nu+1) x (nv+1) vertex grid indexed ``i * (nv + 1) + j``."""
    return _grid_faces(nu, nv).copy()


@lru_cache(maxsize=4096)
def _grid_st(nu: int, nv: int) -> tuple[np.ndarray, np.ndarray]:
    s, t = np.meshgrid(np.linspace(0, 1, nu + 1), np.linspace(0, 1, nv + 1), indexing="ij")
    s.setflags(write=False)
    t.setflags(write=False)
    return s, t


def grid_st(nu: int, nv: int) -> tuple[np.ndarray, np.ndarray]:
    """Parameters s, t of shape (nu+1, nv+1) in [0, 1] of a vertex grid (read-only, cached)."""
    return _grid_st(nu, nv)


def grid_counts(len_u: float, len_v: float, max_edge: float) -> tuple[int, int]:
    """Cells per side of a parallelogram-like grid whose cell diagonals stay below ``max_edge``."""
    e = 0.999 * max_edge
    short, long_ = sorted((len_u, len_v))
    ns = max(1, int(np.ceil(short / (e / np.sqrt(2)))))
    a = short / ns
    nl = max(1, int(np.ceil(long_ / np.sqrt(max(e * e - a * a, 1e-12)))))
    return (ns, nl) if len_u <= len_v else (nl, ns)


def subdivided_triangle(a, b, c, max_edge: float) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and faces of triangle abc split into n^2 similar triangles, edges below max_edge."""
    n = max(1, int(np.ceil(max(np.linalg.norm(b - a), np.linalg.norm(c - b), np.linalg.norm(a - c)) / (0.999 * max_edge))))
    ij = [(i, j) for i in range(n + 1) for j in range(n + 1 - i)]
    index = {p: k for k, p in enumerate(ij)}
    ij_arr = np.asarray(ij, dtype=np.float64) / n
    verts = a + np.outer(ij_arr[:, 0], b - a) + np.outer(ij_arr[:, 1], c - a)
    faces = []
    for i in range(n):
        for j in range(n - i):
            faces.append((index[i, j], index[i + 1, j], index[i, j + 1]))
            if i + j + 1 < n:
                faces.append((index[i + 1, j], index[i + 1, j + 1], index[i, j + 1]))
    return verts, np.asarray(faces, dtype=np.int64)


def max_edge_length(vertices: np.ndarray, faces: np.ndarray) -> float:
    if len(faces) == 0:
        return 0.0
    v = vertices[faces]
    return float(np.linalg.norm(v - np.roll(v, 1, axis=1), axis=-1).max())


def remove_degenerate(vertices, faces, *vertex_arrays, min_area: float = 1e-12):
    """Drop zero-area faces and the vertices no face uses; returns (vertices, faces, *arrays)."""
    v = vertices[faces]
    area = 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)
    faces = faces[area > min_area]
    mask = np.zeros(len(vertices), dtype=bool)
    mask[faces.ravel()] = True
    used = np.flatnonzero(mask)
    remap = np.full(len(vertices), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return (vertices[used], remap[faces], *[a[used] for a in vertex_arrays])
