"""Scoring step: trajectory error (ATE / RPE, TUM conventions) and reconstruction error against the
ground-truth mesh, for one scene. Which figures appear depends on what ground truth exists:

* ground-truth poses -> ``ate_rmse_m``, ``rpe_trans_rmse_m``, ``rpe_rot_rmse_deg``;
* a named reference trajectory (a peer's output, not ground truth) -> ``ate_vs_reference_rmse_m``;
* a ground-truth mesh (and poses to tell which part of it was observed) -> ``recon_accuracy_m``,
  ``recon_completeness_m``, ``recon_precision``, ``recon_recall``, ``recon_fscore``.

With tracked poses the reconstruction lives in the tracker's world frame (its first frame); it is
brought into the ground-truth frame by an SE(3) alignment of the trajectories. The ATE itself aligns
positions only, as the TUM benchmark does, but a short or straight path leaves the rotation about
the path nearly free (measured: 16 frames with 2.4 mm ATE gave a 12 cm mesh error), so the mesh is
aligned with the full poses: camera centres plus points 1 m along each camera axis.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Optional

import numpy as np

from tasks.metrics import mesh as mesh_metrics, trajectory as trajectory_metrics
from tasks.geometry.camera import PinholeCamera, transform

VERSION = f"4.m{mesh_metrics.VERSION}"  # with the mesh metrics' version: their samples are part of the result
# 4: the score step also stores which ground-truth vertices the frames saw (the semantic scores' set)


@dataclass
class SceneArrays:
    """The inputs of the score step. ``depth(i)`` loads frame i's depth (metres) on demand."""

    camera: PinholeCamera
    timestamps: np.ndarray  # (N,)
    valid: np.ndarray  # (N,) bool
    gt_poses: np.ndarray  # (N, 4, 4), NaN where unknown
    est_poses: np.ndarray  # (N, 4, 4), NaN where untracked
    depth: Callable[[int], np.ndarray]
    rec_vertices: np.ndarray
    rec_faces: np.ndarray
    gt_vertices: Optional[np.ndarray] = None
    gt_faces: Optional[np.ndarray] = None


def pose_alignment(est_poses: np.ndarray, gt_poses: np.ndarray, axis_m: float = 1.0) -> np.ndarray:
    """4x4 rigid transform taking the estimate's world into the ground truth's, fitted to camera
    centres and to points ``axis_m`` along each camera axis (so orientations count, not only path)."""
    offsets = np.vstack([np.zeros(3), np.eye(3) * axis_m])  # (4, 3) in camera frame

    def points(P: np.ndarray) -> np.ndarray:
        return (np.einsum("nij,kj->nki", P[:, :3, :3], offsets) + P[:, None, :3, 3]).reshape(-1, 3)

    return trajectory_metrics.umeyama_alignment(points(est_poses), points(gt_poses))


def _finite(poses: np.ndarray) -> np.ndarray:
    return np.all(np.isfinite(poses.reshape(len(poses), -1)), axis=1)


@dataclass
class SceneScore:
    metrics: dict[str, Any]  # flat, JSON-able (metres, degrees, shares)
    gt_vertex_observed: Optional[np.ndarray]  # (V,) bool: GT vertices the frames saw; None without a GT mesh


def score_scene(s: SceneArrays, cfg: dict[str, Any]) -> dict[str, Any]:
    """Metrics of one scene as a flat dict of JSON-able values (metres, degrees, shares)."""
    return score_scene_and_vertices(s, cfg).metrics


