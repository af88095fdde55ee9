"""Parts (the solids furniture is built of) and their dense triangle meshes.

A ``Part`` lives in its object's local frame (x right, y to the object's front, z up, origin on the
floor under the object's centre). Meshes are built densely (no edge longer than ``max_edge``) so
the ground-truth mesh can be scored per vertex, with per-vertex normals (outward, from the
triangle winding) and texture coordinates in metres. Faces a camera can never see (a leg's top
under a table top, a box's bottom on the floor, a cabinet's back 2 cm from its wall) are culled,
as a scanned mesh would not have them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tasks.synthetic.geometry import OBB, grid_counts, grid_faces, grid_st, remove_degenerate, subdivided_triangle, triangulate_polygon

_AXES = np.eye(3)


@dataclass(frozen=True)
class Part:
    """A solid: ``kind`` box | cylinder | ellipsoid | sheet, inside its bounding box of full size
    ``size`` centred at ``center`` with axes ``R`` (object frame).

    cylinder: axis = part z, elliptic section size[0] x size[1], ``taper`` = top/bottom radius,
    ``caps`` False for an open tube (lamp shade, bin); ellipsoid: ``roundness`` < 1 is boxier
    (cushions); sheet: a surface in the part's x-z plane rippled along y with ``waves`` folds
    (curtains), ``size[1]`` = ripple depth. ``omit``: box faces never built ("+x", "-z", ...).
    """

    kind: str
    center: np.ndarray
    size: np.ndarray
    R: np.ndarray = None  # type: ignore[assignment]
    material: int = 0
    omit: tuple = ()
    taper: float = 1.0
    caps: bool = True
    roundness: float = 1.0
    waves: float = 0.0

    def __post_init__(self):
        object.__setattr__(self, "center", np.asarray(self.center, dtype=np.float64))
        object.__setattr__(self, "size", np.asarray(self.size, dtype=np.float64))
        object.__setattr__(self, "R", np.eye(3) if self.R is None else np.asarray(self.R, dtype=np.float64))

    def obb(self) -> OBB:
        """The bounding box (a frustum widening upward is as wide as its top)."""
        half = self.size / 2
        if self.kind == "cylinder" and self.taper > 1.0:
            half = half * np.array([self.taper, self.taper, 1.0])
        return OBB(self.center, self.R, half)


def box(x0, y0, z0, x1, y1, z1, material: int = 0, **kw) -> Part:
    """An axis-aligned box part from its min and max corners (object frame)."""
    lo, hi = np.array([x0, y0, z0], dtype=np.float64), np.array([x1, y1, z1], dtype=np.float64)
    lo, hi = np.minimum(lo, hi), np.maximum(lo, hi)
    return Part("box", (lo + hi) / 2, hi - lo, material=material, **kw)


def cylinder(x, y, z0, z1, rx, ry=None, material: int = 0, **kw) -> Part:
    ry = rx if ry is None else ry
    return Part("cylinder", (x, y, (z0 + z1) / 2), (2 * rx, 2 * ry, z1 - z0), material=material, **kw)


class MeshBuilder:
    """Collects dense patches of one object in world coordinates."""

    def __init__(self, max_edge: float, T: np.ndarray, cull: tuple | None = None):
        self.e, self.T = max_edge, T
        self.cull = cull  # (centres, Rs, halves, margins) of the solids that can hide a face
        self.v, self.f, self.n, self.uv, self.m = [], [], [], [], []
        self.count = 0

    # -- assembling
    def _add(self, v_obj, faces, n_obj, uv, material):
        R, t = self.T[:3, :3], self.T[:3, 3]
        self.v.append(v_obj @ R.T + t)
        self.n.append(n_obj @ R.T)
        self.uv.append(uv)
        self.f.append(faces + self.count)
        self.m.append(np.full(len(faces), material, dtype=np.int32))
        self.count += len(v_obj)

    def arrays(self):
        if not self.v:
            z = np.zeros((0, 3))
            return z, np.zeros((0, 3), np.int64), z, np.zeros((0, 2)), np.zeros(0, np.int32)
        return (np.concatenate(self.v), np.concatenate(self.f), np.concatenate(self.n), np.concatenate(self.uv), np.concatenate(self.m))

    def hidden(self, pts_obj: np.ndarray, normal_obj: np.ndarray, skip: int) -> bool:
        """True when a flat patch lies on (or within a margin of) another solid, facing into it."""
        if self.cull is None:
            return False
        C, Rs, H, M = self.cull
        R, t = self.T[:3, :3], self.T[:3, 3]
        p = pts_obj @ R.T + t
        n = R @ normal_obj
        probe = p.mean(0)[None] + n[None] * (M[:, None] + 1e-3)  # (K, 3)
        inside_probe = np.all(np.abs(np.einsum("kji,kj->ki", Rs, probe - C)) < H, axis=1)
        local = np.einsum("kji,kpj->kpi", Rs, p[None] - C[:, None])
        inside = np.all(np.abs(local) < (H + M[:, None])[:, None], axis=(1, 2))
        hit = inside & inside_probe
        if 0 <= skip < len(hit):
            hit[skip] = False
        return bool(hit.any())

    # -- flat patches
    def quad(self, o, U, V, normal, material, a_axis=None, b_axis=None):
        """The parallelogram o + sU + tV (object frame), normal side ``normal``; texture
        coordinates are the object-frame coordinates along ``a_axis``, ``b_axis``."""
        o, U, V = (np.asarray(x, dtype=np.float64) for x in (o, U, V))
        nu, nv = grid_counts(np.linalg.norm(U), np.linalg.norm(V), self.e)
        s, t = grid_st(nu, nv)
        v = o + s.reshape(-1, 1) * U + t.reshape(-1, 1) * V
        faces = grid_faces(nu, nv)
        if np.dot(np.cross(U, V), normal) < 0:
            faces = faces[:, [0, 2, 1]]
        a = U / np.linalg.norm(U) if a_axis is None else a_axis
        b = V / np.linalg.norm(V) if b_axis is None else b_axis
        uv = np.stack([v @ a, v @ b], axis=1)
        nrm = np.broadcast_to(np.asarray(normal, dtype=np.float64) / np.linalg.norm(normal), v.shape)
        self._add(v, faces, np.array(nrm), uv, material)

    def polygon(self, pts: np.ndarray, normal, material, a_axis, b_axis):
        """A flat polygon (K, 3) whose 2D projection on (a_axis, b_axis) is counter-clockwise."""
        p2 = np.stack([pts @ a_axis, pts @ b_axis], 1)
        for tri in triangulate_polygon(p2):
            v, faces = subdivided_triangle(pts[tri[0]], pts[tri[1]], pts[tri[2]], self.e)
            if np.dot(np.cross(v[faces[0, 1]] - v[faces[0, 0]], v[faces[0, 2]] - v[faces[0, 0]]), normal) < 0:
                faces = faces[:, [0, 2, 1]]
            uv = np.stack([v @ a_axis, v @ b_axis], axis=1)
            self._add(v, faces, np.tile(np.asarray(normal, dtype=np.float64), (len(v), 1)), uv, material)

    def box(self, part: Part, index: int = -1):
        R, c, h = part.R, part.center, part.size / 2
        for k in range(3):
            i, j = [a for a in range(3) if a != k]
            for sign in (-1.0, 1.0):
                if ("+" if sign > 0 else "-") + "xyz"[k] in part.omit:
                    continue
                n = sign * R[:, k]
                o = c + n * h[k] - R[:, i] * h[i] - R[:, j] * h[j]
                U, V = 2 * h[i] * R[:, i], 2 * h[j] * R[:, j]
                if self.hidden(np.stack([o, o + U, o + V, o + U + V]), n, index):
                    continue
                self.quad(o, U, V, n, part.material, R[:, i], R[:, j])

    # -- curved patches
    def param(self, fn, material, center, sheet_normal=None, degenerate=False):
        """A parametric patch fn(s, t) -> (..., 3) over [0,1]^2 (object frame), refined until no
        edge is longer than the limit; faces oriented away from ``center`` (or along
        ``sheet_normal``); texture coordinates are arc lengths in metres."""
        s, t = grid_st(32, 32)
        P = fn(s, t)
        lu = np.linalg.norm(np.diff(P, axis=0), axis=-1).sum(0).max()
        lv = np.linalg.norm(np.diff(P, axis=1), axis=-1).sum(1).max()
        nu, nv = grid_counts(max(lu, 1e-6), max(lv, 1e-6), self.e)
        for attempt in range(8):
            s, t = grid_st(nu, nv)
            P = fn(s, t)
            v = P.reshape(-1, 3)
            faces = grid_faces(nu, nv)
            tri = v[faces]
            if attempt == 7 or np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=-1).max() <= self.e:
                break
            nu, nv = int(np.ceil(nu * 1.3)), int(np.ceil(nv * 1.3))
        du = np.concatenate([np.zeros((1, nv + 1)), np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=-1), 0)])
        dv = np.concatenate([np.zeros((nu + 1, 1)), np.cumsum(np.linalg.norm(np.diff(P, axis=1), axis=-1), 1)], 1)
        uv = np.stack([du.ravel(), dv.ravel()], axis=1)
        fn_ = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        ref = sheet_normal[None] if sheet_normal is not None else tri.mean(1) - center
        flip = (fn_ * ref).sum(1) < 0
        faces[flip] = faces[flip][:, [0, 2, 1]]
        if degenerate:
            v, faces, uv = remove_degenerate(v, faces, uv)
        vn = np.zeros_like(v)
        tri = v[faces]
        fn_ = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        for k in range(3):
            np.add.at(vn, faces[:, k], fn_)
        vn /= np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-12)
        self._add(v, faces, vn, uv, material)

    def cylinder(self, part: Part, index: int = -1):
        R, c, h = part.R, part.center, part.size / 2

        def pts(scale, t, z):
            a = 2 * np.pi * t
            return c + (scale * h[0] * np.cos(a))[..., None] * R[:, 0] + (scale * h[1] * np.sin(a))[..., None] * R[:, 1] + np.asarray(z)[..., None] * R[:, 2]

        self.param(lambda s, t: pts(1.0 + (part.taper - 1.0) * s, t, (2 * s - 1) * h[2]), part.material, c)
        if part.caps:
            for sign, scale in ((-1.0, 1.0), (1.0, part.taper)):
                n = sign * R[:, 2]
                rim = pts(np.full(4, scale), np.arange(4) / 4.0, np.full(4, sign * h[2]))
                if self.hidden(rim, n, index):
                    continue
                self.param(lambda s, t, sg=sign, sc=scale: pts(s * sc, t, np.full_like(s, sg * h[2])), part.material, c, sheet_normal=n, degenerate=True)

    def ellipsoid(self, part: Part):
        """A superellipsoid |x/a|^(2/e) + |y/b|^(2/e) + |z/c|^(2/e) = 1 (e = roundness), meshed as
        a cube whose six face grids are pushed radially onto the surface (even spacing)."""
        R, c, h = part.R, part.center, part.size / 2
        p = 2.0 / part.roundness

        for k in range(3):
            i, j = [a for a in range(3) if a != k]
            for sign in (-1.0, 1.0):

                def fn(s, t, k=k, i=i, j=j, sign=sign):
                    q = np.zeros(s.shape + (3,))
                    q[..., k], q[..., i], q[..., j] = sign, 2 * s - 1, 2 * t - 1
                    f = (np.abs(q) ** p).sum(-1) ** (-1.0 / p)
                    loc = q * f[..., None] * h
                    return c + loc @ R.T

                self.param(fn, part.material, c)

    def sheet(self, part: Part):
        R, c, h = part.R, part.center, part.size / 2
        depth = h[1] * 0.98

        def fn(s, t):
            y = depth * np.sin(2 * np.pi * part.waves * s)
            return c + ((2 * s - 1) * h[0])[..., None] * R[:, 0] + y[..., None] * R[:, 1] + ((2 * t - 1) * h[2])[..., None] * R[:, 2]

        self.param(fn, part.material, c, sheet_normal=R[:, 1])

    def part(self, part: Part, index: int = -1):
        if part.kind == "box":
            self.box(part, index)
        elif part.kind == "cylinder":
            self.cylinder(part, index)
        elif part.kind == "ellipsoid":
            self.ellipsoid(part)
        elif part.kind == "sheet":
            self.sheet(part)
        else:
            raise ValueError(f"unknown part kind {part.kind!r}")
