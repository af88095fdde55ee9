"""Trajectory scores in the conventions of the TUM RGB-D benchmark (Sturm et al., IROS 2012).

Conventions (see ``tasks.geometry.camera``): poses are camera-to-world 4x4 matrices in metres, timestamps
are seconds. Translational errors are in metres, rotational errors in degrees.

What is taken from the TUM tools (``associate.py``, ``evaluate_ate.py``, ``evaluate_rpe.py`` of
``rgbd_benchmark_tools``) and where this module departs from them, on purpose:

* ``associate``: as ``associate.py``: every pair with ``|a - (b + offset)| < max_difference``
  (strict) is a candidate, candidates are taken greedily by increasing difference (ties by smaller
  a, then smaller b: the order of Python's tuple sort there), each stamp is used at most once, the
  result is sorted by stamp a. ``associate.py`` reads the files into dicts, so of several lines
  with the same stamp only the last survives; here too only the last index of a repeated stamp is
  a candidate.
* ATE: as ``evaluate_ate.py``: positions only, the estimate aligned to the ground truth by the
  closed-form least-squares rigid (Horn / Umeyama) transform, error = Euclidean distance per pair;
  rmse, mean, median, std (population, ``numpy.std``), min, max.
* RPE: the error of a pair (i, j) is ``inv(inv(G_i) G_j) @ (inv(P_i) P_j)`` (eq. 1 of the paper);
  the translational error is the norm of its translation, the rotational error its angle.
  ``evaluate_rpe.py`` itself computes ``ominus(ominus(P_j, P_i), ominus(G_j, G_i))`` =
  ``(inv(P_i) P_j) @ inv(inv(G_i) G_j)``: the same rotation angle (the two are conjugate) and a
  translation that differs in general: eq. 1 gives |t_P - t_Q| (the relative translations
  compared in the frame of camera i), the script's form mixes in the rotation error. On the real
  TUM pairs in ``../shared/data`` the RMSEs differ by under 2 %. ``rpe_formula="tum_script"``
  reproduces the script's numbers for comparisons with published tables. Pairs are taken at a
  fixed delta (the script's ``--fixed_delta``), all of them: no random subsampling to 10000
  pairs, and the pair that ends on the last frame is kept (the script drops it).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

VERSION = "1"


# --------------------------------------------------------------------------- association
def associate(
    stamps_a: np.ndarray, stamps_b: np.ndarray, max_difference: float = 0.02, offset: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Indices ``(idx_a, idx_b)`` of the stamps of a and b (seconds) matched as TUM's ``associate.py``.

    A pair is a candidate when ``|a - (b + offset)| < max_difference``; candidates are taken by
    increasing difference, each stamp at most once; the pairs come back sorted by stamp a. Of a
    stamp that occurs several times in one list only its last index can be matched (TUM reads the
    files into dicts). Stamps need not be sorted. Returns two int64 arrays of equal length.
    """
    a = np.asarray(stamps_a, dtype=np.float64).ravel()
    b = np.asarray(stamps_b, dtype=np.float64).ravel()
    if max_difference <= 0:
        raise ValueError(f"max_difference must be positive, got {max_difference}")
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        raise ValueError("timestamps must be finite")
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64))
    if a.size == 0 or b.size == 0:
        return empty
    ia = _last_of_each_value(a)
    ib = _last_of_each_value(b)
    # ib sorted by shifted stamp; for each a, the window of b within max_difference.
    bs = b[ib] + offset
    order = np.argsort(bs, kind="stable")
    ib, bs = ib[order], bs[order]
    lo = np.searchsorted(bs, a[ia] - max_difference, side="left")
    hi = np.searchsorted(bs, a[ia] + max_difference, side="right")
    counts = hi - lo
    if counts.sum() == 0:
        return empty
    cand_a = np.repeat(ia, counts)
    starts = np.repeat(lo, counts)
    within = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    pos_b = starts + within
    cand_b = ib[pos_b]
    diff = np.abs(a[cand_a] - bs[pos_b])
    keep = diff < max_difference
    cand_a, cand_b, diff = cand_a[keep], cand_b[keep], diff[keep]
    # Greedy by (difference, stamp a, stamp b), as Python sorts TUM's (diff, a, b) tuples.
    order = np.lexsort((b[cand_b], a[cand_a], diff))
    used_a = np.zeros(a.size, dtype=bool)
    used_b = np.zeros(b.size, dtype=bool)
    out_a, out_b = [], []
    for k in order:
        i, j = cand_a[k], cand_b[k]
        if not used_a[i] and not used_b[j]:
            used_a[i] = used_b[j] = True
            out_a.append(i)
            out_b.append(j)
    out_a = np.asarray(out_a, dtype=np.int64)
    out_b = np.asarray(out_b, dtype=np.int64)
    order = np.lexsort((b[out_b], a[out_a]))
    return out_a[order], out_b[order]


