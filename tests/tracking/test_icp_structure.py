"""Plane structure for the ICP tracker (tasks.tracking.icp_structure): dominant planes from depth and the
plane-to-plane residuals (same plane, parallel, perpendicular) in ICP's normal equations."""

import numpy as np

from tasks.tracking.icp_structure import Plane, extract_planes, plane_normal_equations
from tasks.tracking.icp_params import ICPParams
from tasks.tracking.icp_registration import se3_exp
from tasks.tracking.icp_tracker import ICPTracker, track_icp
from tests.scenes import box_room_scene, look_at
from tests.scenes import CAM, relative_errors, render_rgbd, trajectory


def test_planes_of_a_room_corner_are_its_walls():
    eye = np.array([-0.5, 0.2, -0.3])
    pose = look_at(eye, [-2.0, -0.8, 1.25])  # towards the corner of the walls x = -2, z = 1.25
    _, depth = render_rgbd(box_room_scene(), pose)
    lvl = ICPTracker(CAM).prepare(None, depth).levels[-1]
    planes = extract_planes(lvl.V, lvl.N)
    assert len(planes) >= 2
    half = np.array([2.0, 1.5, 1.25])  # the room's half extents (tests/scenes.py)
    for pl in planes:
        n_world = pose[:3, :3] @ pl.normal
        axis = int(np.argmax(np.abs(n_world)))
        assert abs(n_world[axis]) > np.cos(np.radians(3))  # the walls are axis-aligned
        # The camera-facing normal of a wall points into the room: the wall is at -sign * half,
        # and the offset is the camera's distance to it.
        sign = np.sign(n_world[axis])
        assert abs(pl.offset - (sign * eye[axis] + half[axis])) < 0.03, pl


def test_plane_normal_equations_are_the_gradient():
    rng = np.random.default_rng(0)
    ref = [Plane(np.array([0.0, 0.0, -1.0]), 2.0, 0.5), Plane(np.array([1.0, 0.0, 0.0]), 1.0, 0.3)]
    T0 = se3_exp(np.array([0.01, -0.02, 0.015, 0.02, -0.01, 0.03]))
    # Source planes: the reference ones seen from T0, slightly off so every residual is nonzero.
    src = []
    for r in ref:
        n = T0[:3, :3].T @ r.normal
        n = n + rng.normal(0, 0.01, 3)
        n /= np.linalg.norm(n)
        src.append(Plane(n, r.offset + r.normal @ T0[:3, 3] + 0.01, r.share))
    T = np.eye(4)

    def cost(T):
        H, g, m = plane_normal_equations(src, ref, T)
        c = 0.0
        for s in src:
            n1 = T[:3, :3] @ s.normal
            d1 = s.offset - n1 @ T[:3, 3]
            for r in ref:
                w = min(s.share, r.share)
                if n1 @ r.normal > np.cos(np.radians(10)):
                    c += 0.5 * w * np.sum((n1 - r.normal) ** 2) + 0.5 * w * (d1 - r.offset) ** 2 * (abs(d1 - r.offset) < 0.05)
                elif abs(n1 @ r.normal) < np.sin(np.radians(10)):
                    c += 0.5 * w * (n1 @ r.normal) ** 2
        return c, g, m

    T = T0 @ se3_exp(np.array([0.005, 0.0, -0.004, 0.01, 0.0, -0.01]))
    c0, g, m = cost(T)
    assert m == 6  # two same-plane pairs (3 rows each counted as 2 constraints) and two perpendicular
    eps = 1e-6
    fd = np.array([(cost(se3_exp(e) @ T)[0] - cost(se3_exp(-e) @ T)[0]) / (2 * eps) for e in np.eye(6) * eps])
    np.testing.assert_allclose(fd, g, atol=1e-6 + 1e-3 * np.abs(g).max())


def test_tracking_with_the_plane_term_stays_exact():
    gt = trajectory()
    scene = box_room_scene()
    frames = [render_rgbd(scene, T) for T in gt]
    res = track_icp(((True, c, d) for c, d in frames), len(frames), CAM, ICPParams(plane_weight=0.01))
    assert not res.lost.any(), res.notes
    err = relative_errors(res.poses, gt)
    assert err[:, 0].max() < 0.005 and err[:, 1].max() < 0.5
