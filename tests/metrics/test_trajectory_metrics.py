"""Trajectory scores: hand-computed cases, TUM-convention checks, and the real TUM pairs when present."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tasks.metrics.trajectory import (
    absolute_trajectory_error,
    associate,
    relative_pose_error,
    rotation_angle,
    score_trajectory,
    umeyama_alignment,
)

TUM_DIR = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "tum_trajectories"


def rot_z(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def rigid(R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def random_trajectory(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.stack([rigid(random_rotation(rng), rng.normal(size=3)) for _ in range(n)])


# ----------------------------------------------------------------------------- association
def tum_associate_reference(first: list[float], second: list[float], offset: float, max_difference: float):
    """TUM associate.py's algorithm written out plainly (dict keys, tuple sort, greedy)."""
    first_keys, second_keys = list(dict.fromkeys(first)), list(dict.fromkeys(second))
    potential = sorted(
        (abs(a - (b + offset)), a, b) for a in first_keys for b in second_keys if abs(a - (b + offset)) < max_difference
    )
    matches = []
    for _, a, b in potential:
        if a in first_keys and b in second_keys:
            first_keys.remove(a)
            second_keys.remove(b)
            matches.append((a, b))
    return sorted(matches)


def test_associate_greedy_takes_the_closest_pair_first():
    a = np.array([1.000, 1.010, 2.0, 5.0])
    b = np.array([1.008, 2.015, 3.0])
    ia, ib = associate(a, b)
    # 1.010-1.008 (2 ms) beats 1.000-1.008 (8 ms); 5.0 and 3.0 have no partner.
    assert ia.tolist() == [1, 2] and ib.tolist() == [0, 1]


def test_associate_jitter_duplicates_unmatched_unsorted_offset():
    a = np.array([3.0, 0.0, 1.0, 2.0, 2.0, 9.0])  # unsorted, 2.0 twice, 9.0 unmatched
    b = np.array([2.004, 0.011, 0.995, 3.019, 7.0])  # jittered, 7.0 unmatched
    ia, ib = associate(a, b)
    assert a[ia].tolist() == [0.0, 1.0, 2.0, 3.0]  # sorted by stamp a
    assert ib.tolist() == [1, 2, 0, 3]
    assert 3 not in ia.tolist() and 4 in ia.tolist()  # of the repeated 2.0 the last index is used
    # the difference must be strictly below max_difference (as associate.py's "<")
    ia, ib = associate(np.array([0.0]), np.array([0.5]), max_difference=0.5)
    assert ia.size == 0
    # the offset is added to the second list's stamps
    ia, ib = associate(np.array([10.0, 11.0]), np.array([0.0, 1.0]), offset=10.003)
    assert ia.tolist() == [0, 1] and ib.tolist() == [0, 1]
    ia, ib = associate(np.array([10.0, 11.0]), np.array([0.0, 1.0]))
    assert ia.size == 0


def test_associate_matches_tum_algorithm_on_jittered_stamps():
    rng = np.random.default_rng(3)
    gt = np.round(np.cumsum(rng.uniform(0.005, 0.015, 400)), 4)
    est = np.round(np.sort(rng.uniform(0, gt[-1], 150)) + rng.normal(0, 0.004, 150), 6)
    est = np.concatenate([est, est[:5]])  # duplicates
    for offset in (0.0, 0.003):
        ref = tum_associate_reference(gt.tolist(), est.tolist(), offset, 0.02)
        ia, ib = associate(gt, est, 0.02, offset)
        assert list(zip(gt[ia].tolist(), est[ib].tolist())) == ref
        assert len(set(ia.tolist())) == ia.size and len(set(ib.tolist())) == ib.size


# ----------------------------------------------------------------------------- alignment / ATE
def test_rigid_offset_gives_zero_ate_and_the_inverse_alignment():
    gt = random_trajectory(30)
    A = rigid(rot_z(35.0) @ random_rotation(np.random.default_rng(7)), [2.0, -1.0, 0.5])
    est = A @ gt  # the estimate lives in a world frame moved by A
    ate = absolute_trajectory_error(est, gt)
    assert ate.rmse < 1e-9 and ate.max < 1e-9 and ate.num_pairs == 30
    np.testing.assert_allclose(ate.alignment, np.linalg.inv(A), atol=1e-9)
    # without alignment the error is the displacement of each position
    raw = absolute_trajectory_error(est, gt, align=False)
    np.testing.assert_allclose(raw.errors_m, np.linalg.norm(est[:, :3, 3] - gt[:, :3, 3], axis=1))