def _last_of_each_value(x: np.ndarray) -> np.ndarray:
    """Indices of the last occurrence of each distinct value of ``x``."""
    rev = x[::-1]
    _, first_in_rev = np.unique(rev, return_index=True)
    return np.sort(x.size - 1 - first_in_rev)


# --------------------------------------------------------------------------- alignment
def umeyama_alignment(src: np.ndarray, dst: np.ndarray, with_scale: bool = False) -> np.ndarray:
    """The 4x4 transform ``T`` minimising ``sum |dst_k - T src_k|^2`` over points (N, 3).

    Rigid (rotation + translation) by default, a similarity (``T[:3, :3] = s R``) with
    ``with_scale``. Umeyama (PAMI 1991): SVD of the cross-covariance with the sign of the last
    singular direction flipped when the best orthogonal matrix would be a reflection, so ``R`` is a
    proper rotation (det +1). Needs at least 3 points; with collinear points the rotation about the
    line is arbitrary (but the aligned points, hence the errors, are still optimal).
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise ValueError(f"src and dst must both be (N, 3), got {src.shape} and {dst.shape}")
    if src.shape[0] < 3:
        raise ValueError(f"alignment needs at least 3 point pairs, got {src.shape[0]}")
    if not (np.all(np.isfinite(src)) and np.all(np.isfinite(dst))):
        raise ValueError("alignment points must be finite")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / src.shape[0]
    U, d, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    scale = 1.0
    if with_scale:
        var_s = (xs**2).sum() / src.shape[0]
        if var_s <= 0:
            raise ValueError("cannot estimate a scale from coincident source points")
        scale = float(np.sum(d * np.diag(S)) / var_s)
    T = np.eye(4)
    T[:3, :3] = scale * R
    T[:3, 3] = mu_d - scale * R @ mu_s
    return T


# --------------------------------------------------------------------------- ATE
@dataclass
class AbsoluteTrajectoryError:
    """ATE statistics in metres over ``num_pairs`` frames; ``alignment`` maps the estimate's world
    frame into the ground truth's (4x4; a similarity when scale was estimated); ``num_dropped``
    frames had a non-finite pose on either side; ``errors_m`` is the per-frame error."""

    rmse: float
    mean: float
    median: float
    std: float
    min: float
    max: float
    alignment: np.ndarray
    num_pairs: int
    num_dropped: int = 0
    errors_m: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["alignment"] = self.alignment.tolist()
        d.pop("errors_m")
        return d


def absolute_trajectory_error(
    est_poses: np.ndarray, gt_poses: np.ndarray, align: bool = True, with_scale: bool = False
) -> AbsoluteTrajectoryError:
    """ATE of associated camera-to-world poses (N, 4, 4) (row k of each = the same instant).

    Only camera positions enter (as TUM's ``evaluate_ate.py``). With ``align`` the estimate is first
    mapped by the least-squares rigid (``with_scale``: similarity) transform onto the ground truth.
    Pairs where either pose has a NaN or inf are dropped and counted in ``num_dropped``.
    """
    est, gt = _check_pose_pair(est_poses, gt_poses)
    ok = np.all(np.isfinite(est), axis=(1, 2)) & np.all(np.isfinite(gt), axis=(1, 2))
    p_est, p_gt = est[ok, :3, 3], gt[ok, :3, 3]
    if p_est.shape[0] == 0:
        raise ValueError("no pair of finite poses to compare")
    T = umeyama_alignment(p_est, p_gt, with_scale) if align else np.eye(4)
    err = np.linalg.norm(p_est @ T[:3, :3].T + T[:3, 3] - p_gt, axis=1)
    return AbsoluteTrajectoryError(
        rmse=float(np.sqrt(np.mean(err**2))),
        mean=float(np.mean(err)),
        median=float(np.median(err)),
        std=float(np.std(err)),
        min=float(np.min(err)),
        max=float(np.max(err)),
        alignment=T,
        num_pairs=int(err.size),
        num_dropped=int((~ok).sum()),
        errors_m=err,
    )


# --------------------------------------------------------------------------- RPE
@dataclass
class RelativePoseError:
    """RPE over ``num_pairs`` pose pairs: translation in metres, rotation in degrees, per
    ``delta`` ``delta_unit``; ``num_dropped`` pairs touched a non-finite pose."""

    trans_rmse: float
    rot_rmse: float
    trans_mean: float
    rot_mean: float
    trans_median: float
    rot_median: float
    num_pairs: int
    delta: float
    delta_unit: str
    num_dropped: int = 0

    def to_dict(self) -> dict:
        return asdict(self)


def relative_pose_error(
    est_poses: np.ndarray,
    gt_poses: np.ndarray,
    delta: float = 1,
    delta_unit: str = "frames",
    stamps: np.ndarray | None = None,
    rpe_formula: str = "paper",
) -> RelativePoseError:
    """RPE of associated camera-to-world poses (N, 4, 4), row k of each at the same instant.

    Pairs: ``delta_unit="frames"``: all (i, i + delta) with i + delta < N (delta a positive int);
    ``"seconds"``: for each i with ``stamps[i] + delta <= stamps[-1]`` (stamps in seconds,
    increasing), j = the frame whose stamp is closest to ``stamps[i] + delta``, pairs with j == i
    dropped. Error of a pair: ``E = inv(inv(G_i) G_j) @ (inv(P_i) P_j)`` (``rpe_formula="paper"``,
    eq. 1 of Sturm et al.) or ``(inv(P_i) P_j) @ inv(inv(G_i) G_j)`` (``"tum_script"``, what
    ``evaluate_rpe.py`` computes); translational error = |translation of E| (m), rotational error
    = angle of E (deg), computed with atan2 rather than arccos so small angles keep their precision.
    """
    est, gt = _check_pose_pair(est_poses, gt_poses)
    n = est.shape[0]
    if delta_unit == "frames":
        if int(delta) != delta or delta < 1:
            raise ValueError(f"delta in frames must be a positive integer, got {delta}")
        i = np.arange(max(n - int(delta), 0))
        j = i + int(delta)
    elif delta_unit == "seconds":
        if stamps is None:
            raise ValueError("delta_unit='seconds' needs the stamps of the poses")
        t = np.asarray(stamps, dtype=np.float64).ravel()
        if t.shape[0] != n:
            raise ValueError(f"{t.shape[0]} stamps for {n} poses")
        if np.any(np.diff(t) <= 0):
            raise ValueError("stamps must be strictly increasing")
        if not delta > 0:
            raise ValueError(f"delta in seconds must be positive, got {delta}")
        i = np.nonzero(t + delta <= t[-1])[0]
        j = _closest_index(t, t[i] + delta)
        keep = j > i
        i, j = i[keep], j[keep]
    else:
        raise ValueError(f"delta_unit must be 'frames' or 'seconds', got {delta_unit!r}")
    if rpe_formula not in ("paper", "tum_script"):
        raise ValueError(f"rpe_formula must be 'paper' or 'tum_script', got {rpe_formula!r}")
    finite = np.all(np.isfinite(est), axis=(1, 2)) & np.all(np.isfinite(gt), axis=(1, 2))
    ok = finite[i] & finite[j]
    dropped = int((~ok).sum())
    i, j = i[ok], j[ok]
    if i.size == 0:
        raise ValueError(f"no pose pair {delta} {delta_unit} apart among {n} poses")
    rel_est = _inv_rigid(est[i]) @ est[j]
    rel_gt = _inv_rigid(gt[i]) @ gt[j]
    E = _inv_rigid(rel_gt) @ rel_est if rpe_formula == "paper" else rel_est @ _inv_rigid(rel_gt)
    trans = np.linalg.norm(E[:, :3, 3], axis=1)
    rot = np.degrees(rotation_angle(E[:, :3, :3]))
    return RelativePoseError(
        trans_rmse=float(np.sqrt(np.mean(trans**2))),
        rot_rmse=float(np.sqrt(np.mean(rot**2))),
        trans_mean=float(np.mean(trans)),
        rot_mean=float(np.mean(rot)),
        trans_median=float(np.median(trans)),
        rot_median=float(np.median(rot)),
        num_pairs=int(trans.size),
        delta=float(delta),
        delta_unit=delta_unit,
        num_dropped=dropped,
    )


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """Angle in radians, in [0, pi], of rotation matrices (..., 3, 3)."""
    R = np.asarray(R, dtype=np.float64)
    cos = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    w = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    sin = np.linalg.norm(w, axis=-1) / 2.0
    return np.arctan2(sin, cos)


# --------------------------------------------------------------------------- all in one
def score_trajectory(
    est_stamps: np.ndarray,
    est_poses: np.ndarray,
    ref_stamps: np.ndarray,
    ref_poses: np.ndarray,
    max_difference: float = 0.02,
    rpe_delta: float = 1.0,
    rpe_delta_unit: str = "seconds",
    with_scale: bool = False,
) -> dict:
    """Associate an estimate with a reference (stamps in s, camera-to-world poses in m), then ATE
    (rigid alignment; similarity with ``with_scale``) and RPE (default: drift per second, the TUM
    benchmark's usual setting; stamps of the estimate). Returns plain numbers for a results table.

    Association is ``associate(ref_stamps, est_stamps)``: TUM's ``evaluate_ate.py`` passes the
    ground truth first, which decides ties.
    """
    est_stamps = np.asarray(est_stamps, dtype=np.float64)
    ref_stamps = np.asarray(ref_stamps, dtype=np.float64)
    est_poses = np.asarray(est_poses, dtype=np.float64)
    ref_poses = np.asarray(ref_poses, dtype=np.float64)
    if est_stamps.shape[0] != est_poses.shape[0] or ref_stamps.shape[0] != ref_poses.shape[0]:
        raise ValueError("each trajectory needs one stamp per pose")
    i_ref, i_est = associate(ref_stamps, est_stamps, max_difference)
    if i_ref.size < 3:
        raise ValueError(
            f"only {i_ref.size} stamps associated within {max_difference} s "
            f"(estimate {est_stamps.min():.3f}-{est_stamps.max():.3f} s, reference "
            f"{ref_stamps.min():.3f}-{ref_stamps.max():.3f} s): wrong sequence or time offset?"
        )
    # RPE in seconds needs increasing stamps: order the pairs by the estimate's stamp.
    order = np.argsort(est_stamps[i_est], kind="stable")
    i_ref, i_est = i_ref[order], i_est[order]
    est, ref = est_poses[i_est], ref_poses[i_ref]
    ate = absolute_trajectory_error(est, ref, align=True, with_scale=with_scale)
    rpe = relative_pose_error(est, ref, rpe_delta, rpe_delta_unit, stamps=est_stamps[i_est])
    return {
        "ate_rmse_m": ate.rmse,
        "ate_mean_m": ate.mean,
        "ate_median_m": ate.median,
        "ate_std_m": ate.std,
        "ate_max_m": ate.max,
        "rpe_trans_rmse_m": rpe.trans_rmse,
        "rpe_rot_rmse_deg": rpe.rot_rmse,
        "rpe_num_pairs": rpe.num_pairs,
        "rpe_delta": rpe.delta,
        "rpe_delta_unit": rpe.delta_unit,
        "num_associated": int(i_ref.size),
        "num_est": int(est_stamps.shape[0]),
        "num_ref": int(ref_stamps.shape[0]),
        "num_dropped": ate.num_dropped,
        "alignment": ate.alignment.tolist(),
    }


# --------------------------------------------------------------------------- helpers
def _check_pose_pair(est_poses: np.ndarray, gt_poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    est = np.asarray(est_poses, dtype=np.float64)
    gt = np.asarray(gt_poses, dtype=np.float64)
    if est.ndim != 3 or est.shape[1:] != (4, 4) or gt.shape != est.shape:
        raise ValueError(f"poses must be two (N, 4, 4) arrays of equal N, got {est.shape} and {gt.shape}")
    return est, gt


def _inv_rigid(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms (..., 4, 4) (exact transpose-based inverse)."""
    R = T[..., :3, :3]
    Rt = np.swapaxes(R, -1, -2)
    out = np.zeros_like(T)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def _closest_index(sorted_values: np.ndarray, queries: np.ndarray) -> np.ndarray:
    """Index of the closest element of an increasing array for each query (ties: the lower)."""
    k = np.clip(np.searchsorted(sorted_values, queries), 1, len(sorted_values) - 1)
    left, right = sorted_values[k - 1], sorted_values[k]
    return np.where(queries - left <= right - queries, k - 1, k)
