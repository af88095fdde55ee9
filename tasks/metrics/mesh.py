"""Reconstruction quality of a mesh against a ground-truth mesh: accuracy, completeness, F-score.

Conventions (see ``tasks.geometry.camera``): metres; poses camera-to-world 4x4; pixel centres at integer
coordinates; depth is z-depth in metres, 0 = invalid.

Definitions used here (those of Knapitsch et al., Tanks and Temples 2017, with point-to-triangle
distances):

* accuracy: distances from the reconstruction to the *whole* GT surface. The reconstruction is
  represented by area-uniform samples of its triangles (``sample_density_per_m2``), not by its
  vertices, when it has faces: vertex statistics weigh each region by its tessellation density
  (a decimated wall of two big triangles counts 4 points, a finely meshed chair thousands) and miss
  the interior of large triangles; area samples give every square metre the same weight and do
  not change under remeshing. For a uniform TSDF / marching-cubes mesh both agree closely. With
  no faces the vertices are used as a point cloud.
* completeness: distances from the *observed* GT surface points (``observed_mask`` of GT surface
  samples: parts no camera saw cannot be reconstructed and are not held against the method) to
  the reconstructed surface (triangles; nearest vertex for a point cloud).
* precision / recall: the share of accuracy / completeness distances below ``threshold_m``
  (strictly); F = 2 P R / (P + R), 0 when both are 0.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import asdict, dataclass

import numpy as np

from tasks.geometry.camera import PinholeCamera

VERSION = "2"  # 2: surface samples independent of the mesh's vertex / face order


# --------------------------------------------------------------------------- sampling
def triangle_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area (m^2) of each triangle (F,) of a mesh with vertices (V, 3) and faces (F, 3)."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)


def sample_surface(
    vertices: np.ndarray, faces: np.ndarray, density_per_m2: float, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Area-uniform random points on a triangle mesh: ``(points (N, 3) float64, face_index (N,))``.

    ``N = max(1, round(total_area * density_per_m2))``; faces are drawn with probability
    proportional to their area, points uniformly inside them (square-root barycentric trick).
    The same ``seed`` gives the same points, for the same surface listed in any vertex or face
    order (``canonical_triangles``); ``face_index`` refers to ``faces`` as given.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = _check_mesh(v, faces, "mesh")
    if f.shape[0] == 0:
        raise ValueError("mesh has no faces to sample")
    if not density_per_m2 > 0:
        raise ValueError(f"density_per_m2 must be positive, got {density_per_m2}")
    areas = triangle_areas(v, f)
    total = float(areas.sum())
    if not total > 0:
        raise ValueError("mesh has zero surface area")
    n = max(1, int(round(total * density_per_m2)))
    order, corners = canonical_triangles(v, f)
    rng = np.random.default_rng(seed)
    pick = rng.choice(f.shape[0], size=n, p=areas[order] / total)
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    w = np.stack([1.0 - s, s * (1.0 - r2), s * r2], axis=1)
    points = np.einsum("nk,nkd->nd", w, corners[pick])
    return points, order[pick].astype(np.int64)


def canonical_triangles(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The faces in an order fixed by their geometry: ``(order (F,), corners (F, 3, 3))``, corners
    of face ``order[i]`` sorted by (x, y, z), faces sorted by their sorted corners. Sampling in
    this order makes the samples a function of the surface alone: Open3D's multi-threaded hash map
    lists the same marching-cubes mesh in a different vertex and face order from run to run."""
    corners = v[f]  # (F, 3, 3)
    flat = corners.reshape(-1, 3)
    tri = np.repeat(np.arange(len(f)), 3)
    within = np.lexsort((flat[:, 2], flat[:, 1], flat[:, 0], tri)).reshape(-1, 3)
    corners = flat[within]  # (F, 3, 3), each face's corners in (x, y, z) order
    keys = corners.reshape(len(f), 9)
    order = np.lexsort(keys.T[::-1])
    return order, corners[order]


