"""Hand-held-like camera paths through the free space of a synthetic room.

The path visits a sequence of views, each a camera position and a point looked at: close-ups
0.4-1 m from an object (partial views, cut by the image border) and wide views toward a far wall.
Positions are joined by shortest paths on a 5 cm free-space grid (cells the body may occupy:
inside the room, >= 0.4 m from walls, >= 0.3 m from anything taller than 0.3 m), smoothed, and
followed at ``speed_mps`` (slowly modulated, optionally with fast segments) through a C2 cubic
spline, so velocity is continuous and acceleration bounded. Height and gaze (yaw, pitch) are
monotone cubic (PCHIP) functions of the arc length; a small smooth shake (sums of 0.3-1.8 Hz
sinusoids, ~4 mm and ~0.4 deg) is added. Poses are camera-to-world (x right, y down, z forward).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage, sparse
from scipy.interpolate import CubicSpline, PchipInterpolator
from scipy.sparse.csgraph import dijkstra

from tasks.synthetic.config import SyntheticConfig
from tasks.synthetic.geometry import distance_to_polygon_edges, points_in_polygon
from tasks.synthetic.scene import Scene

CELL = 0.05


@dataclass(frozen=True)
class FreeSpace:
    """A grid over the room's bounding box: ``allowed`` (ny, nx) cells where the camera holder may
    stand; cell (i, j) has centre origin + (j, i) * cell."""

    origin: np.ndarray
    cell: float
    allowed: np.ndarray
    relaxed: np.ndarray  # (ny, nx) cells a smoothed path may cut through (half the clearances)

    def centres(self) -> np.ndarray:
        ny, nx = self.allowed.shape
        jj, ii = np.meshgrid(np.arange(nx), np.arange(ny))
        return self.origin + np.stack([jj, ii], -1) * self.cell

    def index(self, xy: np.ndarray) -> np.ndarray:
        ij = np.rint((np.asarray(xy) - self.origin) / self.cell).astype(np.int64)[..., ::-1]
        return np.clip(ij, 0, np.array(self.allowed.shape) - 1)


def obstacle_mask(scene: Scene, centres: np.ndarray, z_band=(0.3, 2.0)) -> np.ndarray:
    occ = np.zeros(centres.shape[:2], bool)
    pts = centres.reshape(-1, 2)
    for o in scene.furniture():
        for b in o.solids():
            z0, z1 = b.zrange()
            if z1 < z_band[0] or z0 > z_band[1]:
                continue
            zc = np.clip(b.center[2], z_band[0], z_band[1])
            for z in (zc, z0 + 1e-3, z1 - 1e-3):
                occ |= b.contains(np.column_stack([pts, np.full(len(pts), z)])).reshape(occ.shape)
    return occ


def free_space(scene: Scene, wall_clear: float = 0.4, body_clear: float = 0.3) -> FreeSpace:
    """Largest connected region of cells at least ``wall_clear`` from walls and ``body_clear``
    from furniture (relaxed step by step if that leaves too little room)."""
    lo = scene.footprint.min(0) - CELL
    hi = scene.footprint.max(0) + CELL
    n = np.ceil((hi - lo) / CELL).astype(int) + 1
    fs = FreeSpace(lo, CELL, np.zeros((n[1], n[0]), bool), np.zeros((n[1], n[0]), bool))
    c = fs.centres()
    pts = c.reshape(-1, 2)
    inside = points_in_polygon(pts, scene.footprint).reshape(c.shape[:2])
    wall_d = np.where(inside.ravel(), distance_to_polygon_edges(pts, scene.footprint), 0.0).reshape(c.shape[:2])
    obj_d = ndimage.distance_transform_edt(~obstacle_mask(scene, c)) * CELL
    for k in range(4):
        ok = inside & (wall_d >= wall_clear * (1 - 0.2 * k)) & (obj_d >= body_clear * (1 - 0.2 * k))
        lab, nlab = ndimage.label(ok, structure=np.ones((3, 3)))
        if nlab:
            sizes = ndimage.sum(ok, lab, index=np.arange(1, nlab + 1))
            best = int(np.argmax(sizes)) + 1
            if sizes[best - 1] * CELL**2 >= 0.5 or k == 3:
                relaxed = inside & (wall_d >= 0.5 * wall_clear * (1 - 0.2 * k)) & (obj_d >= 0.5 * body_clear * (1 - 0.2 * k))
                return FreeSpace(lo, CELL, lab == best, relaxed | (lab == best))
    raise ValueError(f"synthetic room {scene.seed}: no free space for the camera")


def _grid_graph(allowed: np.ndarray):
    ny, nx = allowed.shape
    ids = -np.ones(allowed.shape, np.int64)
    ids[allowed] = np.arange(int(allowed.sum()))
    rows, cols, w = [], [], []
    for di, dj in ((0, 1), (1, 0), (1, 1), (1, -1)):
        a = ids[max(0, -di) : ny - max(0, di), max(0, -dj) : nx - max(0, dj)]
        b = ids[max(0, di) : ny + min(0, di) or None, max(0, dj) : nx + min(0, dj) or None]
        m = (a >= 0) & (b >= 0)
        rows.append(a[m]), cols.append(b[m]), w.append(np.full(int(m.sum()), np.hypot(di, dj) * CELL))
    r, c, w = np.concatenate(rows), np.concatenate(cols), np.concatenate(w)
    g = sparse.coo_matrix((np.concatenate([w, w]), (np.concatenate([r, c]), np.concatenate([c, r]))), shape=(ids.max() + 1,) * 2)
    return ids, g.tocsr()


def _rect_distance(pts: np.ndarray, scene_obj) -> np.ndarray:
    """2D distance from points to the footprint of an object's solids (tilted solids by the
    bounding rectangle of their projection)."""
    d = np.full(len(pts), np.inf)
    for b in scene_obj.solids():
        rel = pts - b.center[:2]
        if np.allclose(b.R[2, :2], 0.0, atol=1e-6):
            loc, h = rel @ b.R[:2, :2], b.half[:2]
        else:
            loc, h = rel, np.abs(b.R[:2]) @ b.half
        q = np.maximum(np.abs(loc) - h, 0.0)
        d = np.minimum(d, np.hypot(q[:, 0], q[:, 1]))
    return d


@dataclass(frozen=True)
class CameraPath:
    timestamps: np.ndarray  # (N,) seconds
    poses: np.ndarray  # (N, 4, 4) camera-to-world
    views: np.ndarray  # (K, 2, 3) view positions and looked-at points
    path_xy: np.ndarray  # (M, 2) the smoothed floor path


def _views(scene: Scene, fs: FreeSpace, cfg: SyntheticConfig, rng, length_needed: float):
    cells = fs.centres()[fs.allowed]
    ids, graph = _grid_graph(fs.allowed)
    objs = [o for o in scene.furniture() if max(b.half.max() for b in o.solids()) > 0.08]
    weights = np.array([{"floor": 3.0, "support": 2.0}.get(o.mount, 1.0) for o in objs])
    weights = weights / weights.sum() if len(objs) else weights
    lo_h, hi_h = cfg.camera_height_m
    cur = cells[int(rng.integers(len(cells)))]
    views, legs, total, yaw_prev = [], [], 0.0, None
    for attempt in range(400):
        if views and total >= length_needed and len(views) >= 2:
            break
        dist, pred = dijkstra(graph, indices=int(ids[tuple(fs.index(cur))]), return_predecessors=True)
        best = None
        for _ in range(12):
            if objs and rng.uniform() < cfg.closeup_fraction:
                o = objs[int(rng.choice(len(objs), p=weights))]
                d = _rect_distance(cells, o)
                cand = np.flatnonzero((d > 0.4) & (d < 1.0))
                if len(cand) == 0:
                    continue
                pos = cells[cand[int(rng.integers(len(cand)))]]
                top = max(b.zrange()[1] for b in o.solids())
                ctr = np.mean([b.center for b in o.solids()], axis=0)
                target = np.array([ctr[0], ctr[1], min(top, ctr[2] + 0.5 * (top - ctr[2]))])
                h = float(np.clip(target[2] + rng.uniform(0.3, 0.8), lo_h, hi_h))
            else:
                pos = cells[int(rng.integers(len(cells)))]
                bd = scene.footprint
                k = rng.integers(len(bd), size=6)
                walls = bd[k] + rng.uniform(0.1, 0.9, (6, 1)) * (bd[(k + 1) % len(bd)] - bd[k])
                far = walls[int(np.argmax(np.linalg.norm(walls - pos, axis=1)))]  # look across the room
                if np.linalg.norm(far - pos) < 1.5:
                    continue
                target = np.array([far[0], far[1], rng.uniform(0.5, 1.5)])
                h = rng.uniform(max(lo_h, 1.15), min(hi_h, 1.7))
            node = ids[tuple(fs.index(pos))]
            ell = dist[node]
            if not np.isfinite(ell) or (views and ell < 0.25):
                continue
            yaw = np.arctan2(target[1] - pos[1], target[0] - pos[0])
            dyaw = 0.0 if yaw_prev is None else abs((yaw - yaw_prev + np.pi) % (2 * np.pi) - np.pi)
            rate = np.degrees(1.6 * dyaw * cfg.speed_mps / max(ell, 1e-3))
            cost = 10.0 * max(0.0, rate - cfg.max_angular_speed_dps) / cfg.max_angular_speed_dps + abs(ell - cfg.speed_mps * 3.0)
            if not views:
                cost = 0.0
            if best is None or cost < best[0]:
                best = (cost, node, pos, target, h, yaw)
        if best is None:
            continue
        _, node, pos, target, h, yaw = best
        if views:
            chain = [node]
            while pred[chain[-1]] >= 0:
                chain.append(pred[chain[-1]])
            legs.append(cells[np.asarray(chain[::-1])])
            total += dist[node]
        else:
            legs.append(pos[None])
        views.append((np.array([pos[0], pos[1], h]), target))
        cur, yaw_prev = pos, yaw
    if len(views) < 2:
        raise ValueError(f"synthetic room {scene.seed}: could not plan a camera path")
    return views, legs


def _smooth(path: np.ndarray, fs: FreeSpace, sigma_m: float) -> np.ndarray:
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    keep = np.concatenate([[True], seg > 1e-9])
    s, path = s[keep], path[keep]
    fine = np.arange(0.0, s[-1], 0.02)
    p = np.column_stack([np.interp(fine, s, path[:, 0]), np.interp(fine, s, path[:, 1])])
    sig = sigma_m / 0.02
    while sig >= 1.0:
        q = ndimage.gaussian_filter1d(p, sig, axis=0, mode="nearest")
        if fs.relaxed[tuple(fs.index(q).T)].all():
            return q
        sig /= 2
    return p


def _speed_limit(p: np.ndarray, s: np.ndarray, a_lat: float, a_tan: float, cap: np.ndarray, v_floor: float = 0.02) -> np.ndarray:
    """Speed limit (m/s) at the points of a polyline: at most ``cap``, v^2 kappa <= a_lat,
    |dv^2/ds| <= 2 a_tan, 0 at the end (never below ``v_floor`` so a cusp is passed, slowly)."""
    d = np.diff(p, axis=0)
    seg = np.linalg.norm(d, axis=1)
    head = np.arctan2(d[:, 1], d[:, 0])
    turn = np.abs((np.diff(head) + np.pi) % (2 * np.pi) - np.pi)
    kappa = np.zeros(len(p))
    kappa[1:-1] = turn / np.maximum(0.5 * (seg[1:] + seg[:-1]), 1e-6)
    v = np.minimum(np.sqrt(a_lat / np.maximum(kappa, 1e-6)), cap)
    v[-1] = 0.0
    for i in range(len(v) - 1):
        v[i + 1] = min(v[i + 1], np.sqrt(v[i] ** 2 + 2 * a_tan * seg[i]))
    for i in range(len(v) - 2, -1, -1):
        v[i] = min(v[i], np.sqrt(v[i + 1] ** 2 + 2 * a_tan * seg[i]))
    return np.maximum(v, v_floor)


def camera_path(scene: Scene, cfg: SyntheticConfig) -> CameraPath:
    """Poses of the ``cfg.num_frames`` frames at ``cfg.fps``."""
    rng = np.random.default_rng([cfg.seed, 0x7A4])
    fs = free_space(scene)
    n, dt = cfg.num_frames, 1.0 / cfg.fps
    t = np.arange(n) * dt
    tf = np.linspace(0.0, max(t[-1], dt), max(2, 20 * n))
    speed = cfg.speed_mps * (1.0 + 0.25 * np.sin(2 * np.pi * tf / rng.uniform(4, 8) + rng.uniform(0, 2 * np.pi)))
    if cfg.fast_motion:
        for _ in range(int(rng.integers(1, 3))):
            c, w = rng.uniform(0, tf[-1]), rng.uniform(0.6, 1.2)
            bump = np.where(np.abs(tf - c) < w, 0.5 * (1 + np.cos(np.pi * (tf - c) / w)), 0.0)
            speed = speed * (1.0 + (cfg.fast_factor - 1.0) * bump)
    length = float(np.sum(0.5 * (speed[1:] + speed[:-1]) * np.diff(tf)))
    views, legs = _views(scene, fs, cfg, rng, 1.3 * length + 0.5)
    pts, marks = [legs[0]], [0]
    for leg in legs[1:]:
        pts.append(leg[1:])
        marks.append(sum(len(p) for p in pts) - 1)
    raw = np.concatenate(pts)
    sm = _smooth(raw, fs, 0.3)
    s_sm = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(sm, axis=0), axis=1))])
    # arc length of each view along the smoothed path (proportional to the raw arc length)
    s_raw = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(raw, axis=0), axis=1))])
    s_views = s_raw[np.asarray(marks)] * (s_sm[-1] / max(s_raw[-1], 1e-9))
    s_views = np.maximum.accumulate(s_views + np.arange(len(s_views)) * 1e-6)
    keep = np.concatenate([[True], np.diff(s_sm) > 1e-6])
    xy_spline = CubicSpline(s_sm[keep], sm[keep], bc_type="natural")
    pos_v = np.array([v[0] for v in views])
    tgt_v = np.array([v[1] for v in views])
    yaw_v = np.unwrap(np.arctan2(tgt_v[:, 1] - pos_v[:, 1], tgt_v[:, 0] - pos_v[:, 0]))
    pitch_v = np.clip(np.arctan2(tgt_v[:, 2] - pos_v[:, 2], np.linalg.norm(tgt_v[:, :2] - pos_v[:, :2], axis=1)), np.radians(-60), np.radians(30))
    # height changes at most 0.4 m per metre of path (a person crouching as they walk)
    lo_h, hi_h = cfg.camera_height_m[0] + 0.02, cfg.camera_height_m[1] - 0.02
    h_v = np.clip(pos_v[:, 2], lo_h, hi_h)
    for k in range(1, len(h_v)):
        step = 0.4 * (s_views[k] - s_views[k - 1])
        h_v[k] = np.clip(h_v[k], h_v[k - 1] - step, h_v[k - 1] + step)
    yaw_f, pitch_f, h_f = (PchipInterpolator(s_views, a, extrapolate=True) for a in (yaw_v, pitch_v, h_v))
    # follow the path at the wanted speed, slower in tight turns (lateral and tangential
    # acceleration limits, as a walking person), stopping at the path's end
    boost = cfg.fast_factor**2 if cfg.fast_motion else 1.0
    rate = np.hypot(yaw_f.derivative()(s_sm[keep]), pitch_f.derivative()(s_sm[keep]))  # rad per metre
    cap = np.radians(cfg.max_angular_speed_dps) * (cfg.fast_factor if cfg.fast_motion else 1.0) / np.maximum(rate, 1e-6)
    v_lim = _speed_limit(sm[keep], s_sm[keep], 1.0 * boost, 0.8 * boost, cap)
    s_t = np.zeros(len(tf))
    for k in range(1, len(tf)):
        v = min(speed[k - 1], float(np.interp(s_t[k - 1], s_sm[keep], v_lim)))
        s_t[k] = min(s_t[k - 1] + v * (tf[k] - tf[k - 1]), s_sm[-1])
    s = np.clip(np.interp(t, tf, s_t), 0.0, s_sm[-1])
    xy = xy_spline(s)
    z = np.clip(h_f(s), lo_h, hi_h)
    yaw, pitch = yaw_f(s), pitch_f(s)

    def wave(amp, f_lo, f_hi, k=3):
        out = np.zeros(n)
        for _ in range(k):
            out += amp / k * np.sin(2 * np.pi * rng.uniform(f_lo, f_hi) * t + rng.uniform(0, 2 * np.pi))
        return out

    a = cfg.shake
    shake_p = np.stack([wave(0.004 * a, 0.4, 1.8) for _ in range(3)], 1)
    yaw = yaw + wave(np.radians(0.4) * a, 0.3, 1.5)
    pitch = pitch + wave(np.radians(0.4) * a, 0.3, 1.5)
    roll = np.radians(rng.uniform(-3, 3)) + wave(np.radians(1.5), 0.05, 0.2, 2) + wave(np.radians(0.3) * a, 0.3, 1.5)
    pos = np.column_stack([xy, z]) + shake_p
    poses = np.stack([look_pose(p, y, pi, r) for p, y, pi, r in zip(pos, yaw, pitch, roll)])
    return CameraPath(t, poses, np.stack([pos_v, tgt_v], 1), sm)


def look_pose(position, yaw: float, pitch: float, roll: float = 0.0) -> np.ndarray:
    """Camera-to-world pose at ``position`` looking along (yaw, pitch) (world z up), rolled."""
    f = np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)])
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    c, s = np.cos(roll), np.sin(roll)
    r, d = r * c + d * s, -r * s + d * c
    T = np.eye(4)
    T[:3, :3] = np.column_stack([r, d, f])
    T[:3, 3] = position
    return T