def score_scene_and_vertices(s: SceneArrays, cfg: dict[str, Any]) -> SceneScore:
    """The metrics and which ground-truth vertices the frames observed (the set the semantic scores
    count), decided in the same pass over the depth frames as completeness's surface samples."""
    out: dict[str, Any] = {}
    vertices_seen = None
    both = _finite(s.gt_poses) & _finite(s.est_poses)
    alignment = np.eye(4)
    if both.sum() >= 2:
        ate = trajectory_metrics.absolute_trajectory_error(s.est_poses[both], s.gt_poses[both], align=True)
        rpe = trajectory_metrics.relative_pose_error(s.est_poses[both], s.gt_poses[both], delta=int(cfg["rpe_delta_frames"]))
        alignment = pose_alignment(s.est_poses[both], s.gt_poses[both])
        out.update(
            ate_rmse_m=float(ate.rmse),
            ate_mean_m=float(ate.mean),
            ate_median_m=float(ate.median),
            ate_max_m=float(ate.max),
            rpe_trans_rmse_m=float(rpe.trans_rmse),
            rpe_rot_rmse_deg=float(rpe.rot_rmse),
            trajectory_pairs=int(both.sum()),
        )
    if cfg.get("reference_trajectory"):
        from tasks.io.trajectory import read_trajectory

        ref_stamps, ref_poses = read_trajectory(cfg["reference_trajectory"])
        tracked = _finite(s.est_poses)
        if ref_stamps is None:  # index-aligned formats (.log, pose/ folders)
            if len(ref_poses) != len(s.est_poses):
                raise ValueError(
                    f"{cfg['reference_trajectory']}: {len(ref_poses)} poses for {len(s.est_poses)} frames"
                )
            ref_stamps = s.timestamps
        r = trajectory_metrics.score_trajectory(
            s.timestamps[tracked], s.est_poses[tracked], ref_stamps, ref_poses, max_difference=float(cfg["max_difference_s"])
        )
        out.update(
            ate_vs_reference_rmse_m=float(r["ate_rmse_m"]),
            rpe_vs_reference_trans_rmse_m=float(r["rpe_trans_rmse_m"]),
            reference_trajectory=str(cfg["reference_trajectory"]),
            reference_pairs=int(r["num_associated"]),
        )
    if s.gt_vertices is not None and not (s.gt_faces is not None and len(s.gt_faces)):
        return SceneScore(out, observed_points(s.gt_vertices, s, cfg))
    if s.gt_vertices is not None:
        gt_known = _finite(s.gt_poses) & s.valid
        if not gt_known.any():
            out["recon_note"] = "no ground-truth poses: cannot tell which ground-truth surface was observed"
            return SceneScore(out, np.zeros(len(s.gt_vertices), bool))
        if both.sum() < 3:
            out["recon_note"] = "too few poses to align the reconstruction with the ground truth"
            return SceneScore(out, observed_points(s.gt_vertices, s, cfg))
        rec = transform(alignment, s.rec_vertices.astype(np.float64))
        points, _ = mesh_metrics.sample_surface(s.gt_vertices, s.gt_faces, float(cfg["gt_density_per_m2"]), int(cfg["seed"]))
        # one pass over the depth frames for the samples and the vertices (each point is decided alone)
        seen = observed_points(np.vstack([points, np.asarray(s.gt_vertices, np.float64)]), s, cfg)
        observed, vertices_seen = seen[: len(points)], seen[len(points):]
        r = mesh_metrics.reconstruction_metrics(
            rec, s.rec_faces, s.gt_vertices, s.gt_faces, points[observed], threshold_m=float(cfg["threshold_m"])
        )
        out.update(
            recon_accuracy_m=float(r.accuracy_m),
            recon_completeness_m=float(r.completeness_m),
            recon_precision=float(r.precision),
            recon_recall=float(r.recall),
            recon_fscore=float(r.fscore),
            recon_threshold_m=float(cfg["threshold_m"]),
            gt_observed_share=float(observed.mean()) if len(observed) else 0.0,
        )
    return SceneScore(out, vertices_seen)


def observed_points(points: np.ndarray, s: SceneArrays, cfg: dict[str, Any]) -> np.ndarray:
    """Which ground-truth points (N, 3), in the ground truth's frame, the input frames saw: bool (N,).

    The one visibility rule of the scores: every ``visibility_frame_stride``-th frame with a known
    ground-truth pose, depth beyond ``visibility_max_depth`` dropped (the TSDF does not fuse it),
    and the depth test of ``mesh_metrics.observed_mask`` at ``visibility_tolerance_m``. Completeness
    uses it on the surface samples, the semantic scores on the labelled ground-truth vertices
    (ScanNet's ground truth covers only what its sensor saw). All False without such poses."""
    gt_known = _finite(s.gt_poses) & s.valid
    if not gt_known.any():
        return np.zeros(len(points), bool)
    idx = np.flatnonzero(gt_known)[:: max(1, int(cfg["visibility_frame_stride"]))]
    far = float(cfg.get("visibility_max_depth") or np.inf)
    depths = (np.where(d <= far, d, 0) for d in (s.depth(int(i)) for i in idx))
    return mesh_metrics.observed_mask(points, s.gt_poses[idx], depths, s.camera, float(cfg["visibility_tolerance_m"]))
