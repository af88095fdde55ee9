"""Loop closure over the ICP tracker's keyframes: loop candidates by pose proximity, verified by ICP
between the keyframes, then pose-graph optimisation (Open3D ``global_optimization``,
Levenberg-Marquardt with a line process that prunes false loops).

The graph has one node per keyframe (its camera-to-world pose as tracked) and two kinds of edges,
in Open3D's convention (``PoseGraphEdge(source, target, T_target_source, information)``):

* odometry: keyframe k to the keyframe its pose was measured against (``parents[k]``: k - 1 while
  tracking, the matched keyframe after a relocalisation), the tracked relative pose, certain. A
  keyframe anchored on a lost frame (parent -1: an unverified pose) gets a weak edge to k - 1, so a
  loop can move it.
* loop: keyframe j to an earlier keyframe i (at least ``min_keyframe_gap`` keyframes apart, so not
  what odometry already links) whose camera centres are within ``max_distance_m`` and whose
  optical axes are within ``max_angle_deg``; ICP from the tracked relative pose must converge with
  enough inliers, a low residual, a well-conditioned Hessian and a correction below
  ``max_correction_m`` / ``max_correction_deg``. Accepted loops are uncertain edges: the line
  process may still prune them when they disagree with the rest of the graph.

Information matrices are those of Open3D's ``get_information_matrix_from_point_clouds`` (sum of
G^T G over point-to-point correspondences, rotation first), computed from projective associations
on one pyramid level: Open3D's line process scales with the mean information(5, 5), i.e. the
correspondence count, so odometry and loop edges must be built the same way.

Every frame's pose is then corrected through the keyframe it was tracked against
(``correct_poses``): P_new = K_new @ inv(K_old) @ P_old. Pure functions: arrays and pyramids in,
arrays out; the registration is passed in (the tracker's numba ICP).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from tasks.tracking.poses import rotation_deg

VERSION = "1"


@dataclass(frozen=True)
class LoopClosureParams:
    enabled: bool = False  # off by default: benchmarks/tracking.py measures it on and off
    max_distance_m: float = 1.0  # candidate pairs: camera centres this close ...
    max_angle_deg: float = 40.0  # ... and optical axes this close
    min_keyframe_gap: int = 3  # keyframes this many apart at least (neighbours are odometry)
    max_candidates: int = 3  # verified per keyframe, nearest first
    min_inlier_share: float = 0.3  # ICP verification gates (share of the source pixels: overlap bounds it) ...
    max_rms_m: float = 0.01
    min_conditioning: float = 1e-4
    max_correction_m: float = 0.3  # ... and how far ICP may move from the tracked relative pose
    max_correction_deg: float = 15.0
    information_level: int = 1  # pyramid level of the information matrices (1: 160x120 for 640x480)
    information_max_dist_m: float = 0.03  # point-to-point correspondence gate of the information
    weak_information: float = 1.0  # information scale of an odometry edge to a lost-anchored keyframe
    edge_prune_threshold: float = 0.25  # Open3D's line-process pruning of loop edges
    preference_loop_closure: float = 1.0  # Open3D: weight of loop edges against odometry
    max_iterations: int = 100


@dataclass
class LoopClosureResult:
    """Optimised keyframe poses, and the loops tried / accepted by ICP / kept by the optimiser
    (pairs of keyframe indices, earlier first)."""

    keyframe_poses: np.ndarray
    candidates: list[tuple[int, int]] = field(default_factory=list)
    verified: list[tuple[int, int]] = field(default_factory=list)
    kept: list[tuple[int, int]] = field(default_factory=list)
    rejected: dict[tuple[int, int], str] = field(default_factory=dict)


def _inv(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def candidate_pairs(poses: np.ndarray, params: LoopClosureParams) -> list[tuple[int, int]]:
    """Keyframe pairs (i, j), i < j - gap, near in position and viewing direction; per j the
    ``max_candidates`` nearest."""
    centres = poses[:, :3, 3]
    axes = poses[:, :3, 2]
    cos_max = math.cos(math.radians(params.max_angle_deg))
    out = []
    for j in range(len(poses)):
        i = np.arange(max(0, j - params.min_keyframe_gap + 1))
        if len(i) == 0:
            continue
        d = np.linalg.norm(centres[i] - centres[j], axis=1)
        ok = (d < params.max_distance_m) & (axes[i] @ axes[j] > cos_max)
        for k in i[ok][np.argsort(d[ok])][: params.max_candidates]:
            out.append((int(k), j))
    return out


def information_matrix(src_level, ref_level, T: np.ndarray, max_dist: float) -> np.ndarray:
    """6x6 information (rotation, translation) of aligning ``src_level`` onto ``ref_level`` by
    ``T`` (source -> reference), as Open3D's ``get_information_matrix_from_point_clouds``:
    sum over correspondences of G^T G, G = [-[x]_x | I] at the reference point x. Correspondences
    are projective (the source point projected into the reference) within ``max_dist``."""
    P = src_level.V.reshape(-1, 3).astype(np.float64)
    P = P[P[:, 2] > 0]
    Q = P @ T[:3, :3].T + T[:3, 3]
    Q = Q[Q[:, 2] > 1e-6]
    h, w = ref_level.V.shape[:2]
    u = np.rint(ref_level.fx * Q[:, 0] / Q[:, 2] + ref_level.cx).astype(np.int64)
    v = np.rint(ref_level.fy * Q[:, 1] / Q[:, 2] + ref_level.cy).astype(np.int64)
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    X = ref_level.V[v[inside], u[inside]].astype(np.float64)
    ok = (X[:, 2] > 0) & (np.linalg.norm(Q[inside] - X, axis=1) < max_dist)
    X = X[ok]
    x, y, z = X[:, 0], X[:, 1], X[:, 2]
    zero, one = np.zeros_like(x), np.ones_like(x)
    G = np.stack(
        [np.stack([zero, z, -y, one, zero, zero], 1), np.stack([-z, zero, x, zero, one, zero], 1),
         np.stack([y, -x, zero, zero, zero, one], 1)], 1,
    )  # (n, 3, 6)  # fmt: skip
    return np.einsum("nki,nkj->ij", G, G)


def verify_loop(
    src, ref, T_init: np.ndarray, register: Callable, params: LoopClosureParams
) -> tuple[np.ndarray | None, str]:
    """(T source -> reference, "") when ICP from ``T_init`` confirms the pair, else (None, why)."""
    reg = register(src, ref, T_init)
    if not reg.ok:
        return None, reg.why or "ICP failed"
    if reg.inlier_share < params.min_inlier_share:
        return None, f"inlier share {reg.inlier_share:.2f}"
    if reg.rms_m > params.max_rms_m:
        return None, f"rms {reg.rms_m * 1e3:.1f} mm"
    if reg.conditioning < params.min_conditioning:
        return None, f"conditioning {reg.conditioning:.1e}"
    d = _inv(T_init) @ reg.T
    if np.linalg.norm(d[:3, 3]) > params.max_correction_m or rotation_deg(d) > params.max_correction_deg:
        return None, f"correction {np.linalg.norm(d[:3, 3]):.2f} m / {rotation_deg(d):.1f} deg"
    return reg.T, ""


def optimise_pose_graph(
    poses: np.ndarray,
    edges: Sequence[tuple[int, int, np.ndarray, np.ndarray, bool]],
    params: LoopClosureParams,
) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """Open3D LM pose-graph optimisation. ``edges``: (source, target, T_target_source, information,
    uncertain). Returns the optimised poses and the uncertain edges (source, target) that survived
    the line process."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    graph = reg.PoseGraph()
    for P in poses:
        graph.nodes.append(reg.PoseGraphNode(np.ascontiguousarray(P, dtype=np.float64)))
    for s, t, T, info, uncertain in edges:
        graph.edges.append(reg.PoseGraphEdge(int(s), int(t), np.ascontiguousarray(T, dtype=np.float64),
                                             np.ascontiguousarray(info, dtype=np.float64), uncertain=bool(uncertain)))
    option = reg.GlobalOptimizationOption(
        max_correspondence_distance=params.information_max_dist_m,
        edge_prune_threshold=params.edge_prune_threshold,
        preference_loop_closure=params.preference_loop_closure,
        reference_node=0,  # the first keyframe keeps the world frame
    )
    criteria = reg.GlobalOptimizationConvergenceCriteria()
    criteria.max_iteration = int(params.max_iterations)
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        reg.global_optimization(graph, reg.GlobalOptimizationLevenbergMarquardt(), criteria, option)
    out = np.stack([np.asarray(n.pose) for n in graph.nodes])
    kept = [(e.source_node_id, e.target_node_id) for e in graph.edges if e.uncertain]
    return out, kept


