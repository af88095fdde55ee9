"""Label fusion: 2D masks onto mesh vertices (the classic 2D-to-3D baseline), writers, transfer.

``fuse_labels`` projects the vertices of a mesh (world frame, metres) into every keyframe
(camera-to-world pose, ``tasks.geometry.camera`` conventions: pixel centres at integer coordinates, the
vertex reads its nearest pixel) and lets each keyframe vote where the vertex is visible: the
pixel's depth is valid and within ``depth_tol_m + depth_tol_rel z`` of the vertex's z (default
5 cm + 2 %). Votes (``mode``):

* ``count`` (default): each view one vote; ties go to the lower class id; confidence = vote
  share;
* ``bayes``: naive Bayes over ``num_classes`` classes with the mask probability r as the
  reliability of a vote: log-odds of the voted class += log(r (C - 1) / (1 - r)), r clipped to
  [0.05, 0.99]; the label is the posterior's mode, the confidence its probability: one sure view
  outweighs several unsure ones.

Counting is the default because it scored higher on the synthetic benchmark
(``benchmarks/masks.py`` prints both): 3D mIoU 50.3 vs 48.5 from raw masks, 58.5 vs 55.3 from
the propagated ones (final pass) -- detectors that are confidently wrong on partial views make
probability weighting hurt.

Unlabelled pixels (0) do not vote; a vertex without votes is unlabelled (0). Instances: each
vertex takes the instance id (e.g. a map object id) it was seen with most often; instances of
fewer than ``min_instance_vertices`` vertices are dropped; an instance's class is the majority
of its vertices' labels and its score their mean confidence.

Writers: ``semantic_mesh.ply`` (vertex colours in the NYU40 palette), ``labels.txt`` (the
ScanNet benchmark format: one NYU40 id per line per vertex, in vertex order), the instance map
as JSON, and ScanNet's instance-benchmark layout. ``transfer_to_vertices`` copies labels from
the reconstruction onto ground-truth vertices by nearest neighbour within ``max_distance_m``;
ground-truth vertices with no reconstruction vertex that near get 0, which the ScanNet rules
of ``tasks.metrics.semantic`` count as errors.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Optional

import numpy as np

from tasks.geometry.camera import PinholeCamera
from tasks.segmentation.labels import colorize

VERSION = "2"  # 2: the headline scores count the observed ground-truth vertices only


@dataclass(frozen=True)
class FusionParams:
    mode: str = "count"  # "count" | "bayes"
    num_classes: int = 20
    depth_tol_m: float = 0.05
    depth_tol_rel: float = 0.02
    min_instance_vertices: int = 50

    def __post_init__(self) -> None:
        if self.mode not in ("bayes", "count"):
            raise ValueError(f"fusion mode must be 'bayes' or 'count', got {self.mode!r}")


@dataclass
class FusedLabels:
    """Per-vertex ``labels`` (V,) uint16 NYU40, ``confidence`` (V,) float32, ``instances`` (V,)
    int32 (0 = none), ``views`` (V,) int32 keyframes that voted, and ``instance_table``
    {id: (label, score, vertex count)}."""

    labels: np.ndarray
    confidence: np.ndarray
    instances: np.ndarray
    views: np.ndarray
    instance_table: dict


def visible_pixels(vertices: np.ndarray, depth: np.ndarray, pose: np.ndarray, camera: PinholeCamera,
                   params: FusionParams = FusionParams()) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertices seen in a keyframe: (vertex indices, their pixel rows, columns)."""
    Rt = np.linalg.inv(pose)
    pc = vertices @ Rt[:3, :3].T + Rt[:3, 3]
    z = pc[:, 2]
    front = z > 1e-6
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.rint(camera.fx * pc[:, 0] / z + camera.cx)
        v = np.rint(camera.fy * pc[:, 1] / z + camera.cy)
    ok = front & (u >= 0) & (u < camera.width) & (v >= 0) & (v < camera.height)
    idx = np.flatnonzero(ok)
    ui, vi = u[idx].astype(np.int64), v[idx].astype(np.int64)
    d = depth[vi, ui].astype(np.float64)
    seen = (d > 0) & np.isfinite(d) & (np.abs(d - z[idx]) < params.depth_tol_m + params.depth_tol_rel * z[idx])
    return idx[seen], vi[seen], ui[seen]


