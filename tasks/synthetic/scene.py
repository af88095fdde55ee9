"""The data model of a generated room and its ground-truth mesh.

World frame: z up, floor at z = 0, metres. Every object (walls, floor and ceiling included) has
its own NYU40 label, instance id and dense mesh; meshes share no vertices, so every vertex of the
ground truth has exactly one label and one instance id.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from tasks.geometry.sequence import SceneGroundTruth
from tasks.synthetic.appearance import Lighting, Material, MaterialTable, to_uint8
from tasks.synthetic.geometry import OBB, stack_obbs
from tasks.synthetic.meshes import MeshBuilder, Part

STRUCTURE = ("wall", "floor", "ceiling")


@dataclass
class SceneObject:
    """One object. ``pose``: object-to-world 4x4; ``parts`` in the object frame; ``mount``:
    structure | floor | wall | support; ``support_id``: instance it rests on (0 = floor / none);
    ``wall``: index of the wall it hangs on or backs onto (-1 = none); ``slabs``: for structure,
    the world boxes behind its surface (the solid it stands for). Mesh arrays (world frame) are
    filled by ``build_meshes``."""

    instance_id: int
    label: int
    name: str
    pose: np.ndarray
    parts: list[Part]
    materials: list[Material]
    mount: str = "floor"
    support_id: int = 0
    wall: int = -1
    slabs: list[OBB] = field(default_factory=list)
    tops: list = field(default_factory=list)  # (x0, y0, x1, y1, z) object-frame surfaces clutter may stand on
    vertices: np.ndarray = None  # type: ignore[assignment]
    faces: np.ndarray = None  # type: ignore[assignment]
    normals: np.ndarray = None  # type: ignore[assignment]
    uv: np.ndarray = None  # type: ignore[assignment]
    face_material: np.ndarray = None  # type: ignore[assignment]

    def solids(self) -> list[OBB]:
        """World boxes bounding the object's volume (its parts; the slabs for structure)."""
        if self.slabs:
            return list(self.slabs)
        return [p.obb().transformed(self.pose) for p in self.parts]


@dataclass
class Scene:
    """A generated room: footprint polygon (K, 2) counter-clockwise in the world frame, height,
    objects, lights. ``room_pose`` maps the generator's room frame to the world."""

    seed: int
    room_type: str
    footprint: np.ndarray
    height: float
    objects: list[SceneObject]
    lighting: Lighting
    room_pose: np.ndarray

    def by_instance(self, iid: int) -> SceneObject:
        for o in self.objects:
            if o.instance_id == iid:
                return o
        raise KeyError(iid)

    def furniture(self) -> list[SceneObject]:
        return [o for o in self.objects if o.mount != "structure"]

    def class_counts(self) -> dict[int, int]:
        out: dict[int, int] = {}
        for o in self.objects:
            out[o.label] = out.get(o.label, 0) + 1
        return out

    def materials(self) -> tuple[MaterialTable, np.ndarray]:
        """The material table and the global material id offset of each object."""
        mats, offsets = [], []
        for o in self.objects:
            offsets.append(len(mats))
            mats.extend(o.materials)
        return MaterialTable.of(mats), np.asarray(offsets, dtype=np.int64)


@dataclass(frozen=True)
class SceneMesh:
    """All objects' meshes concatenated, with per-vertex and per-face attributes."""

    vertices: np.ndarray  # (N, 3) float64
    faces: np.ndarray  # (M, 3) int64
    normals: np.ndarray  # (N, 3)
    uv: np.ndarray  # (N, 2) metres
    vertex_object: np.ndarray  # (N,) index into scene.objects
    face_object: np.ndarray  # (M,)
    face_material: np.ndarray  # (M,) global material id
    labels: np.ndarray  # (N,) uint16
    instances: np.ndarray  # (N,) int32
    colors: np.ndarray  # (N, 3) uint8 (albedo x shading, as rendered)
    shade: np.ndarray  # (N,) float32 irradiance factor (1 on emissive surfaces)