# --------------------------------------------------------------------------- visibility
def observed_mask(
    points: np.ndarray,
    poses: np.ndarray | Iterable[np.ndarray],
    depths: Iterable[np.ndarray],
    camera: PinholeCamera,
    tolerance_m: float = 0.05,
) -> np.ndarray:
    """Which world points (N, 3) some depth frame saw: bool (N,).

    A point is observed in a frame (pose camera-to-world 4x4, depth (H, W) metres, 0 = invalid)
    when it lies in front of the camera (z > 0), its pixel ``(floor(u + 0.5), floor(v + 0.5))``
    (pixel centres at integers: the pixel whose square contains the projection) is inside the
    image, the depth there is valid (finite, > 0), and ``|depth - z| < tolerance_m``. Points
    behind another surface fail the depth test. Frames stream one at a time (``depths`` may be a
    generator); frames with a non-finite pose are skipped; only points not yet observed are
    projected. ``poses`` and ``depths`` must have the same length.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {pts.shape}")
    if not tolerance_m > 0:
        raise ValueError(f"tolerance_m must be positive, got {tolerance_m}")
    seen = np.zeros(pts.shape[0], dtype=bool)
    for k, (T_wc, depth) in enumerate(zip(poses, depths, strict=True)):
        T_wc = np.asarray(T_wc, dtype=np.float64)
        if T_wc.shape != (4, 4):
            raise ValueError(f"frame {k}: pose has shape {T_wc.shape}, expected 4x4")
        depth = np.asarray(depth)
        camera.check_image(depth, f"frame {k} depth")
        if not np.all(np.isfinite(T_wc)):
            continue
        todo = np.nonzero(~seen)[0]
        if todo.size == 0:
            continue  # keep consuming the stream so a length mismatch is still reported
        R, t = T_wc[:3, :3], T_wc[:3, 3]
        p_cam = (pts[todo] - t) @ R  # = R^T (p - t): world to camera
        z = p_cam[:, 2]
        front = z > 0
        idx, p_cam, z = todo[front], p_cam[front], z[front]
        u = np.floor(camera.fx * p_cam[:, 0] / z + camera.cx + 0.5)
        v = np.floor(camera.fy * p_cam[:, 1] / z + camera.cy + 0.5)
        inside = (u >= 0) & (u < camera.width) & (v >= 0) & (v < camera.height)
        idx, z = idx[inside], z[inside]
        d = depth[v[inside].astype(np.int64), u[inside].astype(np.int64)].astype(np.float64)
        ok = np.isfinite(d) & (d > 0) & (np.abs(d - z) < tolerance_m)
        seen[idx[ok]] = True
    return seen


# --------------------------------------------------------------------------- distances
def point_to_mesh_distance(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unsigned distance (m) from points (N, 3) to the closest point of a triangle mesh (N,).

    Open3D ``RaycastingScene.compute_distance`` (float32). Coordinates are first shifted by the
    mesh's bounding-box centre so float32 keeps sub-micrometre resolution far from the origin.
    """
    import open3d as o3d  # heavy import kept local: the rest of the module needs only numpy

    v = np.asarray(vertices, dtype=np.float64)
    f = _check_mesh(v, faces, "mesh")
    if f.shape[0] == 0:
        raise ValueError("mesh has no faces")
    pts = np.asarray(points, dtype=np.float64)
    centre = 0.5 * (v.min(0) + v.max(0))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.ascontiguousarray(v - centre, dtype=np.float32)),
        o3d.core.Tensor(np.ascontiguousarray(f, dtype=np.uint32)),
    )
    q = o3d.core.Tensor(np.ascontiguousarray(pts - centre, dtype=np.float32))
    return scene.compute_distance(q).numpy().astype(np.float64)


def point_to_points_distance(points: np.ndarray, cloud: np.ndarray) -> np.ndarray:
    """Distance (m) from each point (N, 3) to its nearest neighbour in ``cloud`` (M, 3)."""
    from scipy.spatial import cKDTree

    d, _ = cKDTree(np.asarray(cloud, dtype=np.float64)).query(np.asarray(points, dtype=np.float64))
    return d


# --------------------------------------------------------------------------- scores
@dataclass
class ReconstructionMetrics:
    """Accuracy / completeness in metres, precision / recall / F-score in [0, 1] at
    ``threshold_m``; ``num_rec_samples`` points represent the reconstruction (area samples, or
    its vertices when it has no faces: ``rec_sampling`` says which), ``num_gt_points`` observed
    GT points were scored for completeness."""

    accuracy_m: float
    completeness_m: float
    accuracy_median_m: float
    completeness_median_m: float
    chamfer_m: float
    precision: float
    recall: float
    fscore: float
    threshold_m: float
    num_rec_samples: int
    num_gt_points: int
    rec_sampling: str

    def to_dict(self) -> dict:
        return asdict(self)


