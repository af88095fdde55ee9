"""Room layouts: footprint, walls, openings, furniture placement without interpenetration.

Everything is placed as oriented boxes: a candidate (an object and its children) is accepted
only if each of its boxes lies inside the footprint between floor and ceiling and overlaps no
placed box (separating-axis test, 0.5 mm tolerance, so resting contact is allowed), and floor
objects keep out of the doors' swing zones and of walkways reserved for the camera. Wall items
also keep apart along their wall.
"""

from __future__ import annotations

import numpy as np

from tasks.segmentation.labels import NYU40_ID as L
from tasks.synthetic import props as pr
from tasks.synthetic.appearance import Lighting, material
from tasks.synthetic.config import FOOTPRINTS, ROOM_TYPES, SyntheticConfig
from tasks.synthetic.furniture import Template
from tasks.synthetic.geometry import OBB, distance_to_polygon_edges, obb_overlap, points_in_polygon, polygon_area, pose_matrix, stack_obbs, yaw_matrix
from tasks.synthetic.meshes import MeshBuilder
from tasks.synthetic.recipes import BUILDERS, COVERINGS, FLOOR_CLUTTER, ON_TOP, RECIPES, ROOM_SIZES, ROOM_TYPE_P, WINDOWS
from tasks.synthetic.scene import Scene, SceneObject, build_meshes

SLAB = 0.1  # thickness of the solids standing for walls, floor and ceiling


def room_footprint(rng, kind: str, W: float, D: float) -> np.ndarray:
    """Counter-clockwise polygon (K, 2) centred on its bounding box: rectangle, L-shape (one
    corner cut away) or oblique (a chamfered corner or a skewed wall: non-Manhattan)."""
    u = rng.uniform
    if kind == "rect":
        p = [(0, 0), (W, 0), (W, D), (0, D)]
    elif kind == "L":
        a, b = u(0.3, 0.5) * W, u(0.3, 0.5) * D
        p = [(0, 0), (W, 0), (W, D - b), (W - a, D - b), (W - a, D), (0, D)]
    else:
        if rng.uniform() < 0.5:
            a, b = u(0.8, 0.6 * W), u(0.8, 0.6 * D)
            p = [(0, 0), (W, 0), (W, D - b), (W - a, D), (0, D)]
            if rng.uniform() < 0.35:
                c, d = u(0.6, 0.4 * W), u(0.6, 0.4 * D)
                p = [(c, 0), (W, 0), (W, D - b), (W - a, D), (0, D), (0, d)]
        else:
            skew = D * np.tan(np.radians(u(8, 25)))
            p = [(0, 0), (W, 0), (W - skew, D), (0, D)]
    p = np.asarray(p, dtype=np.float64)
    if rng.uniform() < 0.5:
        p[:, 0] = W - p[:, 0]
        p = p[::-1]
    if rng.uniform() < 0.5:
        p[:, 1] = D - p[:, 1]
        p = p[::-1]
    return p - (p.min(0) + p.max(0)) / 2