def build_meshes(scene: Scene, max_edge: float) -> None:
    """Fill every object's mesh, culling faces hidden against other solids (floor contact,
    backs against walls, a leg's top under the table top)."""
    solids, margins, owner = [], [], []
    for k, o in enumerate(scene.objects):
        s = o.solids()
        solids += s
        margins += [0.03 if o.mount == "structure" else 0.002] * len(s)
        owner += [k] * len(s)
    C, R, H = stack_obbs(solids)
    M, owner = np.asarray(margins), np.asarray(owner)
    first = {k: int(np.argmax(owner == k)) for k in range(len(scene.objects))}
    for k, o in enumerate(scene.objects):
        if o.mount == "structure":
            continue  # built by the layout (quads and polygons, never culled)
        Tinv = np.linalg.inv(o.pose)
        # Solids near the object only, in its own frame (cheap test, exact result).
        lo, hi = np.min([b.corners().min(0) for b in o.solids()], 0) - 0.05, np.max([b.corners().max(0) for b in o.solids()], 0) + 0.05
        ext = np.abs(R) @ H[..., None]
        near = np.all((C + ext[..., 0] >= lo) & (C - ext[..., 0] <= hi), axis=1)
        idx = np.flatnonzero(near)
        Cl = C[idx] @ Tinv[:3, :3].T + Tinv[:3, 3]
        Rl = np.einsum("ij,kjl->kil", Tinv[:3, :3], R[idx])
        mb = MeshBuilder(max_edge, np.eye(4), (Cl, Rl, H[idx], M[idx]))  # built in the object frame
        for j, p in enumerate(o.parts):
            self_index = int(np.searchsorted(idx, first[k] + j)) if (first[k] + j) in idx else -1
            mb.part(p, self_index)
        v, f, n, uv, fm = mb.arrays()
        Rw, tw = o.pose[:3, :3], o.pose[:3, 3]
        o.vertices, o.faces, o.normals, o.uv, o.face_material = v @ Rw.T + tw, f, n @ Rw.T, uv, fm


def scene_mesh(scene: Scene) -> SceneMesh:
    table, offsets = scene.materials()
    vs, fs, ns, uvs, vo, fo, fm = [], [], [], [], [], [], []
    count = 0
    for k, o in enumerate(scene.objects):
        vs.append(o.vertices), ns.append(o.normals), uvs.append(o.uv)
        fs.append(o.faces + count)
        vo.append(np.full(len(o.vertices), k, np.int32)), fo.append(np.full(len(o.faces), k, np.int32))
        fm.append(o.face_material.astype(np.int64) + offsets[k])
        count += len(o.vertices)
    V, F, N, UV = np.concatenate(vs), np.concatenate(fs), np.concatenate(ns), np.concatenate(uvs)
    VO, FO, FM = np.concatenate(vo), np.concatenate(fo), np.concatenate(fm)
    labels = np.array([o.label for o in scene.objects], np.uint16)[VO]
    inst = np.array([o.instance_id for o in scene.objects], np.int32)[VO]
    vmat = np.zeros(len(V), np.int64)
    vmat[F.ravel()] = np.repeat(FM, 3)
    shade = scene.lighting.shade(V, N, table.two_sided[vmat])
    shade = np.where(table.emissive[vmat], 1.0, shade)
    rgb = table.albedo(vmat, UV) * shade[:, None] * np.asarray(scene.lighting.tint, np.float32)
    return SceneMesh(V, F, N, UV, VO, FO, FM, labels, inst, to_uint8(rgb), shade.astype(np.float32))


def ground_truth(scene: Scene, mesh: SceneMesh | None = None) -> SceneGroundTruth:
    m = scene_mesh(scene) if mesh is None else mesh
    return SceneGroundTruth(m.vertices, m.faces, m.labels, m.instances, m.colors, source=f"synthetic/room{scene.seed:04d}")