def reconstruction_metrics(
    rec_vertices: np.ndarray,
    rec_faces: np.ndarray | None,
    gt_vertices: np.ndarray,
    gt_faces: np.ndarray,
    gt_observed_points: np.ndarray,
    threshold_m: float = 0.05,
    sample_density_per_m2: float = 10_000.0,
    seed: int = 0,
) -> ReconstructionMetrics:
    """Score a reconstructed mesh (or point cloud: ``rec_faces`` None, empty or of zero area)
    against a GT mesh.

    ``gt_observed_points`` (M, 3): points on the GT surface that the input frames saw, e.g.
    ``p[observed_mask(p, ...)]`` for ``p, _ = sample_surface(gt_vertices, gt_faces, ...)``.
    ``sample_density_per_m2`` (default 1 sample per cm^2) and ``seed`` fix the area samples of
    the reconstruction. See the module docstring for the definitions. ``chamfer_m`` is the mean of
    accuracy and completeness. Raises ``ValueError`` for an empty reconstruction or no GT points.
    """
    if not threshold_m > 0:
        raise ValueError(f"threshold_m must be positive, got {threshold_m}")
    rv = np.asarray(rec_vertices, dtype=np.float64)
    if rv.size == 0:
        raise ValueError("the reconstruction is empty (no vertices): nothing to score")
    if rv.ndim != 2 or rv.shape[1] != 3:
        raise ValueError(f"reconstruction: vertices must be (V, 3), got {rv.shape}")
    if not np.all(np.isfinite(rv)):
        raise ValueError("the reconstruction has non-finite vertices")
    rf = None if rec_faces is None else _check_mesh(rv, rec_faces, "reconstruction")
    has_faces = rf is not None and rf.shape[0] > 0 and triangle_areas(rv, rf).sum() > 0
    gv = np.asarray(gt_vertices, dtype=np.float64)
    gf = _check_mesh(gv, gt_faces, "ground truth")
    if gf.shape[0] == 0:
        raise ValueError("the ground-truth mesh has no faces")
    gp = np.asarray(gt_observed_points, dtype=np.float64).reshape(-1, 3)
    if gp.shape[0] == 0:
        raise ValueError("no observed ground-truth points: completeness is undefined")

    if has_faces:
        rec_pts, _ = sample_surface(rv, rf, sample_density_per_m2, seed)
        d_acc = point_to_mesh_distance(rec_pts, gv, gf)
        d_comp = point_to_mesh_distance(gp, rv, rf)
        sampling = "area"
    else:
        rec_pts = rv
        d_acc = point_to_mesh_distance(rec_pts, gv, gf)
        d_comp = point_to_points_distance(gp, rv)
        sampling = "vertices"
    precision = float(np.mean(d_acc < threshold_m))
    recall = float(np.mean(d_comp < threshold_m))
    fscore = 0.0 if precision + recall == 0 else 2 * precision * recall / (precision + recall)
    acc, comp = float(np.mean(d_acc)), float(np.mean(d_comp))
    return ReconstructionMetrics(
        accuracy_m=acc,
        completeness_m=comp,
        accuracy_median_m=float(np.median(d_acc)),
        completeness_median_m=float(np.median(d_comp)),
        chamfer_m=0.5 * (acc + comp),
        precision=precision,
        recall=recall,
        fscore=float(fscore),
        threshold_m=float(threshold_m),
        num_rec_samples=int(rec_pts.shape[0]),
        num_gt_points=int(gp.shape[0]),
        rec_sampling=sampling,
    )


def _check_mesh(vertices: np.ndarray, faces: np.ndarray, what: str) -> np.ndarray:
    """Faces as int64 (F, 3), checked against the vertex count; raises ``ValueError`` naming ``what``."""
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ValueError(f"{what}: vertices must be (V, 3), got {vertices.shape}")
    f = np.asarray(faces)
    if f.size == 0:
        return np.zeros((0, 3), dtype=np.int64)
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"{what}: faces must be an integer (F, 3) array, got {f.dtype} {f.shape}")
    f = f.astype(np.int64)
    if f.min() < 0 or f.max() >= vertices.shape[0]:
        raise ValueError(f"{what}: face indices outside 0..{vertices.shape[0] - 1}")
    return f
