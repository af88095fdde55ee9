"""``semrecon score``: the scoring step applied to a trajectory and/or mesh another system wrote."""

from __future__ import annotations

import json
import os

import numpy as np
from omegaconf import DictConfig, OmegaConf

from flows import datasets
from flows.steps import GEOMETRY_STEPS, SceneContext, read_camera, run_step
from flows.store import ArtifactStore
from tasks import scoring as scoring_task
from tasks.io.trajectory import read_trajectory
from tasks.tracking import poses_from_trajectory


def _read_mesh(path: str) -> tuple[np.ndarray, np.ndarray]:
    import open3d as o3d

    if not os.path.exists(path):
        raise FileNotFoundError(f"mesh={path}: no such file")
    m = o3d.io.read_triangle_mesh(path)
    if len(m.vertices) == 0:
        raise ValueError(f"mesh={path}: no vertices could be read")
    return np.asarray(m.vertices), np.asarray(m.triangles)


def score_external(cfg: DictConfig, output_dir: str) -> dict:
    if not cfg.trajectory and not cfg.mesh:
        raise ValueError("semrecon score needs trajectory=<file> and/or mesh=<file>")
    ctx = SceneContext(ArtifactStore(cfg.paths.store), str(cfg.dataset.name), datasets.scene_id(cfg.dataset), cfg, bool(cfg.runner.progress))
    fr = ctx.store.open(run_step(GEOMETRY_STEPS[0], ctx, {}).ref)
    stamps, gt = fr["timestamps"][:], fr["gt_poses"][:]
    if cfg.trajectory:
        file_stamps, file_poses = read_trajectory(cfg.trajectory)
        est, _ = poses_from_trajectory(stamps, file_stamps, file_poses, float(cfg.scoring.max_difference_s), str(cfg.trajectory))
    else:
        est = gt.copy()  # no trajectory: the mesh is taken as already in the ground-truth frame
    rec_v, rec_f = _read_mesh(cfg.mesh) if cfg.mesh else (np.zeros((0, 3)), np.zeros((0, 3), np.int64))
    has_gt_mesh = "gt_vertices" in fr and bool(cfg.mesh)
    arrays = scoring_task.SceneArrays(
        camera=read_camera(fr), timestamps=stamps, valid=fr["valid"][:], gt_poses=gt, est_poses=est,
        depth=lambda i: fr["depth"][i], rec_vertices=rec_v, rec_faces=rec_f,
        gt_vertices=fr["gt_vertices"][:] if has_gt_mesh else None, gt_faces=fr["gt_faces"][:] if has_gt_mesh else None,
    )  # fmt: skip
    metrics = scoring_task.score_scene(arrays, OmegaConf.to_container(cfg.scoring, resolve=True))
    if not cfg.trajectory:
        for k in [k for k in metrics if k.startswith(("ate_", "rpe_", "trajectory_"))]:
            metrics.pop(k)  # est = gt here: a trajectory error of zero would mean nothing
    metrics.update(dataset=ctx.dataset, scene=ctx.scene, trajectory=cfg.trajectory, mesh=cfg.mesh)
    os.makedirs(output_dir, exist_ok=True)
    with open(os.path.join(output_dir, "metrics.json"), "w") as f:
        json.dump(metrics, f, indent=2)
    print("metrics: " + json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in metrics.items()}))
    return metrics