def fuse_labels(vertices: np.ndarray, keyframes: Iterable[tuple], camera: PinholeCamera,
                params: FusionParams = FusionParams()) -> FusedLabels:
    """Fuse ``keyframes`` = iterable of (labels (H, W) NYU40, probability (H, W) or None,
    instances (H, W) or None, depth (H, W) float32 m, camera-to-world pose) onto ``vertices``."""
    V = np.asarray(vertices, np.float64)
    n = len(V)
    score = np.zeros((n, 41), np.float32)
    views = np.zeros(n, np.int32)
    inst_keys: list[np.ndarray] = []
    for labels, prob, inst, depth, pose in keyframes:
        camera.check_image(labels, "label fusion")
        vid, r, c = visible_pixels(V, depth, np.asarray(pose, np.float64), camera, params)
        lab = np.asarray(labels)[r, c].astype(np.int64)
        keep = (lab > 0) & (lab < 41)
        vid, r, c, lab = vid[keep], r[keep], c[keep], lab[keep]
        views[vid] += 1
        if params.mode == "bayes":
            p = np.ones(len(vid)) * 0.9 if prob is None else np.asarray(prob)[r, c].astype(np.float64)
            p = np.clip(p, 0.05, 0.99)
            w = np.log(p * (params.num_classes - 1) / (1.0 - p))
        else:
            w = np.ones(len(vid))
        np.add.at(score, (vid, lab), w.astype(np.float32))
        if inst is not None:
            ii = np.asarray(inst)[r, c].astype(np.int64)
            m = ii > 0
            inst_keys.append(vid[m] * (1 << 31) + ii[m])
    has = views > 0
    best = np.zeros(n, np.int64)
    best[has] = score[has].argmax(axis=1)  # argmax: ties to the lower id
    labels = np.where(has, best, 0).astype(np.uint16)
    conf = np.zeros(n, np.float32)
    if params.mode == "bayes":
        top = score[has].max(axis=1, keepdims=True)
        unseen = np.maximum(params.num_classes - (score[has] != 0).sum(axis=1), 0)
        z = np.exp(score[has] - top).sum(axis=1) + unseen * np.exp(-top[:, 0])
        conf[has] = 1.0 / z
    else:
        conf[has] = score[has].max(axis=1) / np.maximum(score[has].sum(axis=1), 1)
    instances = np.zeros(n, np.int32)
    table: dict = {}
    if inst_keys:
        k, cnt = np.unique(np.concatenate(inst_keys), return_counts=True)
        vv, ii = k // (1 << 31), k % (1 << 31)
        order = np.lexsort((-cnt, vv))  # per vertex, most votes first
        first = np.ones(len(order), bool)
        first[1:] = vv[order][1:] != vv[order][:-1]
        sel = order[first]
        instances[vv[sel]] = ii[sel]
        instances[labels == 0] = 0
        for iid in np.unique(instances[instances > 0]):
            m = instances == iid
            if m.sum() < params.min_instance_vertices:
                instances[m] = 0
                continue
            table[int(iid)] = (int(np.bincount(labels[m]).argmax()), float(conf[m].mean()), int(m.sum()))
    return FusedLabels(labels, conf, instances, views, table)


# --------------------------------------------------------------------------- writers
def write_labels_txt(path, labels: np.ndarray) -> None:
    """ScanNet benchmark format: one integer NYU40 id per line, one line per vertex."""
    lab = np.asarray(labels).astype(np.int64).ravel()
    Path(path).write_text("".join(f"{x}\n" for x in lab))