def test_known_translation_errors_give_the_hand_computed_statistics():
    gt = np.stack([rigid(np.eye(3), [k, 0, 0]) for k in range(4)])
    est = gt.copy()
    est[:, :3, 3] += [[0.03, 0, 0], [0, 0.04, 0], [0, 0, 0], [0, 0, -0.05]]
    ate = absolute_trajectory_error(est, gt, align=False)
    assert ate.rmse == pytest.approx(np.sqrt((0.03**2 + 0.04**2 + 0.05**2) / 4))  # 3.5355 cm
    assert ate.mean == pytest.approx(0.03)
    assert ate.median == pytest.approx(0.035)
    assert ate.min == pytest.approx(0.0) and ate.max == pytest.approx(0.05)
    assert ate.std == pytest.approx(np.std([0.03, 0.04, 0.0, 0.05]))
    # a non-finite pose drops the frame and is counted
    est_nan = np.concatenate([est, np.full((1, 4, 4), np.nan)])
    gt_more = np.concatenate([gt, gt[:1]])
    ate2 = absolute_trajectory_error(est_nan, gt_more, align=False)
    assert ate2.num_dropped == 1 and ate2.num_pairs == 4 and ate2.rmse == pytest.approx(ate.rmse)


def test_umeyama_with_scale_and_reflection():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(50, 3))
    R = random_rotation(rng)
    dst = 1.7 * src @ R.T + [1, 2, 3]
    T = umeyama_alignment(src, dst, with_scale=True)
    np.testing.assert_allclose(T[:3, :3], 1.7 * R, atol=1e-9)
    np.testing.assert_allclose(T[:3, 3], [1, 2, 3], atol=1e-9)
    T_rigid = umeyama_alignment(src, dst)
    assert np.linalg.det(T_rigid[:3, :3]) == pytest.approx(1.0)
    # a mirrored point set: the best proper rotation, never a reflection
    mirrored = src * [1, 1, -1]
    T_m = umeyama_alignment(src, mirrored)
    assert np.linalg.det(T_m[:3, :3]) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="at least 3"):
        umeyama_alignment(src[:2], dst[:2])


def test_umeyama_equals_tum_horn_alignment():
    """evaluate_ate.py's align(): W = sum outer(model_zc, data_zc); U, d, Vh = svd(W^T);
    S = diag(1, 1, -1) if det(U) det(Vh) < 0; rot = U S Vh; trans = mean(data) - rot mean(model)."""
    rng = np.random.default_rng(5)
    model = rng.normal(size=(40, 3))
    data = model @ random_rotation(rng).T + rng.normal(0, 0.05, size=(40, 3)) + [0.3, 0, -1]
    W = (model - model.mean(0)).T @ (data - data.mean(0))
    U, _, Vh = np.linalg.svd(W.T)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vh) < 0:
        S[2, 2] = -1
    rot = U @ S @ Vh
    trans = data.mean(0) - rot @ model.mean(0)
    T = umeyama_alignment(model, data)
    np.testing.assert_allclose(T[:3, :3], rot, atol=1e-10)
    np.testing.assert_allclose(T[:3, 3], trans, atol=1e-10)


# ----------------------------------------------------------------------------- RPE
def test_rpe_of_a_constant_translation_drift():
    gt = np.stack([rigid(np.eye(3), [0.10 * k, 0, 0]) for k in range(20)])
    est = np.stack([rigid(np.eye(3), [0.11 * k, 0, 0]) for k in range(20)])
    r1 = relative_pose_error(est, gt, delta=1)
    assert r1.trans_rmse == pytest.approx(0.01) and r1.trans_mean == pytest.approx(0.01)
    assert r1.rot_rmse == pytest.approx(0.0, abs=1e-9) and r1.num_pairs == 19
    r3 = relative_pose_error(est, gt, delta=3)
    assert r3.trans_rmse == pytest.approx(0.03) and r3.num_pairs == 17
    stamps = 100.0 + 0.1 * np.arange(20)  # 10 Hz: 0.5 s = 5 frames
    rs = relative_pose_error(est, gt, delta=0.5, delta_unit="seconds", stamps=stamps)
    assert rs.trans_rmse == pytest.approx(0.05) and rs.num_pairs == 15


def test_rpe_of_a_constant_rotation_drift_and_both_formulas():
    gt = np.stack([rigid(rot_z(2.0 * k), [0.1 * k, 0, 0]) for k in range(12)])
    est = np.stack([rigid(rot_z(2.5 * k), [0.1 * k, 0, 0]) for k in range(12)])
    paper = relative_pose_error(est, gt, delta=1)
    script = relative_pose_error(est, gt, delta=1, rpe_formula="tum_script")
    assert paper.rot_rmse == pytest.approx(0.5) and script.rot_rmse == pytest.approx(0.5)
    # hand computation for pair (i, i+1): Q = [Rz(2i)^T Rz(2i+2) | Rz(-2i) (0.1, 0, 0)],
    # P = [Rz(2.5) | Rz(-2.5i) (0.1, 0, 0)]; eq. 1: |t_P - t_Q| = 0.1 * |Rz(-2.5i) x - Rz(-2i) x|
    expected = [0.1 * 2 * np.sin(np.radians(0.5 * i) / 2) for i in range(11)]
    assert paper.trans_rmse == pytest.approx(np.sqrt(np.mean(np.square(expected))))