class Layout:
    """Placement state of one room (room frame, z up)."""

    def __init__(self, rng, cfg: SyntheticConfig, poly: np.ndarray, H: float):
        self.rng, self.cfg, self.poly, self.H = rng, cfg, poly, H
        self.objects: list[SceneObject] = []
        self.boxes: list[OBB] = []
        self.keepout: list[OBB] = []
        self.intervals: dict[int, list] = {}
        self.records: dict[str, list] = {}  # builder name -> [(object index, wall, s, half width)]
        self.walls = []
        for i in range(len(poly)):
            p0, p1 = poly[i], poly[(i + 1) % len(poly)]
            d = p1 - p0
            ln = float(np.linalg.norm(d))
            d = d / ln
            self.walls.append((p0, d, np.array([-d[1], d[0]]), ln))
        self.footprint_area = 0.0
        self._structure()

    # ---------------------------------------------------------------- structure
    def _add(self, label, name, pose, parts, mats, mount, slabs=(), wall=-1, support=0) -> SceneObject:
        o = SceneObject(len(self.objects) + 1, label, name, pose, parts, mats, mount, support, wall, list(slabs))
        self.objects.append(o)
        self.boxes += o.solids() if mount != "structure" else list(slabs)
        return o

    def _structure(self):
        rng, H, poly, e = self.rng, self.H, self.poly, self.cfg.gt_max_edge_m
        c, half = (poly.min(0) + poly.max(0)) / 2, (poly.max(0) - poly.min(0)) / 2 + SLAB
        pts = np.column_stack([poly, np.zeros(len(poly))])
        ex, ey, ez = np.eye(3)
        for label, name, z, n, mat in ((L["floor"], "floor", 0.0, ez, "floor"), (L["ceiling"], "ceiling", H, -ez, "ceiling")):
            slab = OBB(np.array([c[0], c[1], z - SLAB / 2 * n[2]]), np.eye(3), np.array([half[0], half[1], SLAB / 2]))
            o = self._add(label, name, np.eye(4), [], [material(rng, mat)], "structure", [slab])
            mb = MeshBuilder(e, np.eye(4))
            mb.polygon(pts + z * ez, n, 0, ex, ey)
            o.vertices, o.faces, o.normals, o.uv, o.face_material = mb.arrays()
        wall_mat = material(rng, "wall")
        for i, (p0, d, n, ln) in enumerate(self.walls):
            R = np.column_stack([[d[0], d[1], 0], [n[0], n[1], 0], ez])
            mid = np.array([*(p0 + d * ln / 2 - n * SLAB / 2), H / 2])
            slab = OBB(mid, R, np.array([ln / 2, SLAB / 2, H / 2 + SLAB]))
            mat = wall_mat if rng.uniform() < 0.85 else material(rng, "wall")
            o = self._add(L["wall"], f"wall {i}", pose_matrix(R, (*p0, 0)), [], [mat], "structure", [slab], wall=i)
            mb = MeshBuilder(e, np.eye(4))
            mb.quad(np.array([*p0, 0.0]), np.array([*(d * ln), 0.0]), np.array([0, 0, H]), R[:, 1], 0, R[:, 0], ez)
            o.vertices, o.faces, o.normals, o.uv, o.face_material = mb.arrays()

    # ---------------------------------------------------------------- tests
    def inside(self, boxes: list[OBB]) -> bool:
        for b in boxes:
            cs = b.corners()
            if cs[:, 2].min() < -1e-6 or cs[:, 2].max() > self.H + 1e-6:
                return False
            if not points_in_polygon(cs[:, :2], self.poly).all():
                return False
            v = np.column_stack([self.poly, np.full(len(self.poly), b.center[2])])
            if b.contains(v).any():
                return False
        return True

    def free(self, boxes: list[OBB], floor_like: bool, extra: list[OBB] = ()) -> bool:
        if not self.inside(boxes):
            return False
        others = self.boxes + list(extra) + (self.keepout if floor_like else [])
        if not others:
            return True
        A, B = stack_obbs(boxes), stack_obbs(others)
        # Bounding-sphere prefilter, then the exact test on the candidates.
        ra, rb = np.linalg.norm(A[2], axis=1), np.linalg.norm(B[2], axis=1)
        near = np.linalg.norm(A[0][:, None] - B[0][None], axis=-1) < ra[:, None] + rb[None]
        ia, ib = np.nonzero(near)
        if len(ia) == 0:
            return True
        return not obb_overlap(A[0][ia], A[1][ia], A[2][ia], B[0][ib], B[1][ib], B[2][ib]).any()

    # ---------------------------------------------------------------- poses
    def wall_frame(self, i: int, s: float) -> np.ndarray:
        p0, d, n, _ = self.walls[i]
        return pose_matrix(np.column_stack([[d[0], d[1], 0], [n[0], n[1], 0], [0, 0, 1]]), (*(p0 + d * s), 0))

    def pick_wall(self, width: float):
        ok = [i for i, w in enumerate(self.walls) if w[3] > width + 0.1]
        if not ok:
            return None
        lens = np.array([self.walls[i][3] for i in ok])
        return ok[int(self.rng.choice(len(ok), p=lens / lens.sum()))]

    def sample_pose(self, tpl: Template, mode: str):
        """A candidate pose for ``mode`` and the (wall, s) it used, or None."""
        rng, u = self.rng, self.rng.uniform
        lo, hi = tpl.bounds()
        hw = max(-lo[0], hi[0])
        jitter = yaw_matrix(np.radians(u(-2, 2)))
        if mode in ("wall", "corner") or mode.startswith(("beside:", "above:")) or mode == "mount":
            if mode.startswith(("beside:", "above:")):
                refs = [r for name in mode.split(":")[1].split("|") for r in self.records.get(name, [])]
                if not refs:
                    return None
                _, i, s_ref, hw_ref = refs[int(rng.integers(len(refs)))]
                s = s_ref + (rng.choice([-1, 1]) * (hw_ref + hw + u(0.01, 0.06)) if mode.startswith("beside:") else u(-0.3, 0.3))
            else:
                i = self.pick_wall(2 * hw)
                if i is None:
                    return None
                ln = self.walls[i][3]
                s = u(hw + 0.05, ln - hw - 0.05) if mode != "corner" else (hw + u(0.01, 0.1) if rng.uniform() < 0.5 else ln - hw - u(0.01, 0.1))
            if mode in ("mount",) or mode.startswith("above:"):
                return self.wall_frame(i, s), i, s, hw
            T = self.wall_frame(i, s) @ pose_matrix(np.eye(3), (0, u(0.01, 0.05) - lo[1], 0)) @ pose_matrix(jitter, (0, 0, 0))
            return T, i, s, hw
        if mode.startswith("front:"):
            refs = self.records.get(mode.split(":")[1], [])
            if not refs:
                return None
            ref = self.objects[refs[-1][0]]
            rhi = np.max([p.obb().corners() for p in ref.parts], axis=(0, 1))
            return ref.pose @ pose_matrix(jitter, (u(-0.1, 0.1), rhi[1] + u(0.3, 0.55) - lo[1], 0)), -1, 0.0, hw
        lo2, hi2 = self.poly.min(0), self.poly.max(0)
        xy = rng.uniform(lo2, hi2)
        base = np.arctan2(*self.walls[int(rng.integers(len(self.walls)))][1][::-1])
        yaw = u(-np.pi, np.pi) if rng.uniform() < self.cfg.rotated_furniture else base + rng.integers(4) * np.pi / 2 + np.radians(u(-4, 4))
        return pose_matrix(yaw_matrix(yaw), (xy[0], xy[1], 0)), -1, 0.0, hw

    # ---------------------------------------------------------------- placing
    def place(self, tpl: Template, mode: str, builder: str = "", tries: int = 25, support: SceneObject | None = None, pose_fn=None) -> bool:
        """Place ``tpl`` and as many of its children as fit (best of ``tries`` poses)."""
        if self.count() >= self.cfg.max_objects:
            return False
        wall_item = mode == "mount" or mode.startswith("above:")
        best = None
        for _ in range(tries):
            cand = pose_fn() if pose_fn is not None else self.sample_pose(tpl, mode)
            if cand is None:
                continue
            T, wi, s, hw = cand
            boxes = [b.transformed(T) for b in tpl.obbs()]
            if wall_item and not self._interval_free(tpl, wi, s):
                continue
            if not self.free(boxes, floor_like=not wall_item):
                continue
            kept, group = [], list(boxes)
            for child, Tc in tpl.children:
                cb = [b.transformed(T @ Tc) for b in child.obbs()]
                if self.free(cb, floor_like=True, extra=group):
                    kept.append((child, T @ Tc))
                    group += cb
            kept = kept[: max(0, self.cfg.max_objects - self.count() - 1)]
            if best is None or len(kept) > len(best[1]):
                best = (cand, kept)
            if len(kept) == min(len(tpl.children), max(0, self.cfg.max_objects - self.count() - 1)):
                break
        if best is None:
            return False
        (T, wi, s, hw), kept = best
        mount = "wall" if wall_item else ("support" if support is not None else "floor")
        parent = self._add(tpl.label, tpl.name, T, tpl.parts, tpl.materials, mount, wall=wi, support=support.instance_id if support else 0)
        parent.tops = list(tpl.tops)
        for child, Tw in kept:
            z0 = min(b.zrange()[0] for b in child.obbs())
            cm = "wall" if wall_item else ("floor" if abs(Tw[2, 3] + z0) < 1e-6 else "support")
            c = self._add(child.label, child.name, Tw, child.parts, child.materials, cm, wall=wi if wall_item else -1, support=parent.instance_id if cm == "support" else 0)
            c.tops = list(child.tops)
        if wall_item:
            lo, hi = tpl.bounds()
            self.intervals.setdefault(wi, []).append((s + lo[0], s + hi[0], lo[2], hi[2]))
        elif support is None:
            lo, hi = tpl.bounds()
            self.footprint_area += (hi[0] - lo[0]) * (hi[1] - lo[1])
        if builder and wi >= 0:
            self.records.setdefault(builder, []).append((len(self.objects) - 1 - len(kept), wi, s, hw))
        elif builder:
            self.records.setdefault(builder, []).append((len(self.objects) - 1 - len(kept), -1, 0.0, hw))
        return True

    def _interval_free(self, tpl: Template, wi: int, s: float) -> bool:
        lo, hi = tpl.bounds()
        a0, a1 = s + lo[0], s + hi[0]
        if a0 < 0.03 or a1 > self.walls[wi][3] - 0.03:
            return False
        return all(a1 + 0.05 < b0 or b1 + 0.05 < a0 or hi[2] + 0.05 < z0 or z1 + 0.05 < lo[2] for b0, b1, z0, z1 in self.intervals.get(wi, []))

    def door_keepout(self, door: SceneObject):
        """Floor objects stay out of the 0.9 m in front of a door."""
        c = np.concatenate([p.obb().corners() for p in door.parts])
        lo, hi = c.min(0), c.max(0)
        R = door.pose[:3, :3]
        centre = door.pose[:3, 3] + R @ np.array([(lo[0] + hi[0]) / 2, 0.5, hi[2] / 2])
        self.keepout.append(OBB(centre, R, np.array([(hi[0] - lo[0]) / 2 + 0.05, 0.45, hi[2] / 2])))

    def reserve_walkways(self, n: int):
        for _ in range(n):
            for _ in range(40):
                xy = self.rng.uniform(self.poly.min(0), self.poly.max(0))
                if points_in_polygon(xy[None], self.poly)[0] and distance_to_polygon_edges(xy[None], self.poly)[0] > 0.8:
                    self.keepout.append(OBB(np.array([xy[0], xy[1], self.H / 2]), np.eye(3), np.array([0.35, 0.35, self.H / 2])))
                    break

    def count(self) -> int:
        return sum(o.mount != "structure" for o in self.objects)