def read_labels_txt(path) -> np.ndarray:
    text = Path(path).read_text().split()
    return np.asarray([int(t) for t in text], np.int64)


def write_semantic_mesh_ply(path, vertices: np.ndarray, faces: Optional[np.ndarray], labels: np.ndarray) -> None:
    """A PLY mesh (or point cloud when ``faces`` is None / empty) coloured by NYU40 label."""
    import open3d as o3d

    colors = colorize(np.asarray(labels)).astype(np.float64) / 255.0
    if faces is not None and len(faces):
        m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(vertices, np.float64)),
                                      o3d.utility.Vector3iVector(np.asarray(faces, np.int32)))
        m.vertex_colors = o3d.utility.Vector3dVector(colors)
        ok = o3d.io.write_triangle_mesh(str(path), m, write_ascii=False)
    else:
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(vertices, np.float64)))
        pc.colors = o3d.utility.Vector3dVector(colors)
        ok = o3d.io.write_point_cloud(str(path), pc)
    if not ok:
        raise OSError(f"could not write {path}")


def instance_records(fused: FusedLabels) -> list[dict]:
    """[{id, label, score, vertices (sorted indices)}] of the fused instances."""
    out = []
    for iid, (label, score, _) in sorted(fused.instance_table.items()):
        out.append(dict(id=iid, label=label, score=score, vertices=np.flatnonzero(fused.instances == iid).tolist()))
    return out


def write_instances_json(path, records: list[dict]) -> None:
    Path(path).write_text(json.dumps({"version": VERSION, "instances": records}))


def read_instances_json(path) -> list[dict]:
    return json.loads(Path(path).read_text())["instances"]


def write_scannet_instances(out_dir, scene: str, records: list[dict], num_vertices: int) -> Path:
    """ScanNet's instance-benchmark layout: ``<scene>.txt`` with one line per instance
    ``pred_mask/<scene>_<k>.txt <label> <score>``, each mask one 0/1 per vertex."""
    out = Path(out_dir)
    (out / "pred_mask").mkdir(parents=True, exist_ok=True)
    lines = []
    for k, r in enumerate(records):
        mask = np.zeros(num_vertices, np.int64)
        mask[np.asarray(r["vertices"], np.int64)] = 1
        rel = f"pred_mask/{scene}_{k:03d}.txt"
        write_labels_txt(out / rel, mask)
        lines.append(f"{rel} {int(r['label'])} {float(r['score']):.6f}\n")
    (out / f"{scene}.txt").write_text("".join(lines))
    return out / f"{scene}.txt"


# --------------------------------------------------------------------------- transfer
def nearest_vertex(source: np.ndarray, target: np.ndarray, max_distance_m: float) -> np.ndarray:
    """For every ``target`` point, the index of the nearest ``source`` point within
    ``max_distance_m``, else -1."""
    from scipy.spatial import cKDTree

    src = np.asarray(source, np.float64)
    if len(src) == 0:
        return np.full(len(target), -1, np.int64)
    d, i = cKDTree(src).query(np.asarray(target, np.float64), k=1, distance_upper_bound=max_distance_m)
    return np.where(np.isfinite(d), i, -1).astype(np.int64)


def transfer_to_vertices(source_vertices: np.ndarray, source_values: np.ndarray, target_vertices: np.ndarray,
                         max_distance_m: float = 0.05) -> np.ndarray:
    """Values (labels or instance ids) of the reconstruction copied onto ground-truth vertices by
    nearest neighbour; 0 where no reconstruction vertex lies within ``max_distance_m``."""
    idx = nearest_vertex(source_vertices, target_vertices, max_distance_m)
    vals = np.asarray(source_values)
    out = np.zeros(len(idx), vals.dtype)
    out[idx >= 0] = vals[idx[idx >= 0]]
    return out