def test_rpe_drops_pairs_with_non_finite_poses_and_checks_arguments():
    gt = np.stack([rigid(np.eye(3), [0.1 * k, 0, 0]) for k in range(6)])
    est = gt.copy()
    est[2] = np.nan
    r = relative_pose_error(est, gt, delta=1)
    assert r.num_pairs == 3 and r.num_dropped == 2
    with pytest.raises(ValueError, match="stamps"):
        relative_pose_error(est, gt, delta=1.0, delta_unit="seconds")
    with pytest.raises(ValueError, match="delta_unit"):
        relative_pose_error(est, gt, delta=1, delta_unit="metres")


def test_rotation_angle_small_and_large():
    assert rotation_angle(rot_z(1e-6))[()] == pytest.approx(np.radians(1e-6), rel=1e-6)
    assert rotation_angle(rot_z(179.0))[()] == pytest.approx(np.radians(179.0))


def test_score_trajectory_on_a_synthetic_pair():
    gt = random_trajectory(60, seed=2)
    ref_stamps = np.arange(60) * 0.1
    est_stamps = ref_stamps[::2] + 0.003
    A = rigid(rot_z(10), [1, 0, 0])
    s = score_trajectory(est_stamps, A @ gt[::2], ref_stamps, gt)
    assert s["num_associated"] == 30 and s["ate_rmse_m"] < 1e-9 and s["rpe_trans_rmse_m"] < 1e-9
    np.testing.assert_allclose(np.array(s["alignment"]), np.linalg.inv(A), atol=1e-9)
    with pytest.raises(ValueError, match="associated"):
        score_trajectory(est_stamps + 100.0, gt[::2], ref_stamps, gt)


# ----------------------------------------------------------------------------- real TUM pairs
TUM_PAIRS = [
    ("freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-rgbdslam.txt"),
    ("fr2_desk_groundtruth.txt", "fr2_desk_ORB.txt"),
]


@pytest.fixture(scope="module")
def tum_data():
    if not TUM_DIR.is_dir():
        pytest.skip(f"real TUM trajectories not found at {TUM_DIR.resolve()} (../shared/data is not in a fresh clone)")
    from tasks.io.trajectory import read_tum_trajectory

    return {est: (read_tum_trajectory(TUM_DIR / gt), read_tum_trajectory(TUM_DIR / est)) for gt, est in TUM_PAIRS}


@pytest.mark.parametrize("gt_name,est_name", TUM_PAIRS)
def test_real_tum_pairs(tum_data, gt_name, est_name):
    (t_gt, P_gt), (t_est, P_est) = tum_data[est_name]
    s = score_trajectory(t_est, P_est, t_gt, P_gt)
    print(
        f"\n{est_name}: {s['num_associated']}/{s['num_est']} associated, ATE rmse {100 * s['ate_rmse_m']:.2f} cm "
        f"(mean {100 * s['ate_mean_m']:.2f}, median {100 * s['ate_median_m']:.2f}), RPE/1 s "
        f"{100 * s['rpe_trans_rmse_m']:.2f} cm, {s['rpe_rot_rmse_deg']:.2f} deg"
    )
    # Association: nearly every estimate stamp with a ground-truth stamp within 20 ms is matched
    # (fr2_desk's ground truth has gaps of up to 12 s, so not every estimate stamp can be).
    k = np.clip(np.searchsorted(t_gt, t_est), 1, len(t_gt) - 1)
    near = np.minimum(np.abs(t_gt[k] - t_est), np.abs(t_gt[k - 1] - t_est)) < 0.02
    assert s["num_associated"] >= 0.99 * near.sum()
    assert s["num_associated"] >= 0.7 * len(t_est)
    # TUM-reported magnitudes for such systems are 1-2 cm; a loose plausible range.
    assert 0.005 < s["ate_rmse_m"] < 0.20
    assert np.isfinite(s["rpe_trans_rmse_m"]) and np.isfinite(s["rpe_rot_rmse_deg"])
    # ATE and RPE are invariant to a rigid change of the estimate's world frame.
    W = rigid(random_rotation(np.random.default_rng(11)), [3.0, -2.0, 1.0])
    s2 = score_trajectory(t_est, W @ P_est, t_gt, P_gt)
    assert s2["ate_rmse_m"] == pytest.approx(s["ate_rmse_m"], rel=1e-6)
    assert s2["rpe_trans_rmse_m"] == pytest.approx(s["rpe_trans_rmse_m"], rel=1e-6)
    np.testing.assert_allclose(np.array(s2["alignment"]) @ W, np.array(s["alignment"]), atol=1e-6)