def _clutter_on_top(lay: Layout, rng) -> bool:
    hosts = [o for o in lay.objects if o.tops and any(o.name.startswith(k) for k in ON_TOP)]
    if not hosts:
        return False
    host = hosts[int(rng.integers(len(hosts)))]
    kinds = next(v for k, v in ON_TOP.items() if host.name.startswith(k))
    tpl = pr.clutter(rng, str(rng.choice(kinds)))
    x0, y0, x1, y1, z = host.tops[int(rng.integers(len(host.tops)))]
    lo, hi = tpl.bounds()
    r = float(np.hypot(max(-lo[0], hi[0]), max(-lo[1], hi[1])))
    faces_front = tpl.name in ("monitor", "television", "laptop")

    def pose_fn():
        if x1 - x0 < 2 * r or y1 - y0 < 2 * r:
            return None
        yaw = rng.uniform(-0.4, 0.4) if faces_front else rng.uniform(-np.pi, np.pi)
        T = host.pose @ pose_matrix(yaw_matrix(yaw), (rng.uniform(x0 + r, x1 - r), rng.uniform(y0 + r, y1 - r), z))
        return T, -1, 0.0, r

    return lay.place(tpl, "free", tries=8, support=host, pose_fn=pose_fn)


def generate_scene(cfg: SyntheticConfig) -> Scene:
    """The room of ``cfg.seed``: structure, doors, windows, furniture, clutter, lights, meshes."""
    rng = np.random.default_rng([cfg.seed, 0x5CE4E])
    u = rng.uniform
    if cfg.room_type == "auto":  # consecutive seeds cycle through the room types: every batch of 5 has all
        rtype = ROOM_TYPES[cfg.seed % len(ROOM_TYPES)]
    else:
        rtype = cfg.room_type if cfg.room_type != "random" else str(rng.choice(ROOM_TYPES, p=ROOM_TYPE_P))
    (w0, w1), (d0, d1) = ROOM_SIZES[rtype]
    W, D = cfg.room_size_m if cfg.room_size_m is not None else (u(w0, w1), u(d0, d1))
    kind = cfg.footprint if cfg.footprint != "random" else str(rng.choice(FOOTPRINTS, p=(0.45, 0.3, 0.25)))
    poly = room_footprint(rng, kind, W, D)
    H = u(*cfg.room_height_m)
    lay = Layout(rng, cfg, poly, H)
    area = polygon_area(poly)
    target = int(rng.integers(cfg.min_objects, cfg.max_objects + 1))

    for _ in range(1 if rng.uniform() < 0.75 else 2):
        if lay.place(pr.door(rng, H), "mount", "door", tries=40):
            lay.door_keepout(lay.objects[-1])
    recipe = RECIPES[rtype]
    main, mode, _, p = recipe[0]
    if rng.uniform() < p:  # the room's main piece before windows and curtains claim the walls
        lay.place(BUILDERS[main](rng, H), mode, main, tries=150)
    covers = COVERINGS[rtype]
    for k in range(int(rng.integers(WINDOWS[rtype][0], WINDOWS[rtype][1] + 1))):
        cov = str(rng.choice(["curtain", "blinds", "none"], p=covers))
        lay.place(pr.window(rng, H, cov), "mount", "window", tries=60 if k == 0 else 15)
    if rtype != "bathroom" and rng.uniform() < 0.3:
        lay.place(BUILDERS["other"](rng, H), "wall", "other")
    for k, (name, mode, (n0, n1), p) in enumerate(recipe[1:], start=1):
        if k == 2:  # after the room's main pieces: keep somewhere to stand
            lay.reserve_walkways(1 if area < 14 else 2)
        if rng.uniform() >= p:
            continue
        for _ in range(int(rng.integers(n0, n1 + 1))):
            if lay.count() >= (target if name == "floor_clutter" else cfg.max_objects):
                break
            tpl = pr.clutter(rng, str(rng.choice(FLOOR_CLUTTER[rtype]))) if name == "floor_clutter" else BUILDERS[name](rng, H)
            wall_item = mode == "mount" or mode.startswith("above:")
            if not wall_item and name != "floor_clutter" and lay.footprint_area > 0.45 * area:
                break
            lay.place(tpl, mode, name, tries=25 if wall_item or mode == "wall" else 60)
    for _ in range(4 * cfg.max_objects):
        if lay.count() >= target:
            break
        if rng.uniform() < 0.85 or len(lay.records.get("floor_clutter", [])) >= 4:
            _clutter_on_top(lay, rng)
        else:
            lay.place(pr.clutter(rng, str(rng.choice(FLOOR_CLUTTER[rtype]))), "free", "floor_clutter", tries=10)

    build_meshes_room(lay)
    nl = 1 if area < 15 else 2
    lights = []
    while len(lights) < nl:
        xy = rng.uniform(poly.min(0), poly.max(0))
        if points_in_polygon(xy[None], poly)[0] and distance_to_polygon_edges(xy[None], poly)[0] > 0.5:
            lights.append([xy[0], xy[1], H - 0.25])
    warm = u(-0.08, 0.08)
    lighting = Lighting(np.array(lights), np.full(nl, u(0.55, 0.85) / np.sqrt(nl)), float(u(0.3, 0.5)), (1.0 + warm, 1.0, 1.0 - warm))
    scene = Scene(cfg.seed, rtype, poly, H, lay.objects, lighting, np.eye(4))
    yaw = u(0, 2 * np.pi) if cfg.rotate_room else 0.0
    return transform_scene(scene, pose_matrix(yaw_matrix(yaw), (0, 0, 0)))


def build_meshes_room(lay: Layout) -> None:
    scene = Scene(0, "", lay.poly, lay.H, lay.objects, None, np.eye(4))  # type: ignore[arg-type]
    build_meshes(scene, lay.cfg.gt_max_edge_m)


def transform_scene(scene: Scene, T: np.ndarray) -> Scene:
    """The scene moved rigidly by T (in place for the objects; returns the scene)."""
    R, t = T[:3, :3], T[:3, 3]
    for o in scene.objects:
        o.pose = T @ o.pose
        o.slabs = [b.transformed(T) for b in o.slabs]
        o.vertices = o.vertices @ R.T + t
        o.normals = o.normals @ R.T
    scene.footprint = scene.footprint @ R[:2, :2].T + t[:2]
    scene.lighting = Lighting(scene.lighting.positions @ R.T + t, scene.lighting.strengths, scene.lighting.ambient, scene.lighting.tint, scene.lighting.falloff_m)
    scene.room_pose = T @ scene.room_pose
    return scene
