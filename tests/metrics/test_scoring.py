"""The score step's glue (tasks/metrics/scoring.py)."""

import numpy as np

from tasks.metrics.scoring import pose_alignment


def test_mesh_alignment_uses_orientations_so_a_straight_path_is_not_ambiguous():
    # Cameras on a straight line: positions alone leave the rotation about the line free.
    gt = np.tile(np.eye(4), (10, 1, 1))
    gt[:, 0, 3] = np.linspace(0, 1, 10)
    W = np.eye(4)
    c, s = np.cos(0.7), np.sin(0.7)
    W[1:3, 1:3] = [[c, -s], [s, c]]  # a rotation about the path's own axis (x)
    W[:3, 3] = [0.3, -0.2, 1.0]
    est = np.einsum("ij,njk->nik", np.linalg.inv(W), gt)
    np.testing.assert_allclose(pose_alignment(est, gt), W, atol=1e-9)