def close_loops(
    poses: np.ndarray,
    pyramids: Sequence,
    parents: Sequence[int],
    register: Callable,
    params: LoopClosureParams = LoopClosureParams(),
) -> LoopClosureResult:
    """Detect, verify and optimise loops over keyframes: ``poses`` (K, 4, 4) camera-to-world as
    tracked, ``pyramids`` their ``tasks.tracking.icp_frames.FramePyramid``, ``parents[k]`` the keyframe whose
    pose keyframe k was measured against (-1: anchored on a lost frame, unverified); ``register(src, ref, T_init)`` is the ICP (an
    ``ICPTracker.register``). The pose of keyframe 0 is kept."""
    poses = np.asarray(poses, dtype=np.float64)
    n = len(poses)
    result = LoopClosureResult(poses.copy())
    if n < params.min_keyframe_gap + 1:
        return result
    lvl = params.information_level
    edges = []
    for k in range(1, n):
        parent = int(parents[k])
        if parent < 0:
            edges.append((k, k - 1, _inv(poses[k - 1]) @ poses[k], params.weak_information * np.eye(6), False))
            continue
        T = _inv(poses[parent]) @ poses[k]
        info = information_matrix(pyramids[k].levels[lvl], pyramids[parent].levels[lvl], T, params.information_max_dist_m)
        edges.append((k, parent, T, info, False))
    result.candidates = candidate_pairs(poses, params)
    for i, j in result.candidates:
        T_init = _inv(poses[i]) @ poses[j]
        T, why = verify_loop(pyramids[j], pyramids[i], T_init, register, params)
        if T is None:
            result.rejected[(i, j)] = why
            continue
        result.verified.append((i, j))
        info = information_matrix(pyramids[j].levels[lvl], pyramids[i].levels[lvl], T, params.information_max_dist_m)
        edges.append((j, i, T, info, True))
    if not result.verified:
        return result
    result.keyframe_poses, kept = optimise_pose_graph(poses, edges, params)
    result.kept = sorted((t, s) for s, t in kept)
    for pair in result.verified:
        if pair not in result.kept:
            result.rejected[pair] = "pruned by the line process"
    return result


