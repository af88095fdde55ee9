"""``semrecon score``: the scoring step applied to a trajectory, mesh and/or per-vertex labels
another system wrote.

Labels (``labels=<file>``, ScanNet benchmark format: one NYU40 id per vertex of ``mesh=``) are
scored as the labels step scores label fusion (``tasks.segmentation.label_fusion.score_on_ground_truth``):
the mesh is brought into the ground truth's frame through ``trajectory=`` when given (else it is
taken as already there), every ground-truth vertex takes the label of the nearest mesh vertex
within ``fusion.transfer_distance_m`` (else unlabelled, an error), ScanNet rules; the run's
``labels.txt`` with its ``semantic_mesh.ply`` and ``trajectory.txt`` gives back its
``labelfusion_miou``. Outputs ``labels_miou`` / ``labels_macc`` (+ ``_reconstructed``) and
``per_class.csv`` (the paper's Table II layout).

Reconstruction scores need a ground-truth mesh: the dataset's (ScanNet, 3RScan, Replica's
``<scene>_mesh.ply``, synthetic rooms), or ``gt_mesh=<PLY/OBJ>`` for any dataset (world frame of
the dataset's ground-truth poses), which takes the dataset's place for ``mesh=``. Labels are
always scored on the dataset's labelled mesh.
"""

from __future__ import annotations

import json
import os

import numpy as np
from omegaconf import DictConfig, OmegaConf

from flows import datasets
from flows.artifacts import read_camera
from flows.pipeline import step_named
from flows.steps import SceneContext, run_step
from flows.store import ArtifactStore
from tasks.metrics import scoring as scoring_task
from tasks.io.trajectory import read_trajectory
from tasks.tracking.poses import poses_from_trajectory


def _read_mesh(path: str, option: str = "mesh") -> tuple[np.ndarray, np.ndarray]:
    import open3d as o3d

    if not os.path.exists(path):
        raise FileNotFoundError(f"{option}={path}: no such file")
    m = o3d.io.read_triangle_mesh(path)
    if len(m.vertices) == 0:
        raise ValueError(f"{option}={path}: no vertices could be read")
    return np.asarray(m.vertices), np.asarray(m.triangles)


def _ground_truth_mesh(cfg: DictConfig, fr) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(vertices, faces) that ``mesh=`` is scored against: ``gt_mesh=`` or the dataset's, else None."""
    path = cfg.get("gt_mesh")
    if path:
        v, f = _read_mesh(str(path), "gt_mesh")
        if not len(f):
            raise ValueError(f"gt_mesh={path}: no faces could be read (a ground-truth surface needs triangles)")
        return v, f
    if "gt_vertices" in fr:
        return fr["gt_vertices"][:], fr["gt_faces"][:]
    return None, None


def _read_labels(path: str, num_vertices: int, mesh: str) -> np.ndarray:
    from tasks.segmentation.label_fusion import read_labels_txt

    if not os.path.exists(path):
        raise FileNotFoundError(f"labels={path}: no such file")
    try:
        labels = read_labels_txt(path)
    except ValueError as e:
        raise ValueError(f"labels={path}: expected one integer NYU40 id per line ({e})") from e
    if len(labels) != num_vertices:
        raise ValueError(f"labels={path} has {len(labels)} lines but mesh={mesh} has {num_vertices} vertices")
    return labels


def score_labels(labels: np.ndarray, mesh_vertices: np.ndarray, est_poses: np.ndarray, fr, transfer_m: float, name: str,
                 output_dir: str, observed: np.ndarray | None = None) -> dict:
    """``labels_*`` metrics of per-vertex labels on the dataset's GT vertices (the headline on
    those ``observed``, as in a run); writes per_class.csv."""
    from tasks.segmentation.label_fusion import score_on_ground_truth
    from tasks.metrics.tables import write_table2_csv

    if "gt_vertex_labels" not in fr:
        raise ValueError("labels=: the dataset has no labelled ground-truth mesh to score them on")
    scored = score_on_ground_truth(mesh_vertices, labels, est_poses, fr["gt_poses"][:], fr["gt_vertices"][:],
                                   fr["gt_vertex_labels"][:], transfer_m, observed)
    if scored is None:
        raise ValueError("labels=: fewer than 3 frames have both poses, the mesh cannot be aligned")
    os.makedirs(output_dir, exist_ok=True)
    write_table2_csv(os.path.join(output_dir, "per_class.csv"), {name: scored.confusion})
    return {**scored.metrics("labels_"), "labels_gt_vertices_reconstructed_share": scored.reconstructed_share,
            "labels_gt_vertices_observed_share": scored.observed_share}