# --------------------------------------------------------------------------- scoring on GT vertices
@dataclass
class GroundTruthScore:
    """Confusions (ScanNet rules, ``tasks.metrics.semantic``) of a labelled reconstruction on the
    ground-truth vertices. ``confusion`` (the headline ``miou`` / ``macc``) counts the GT vertices
    the input frames observed (``tasks.metrics.scoring.observed_points``, the rule completeness uses), an
    unreconstructed one as an error: ScanNet's ground truth covers only surfaces its sensor saw, so
    a vertex no frame saw cannot be held against the method. ``confusion_all`` counts every GT
    vertex, ``confusion_reconstructed`` those with a reconstructed vertex within the transfer
    distance; ``reconstructed_share`` / ``observed_share`` are the shares of GT vertices that have
    one / were observed."""

    confusion: np.ndarray
    confusion_all: np.ndarray
    confusion_reconstructed: np.ndarray
    reconstructed_share: float
    observed_share: float
    nearest: Optional[np.ndarray] = None  # per GT vertex, the reconstructed vertex it took its label from (-1 = none)

    def metrics(self, prefix: str) -> dict:
        """``{prefix}miou``, ``{prefix}macc`` (observed GT vertices) and their ``_all`` and
        ``_reconstructed`` variants (None = no class to average)."""
        from tasks.metrics import semantic as sm

        def number(x):
            return None if x is None or not np.isfinite(x) else float(x)

        out = {}
        for suffix, conf in (("", self.confusion), ("_all", self.confusion_all), ("_reconstructed", self.confusion_reconstructed)):
            out[f"{prefix}miou{suffix}"] = number(sm.miou(conf))
            out[f"{prefix}macc{suffix}"] = number(sm.macc(conf))
        return out


def score_on_ground_truth(vertices: np.ndarray, labels: np.ndarray, est_poses: np.ndarray, gt_poses: np.ndarray,
                          gt_vertices: np.ndarray, gt_labels: np.ndarray, transfer_distance_m: float,
                          observed: Optional[np.ndarray] = None) -> Optional[GroundTruthScore]:
    """Score per-vertex NYU40 ``labels`` of a mesh built with ``est_poses`` on the ground-truth
    mesh: the mesh is brought into the ground truth's frame by the trajectories (as the score step
    does), each GT vertex takes the label of the nearest reconstructed vertex within
    ``transfer_distance_m`` (else 0, an error under ScanNet rules). ``observed`` (bool per GT
    vertex, from the score step) picks the vertices of the headline confusion; None counts all.
    None when fewer than 3 frames have both poses (no alignment)."""
    from tasks.metrics import semantic as sm
    from tasks.geometry.camera import transform
    from tasks.metrics.scoring import pose_alignment

    n = len(est_poses)
    both = (np.all(np.isfinite(np.reshape(est_poses, (n, -1))), axis=1)
            & np.all(np.isfinite(np.reshape(gt_poses, (n, -1))), axis=1))
    if both.sum() < 3:
        return None
    aligned = transform(pose_alignment(est_poses[both], gt_poses[both]), np.asarray(vertices, np.float64))
    labels, gt_labels = np.asarray(labels), np.asarray(gt_labels)
    near = nearest_vertex(aligned, gt_vertices, transfer_distance_m)
    pred = np.where(near >= 0, labels[np.maximum(near, 0)], 0) if len(labels) else np.zeros(len(near), np.int64)
    hit = near >= 0
    seen = np.ones(len(near), bool) if observed is None else np.asarray(observed, bool)
    if seen.shape != hit.shape:
        raise ValueError(f"observed has {seen.shape[0]} entries for {hit.shape[0]} ground-truth vertices")
    everything = sm.confusion_matrix(gt_labels, pred)
    return GroundTruthScore(sm.confusion_matrix(gt_labels[seen], pred[seen]), everything,
                            sm.confusion_matrix(gt_labels[hit], pred[hit]), float(hit.mean()) if len(hit) else 0.0,
                            float(seen.mean()) if len(seen) else 0.0, near)