def correct_poses(poses: np.ndarray, anchors: np.ndarray, old_keyframes: np.ndarray, new_keyframes: np.ndarray) -> np.ndarray:
    """Frame poses moved with the keyframe each was tracked against (``anchors[i]``, -1 = none:
    the pose is kept, e.g. NaN for an invalid frame)."""
    out = poses.copy()
    delta = np.einsum("kij,kjl->kil", new_keyframes, np.stack([_inv(T) for T in old_keyframes]))
    has = anchors >= 0
    out[has] = np.einsum("nij,njl->nil", delta[anchors[has]], poses[has])
    return out


def close_tracked_loops(
    keyframes: Sequence, poses: np.ndarray, anchors: np.ndarray, register: Callable, params: LoopClosureParams,
    num_threads: int,
) -> tuple[np.ndarray, list, str]:
    """After the last frame of a tracking run: (the frame ``poses`` corrected, the loops kept as
    (earlier, later) keyframe frame indices, a note). ``keyframes``: the tracker's
    (``tasks.tracking.icp_keyframes.Keyframe``: pose, pyramid, parent, frame); ``anchors[i]``:
    frame i's keyframe; ``register`` and ``num_threads`` (numba's, set while it runs): the tracker's."""
    import numba

    old = np.stack([kf.pose for kf in keyframes])
    before = numba.get_num_threads()
    numba.set_num_threads(num_threads)
    try:
        lc = close_loops(old, [kf.pyramid for kf in keyframes], [kf.parent for kf in keyframes], register, params)
    finally:
        numba.set_num_threads(before)
    poses = correct_poses(poses, anchors, old, lc.keyframe_poses)
    loops = [(int(keyframes[a].frame), int(keyframes[b].frame)) for a, b in lc.kept]
    note = (f"loop closure: {len(lc.candidates)} candidates, {len(lc.verified)} verified by ICP, "
            f"{len(lc.kept)} kept by the pose graph")
    return poses, loops, note