def score_external(cfg: DictConfig, output_dir: str) -> dict:
    if not cfg.trajectory and not cfg.mesh:
        raise ValueError("semrecon score needs trajectory=<file> and/or mesh=<file> (and mesh= for labels=<file>)")
    if cfg.labels and not cfg.mesh:
        raise ValueError(f"labels={cfg.labels}: give mesh=<the PLY whose vertices the labels belong to>")
    if cfg.get("gt_mesh") and not cfg.mesh:
        raise ValueError(f"gt_mesh={cfg.gt_mesh}: give mesh=<the reconstruction to score against it>")
    ctx = SceneContext(ArtifactStore(cfg.paths.store), str(cfg.dataset.name), datasets.scene_id(cfg.dataset), cfg, bool(cfg.runner.progress))
    fr = ctx.store.open(run_step(step_named("frames", cfg), ctx, {}).ref)
    stamps, gt = fr["timestamps"][:], fr["gt_poses"][:]
    if cfg.trajectory:
        file_stamps, file_poses = read_trajectory(cfg.trajectory)
        est, _ = poses_from_trajectory(stamps, file_stamps, file_poses, float(cfg.scoring.max_difference_s), str(cfg.trajectory))
    else:
        est = gt.copy()  # no trajectory: the mesh is taken as already in the ground-truth frame
    rec_v, rec_f = _read_mesh(cfg.mesh) if cfg.mesh else (np.zeros((0, 3)), np.zeros((0, 3), np.int64))
    labels = _read_labels(str(cfg.labels), len(rec_v), str(cfg.mesh)) if cfg.labels else None  # fail before scoring
    gt_v, gt_f = _ground_truth_mesh(cfg, fr) if cfg.mesh else (None, None)
    arrays = scoring_task.SceneArrays(
        camera=read_camera(fr), timestamps=stamps, valid=fr["valid"][:], gt_poses=gt, est_poses=est,
        depth=lambda i: fr["depth"][i], rec_vertices=rec_v, rec_faces=rec_f,
        gt_vertices=gt_v, gt_faces=gt_f,
    )  # fmt: skip
    metrics = scoring_task.score_scene(arrays, OmegaConf.to_container(cfg.scoring, resolve=True))
    if not cfg.trajectory:
        for k in [k for k in metrics if k.startswith(("ate_", "rpe_", "trajectory_"))]:
            metrics.pop(k)  # est = gt here: a trajectory error of zero would mean nothing
    if cfg.labels:
        observed = (scoring_task.observed_points(fr["gt_vertices"][:], arrays, OmegaConf.to_container(cfg.scoring, resolve=True))
                    if "gt_vertices" in fr else None)  # fmt: skip
        metrics.update(score_labels(labels, rec_v, est, fr, float(cfg.fusion.transfer_distance_m),
                                    os.path.basename(str(cfg.labels)), output_dir, observed))
    metrics.update(dataset=ctx.dataset, scene=ctx.scene, trajectory=cfg.trajectory, mesh=cfg.mesh, labels=cfg.labels,
                   gt_mesh=cfg.get("gt_mesh"))
    os.makedirs(output_dir, exist_ok=True)
    with open(os.path.join(output_dir, "metrics.json"), "w") as f:
        json.dump(metrics, f, indent=2)
    print("metrics: " + json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in metrics.items()}))
    return metrics
