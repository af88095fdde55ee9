"""Specification of the synthetic room generator (tasks.synthetic), the embedded default dataset.

Run: .venv/bin/pytest tests/test_synthetic.py -q -s   (-s shows the class statistics)
"""

from __future__ import annotations

import collections
import dataclasses

import numpy as np
import pytest
from scipy.spatial import cKDTree

from tasks.geometry.camera import backproject, is_rigid, transform
from tasks.segmentation.labels import NYU40_ID, NYU40_NAMES, SCANNET20_IDS
from tasks.synthetic import (
    Scene, SceneRenderer, SensorModel, SyntheticConfig, camera_path, generate_scene, look_pose, open_synthetic_sequence,
)  # fmt: skip
from tasks.synthetic.geometry import distance_to_polygon_edges, obb_overlap, points_in_polygon, stack_obbs

SEEDS = range(10)
SMALL = dict(width=160, height=120)


@pytest.fixture(scope="module")
def scenes() -> dict[int, Scene]:
    return {s: generate_scene(SyntheticConfig(seed=s)) for s in SEEDS}


def _frames_equal(a, b) -> bool:
    return all(np.array_equal(getattr(a, k), getattr(b, k)) for k in ("color", "depth", "pose", "labels", "instances"))


# ---------------------------------------------------------------- determinism


def test_same_seed_gives_identical_scene_frames_and_mesh():
    cfg = SyntheticConfig(seed=3, num_frames=5, **SMALL)
    a, b = open_synthetic_sequence(cfg), open_synthetic_sequence(cfg)
    for i in range(len(a)):
        assert _frames_equal(a[i], b[i]), f"frame {i} differs between two openings of the same config"
    ga, gb = a.ground_truth(), b.ground_truth()
    for k in ("vertices", "faces", "vertex_labels", "vertex_instances", "vertex_colors"):
        assert getattr(ga, k).tobytes() == getattr(gb, k).tobytes(), k
    other = open_synthetic_sequence(dataclasses.replace(cfg, seed=4))
    assert not np.array_equal(other[0].color, a[0].color)


def test_frame_is_identical_whatever_the_order_of_access():
    cfg = SyntheticConfig(seed=5, num_frames=6, **SMALL)
    first = open_synthetic_sequence(cfg)[4]
    seq = open_synthetic_sequence(cfg)
    for i in (0, 1, 2, 3, 5):
        seq[i]
    assert _frames_equal(first, seq[4])
    assert _frames_equal(seq[4], seq[4])


# Fingerprints of frames (tasks.synthetic VERSION "1"): the frames are part of the generator's
# contract (cached artifacts, the checkpoint's training rooms), so a change to the rooms, the
# camera path, the shading or the noise model must show here. Not their bytes: those depend on the
# CPU (Embree's ray casts and numpy's SIMD maths round differently on AVX-512 and AVX2), so each
# figure has a tolerance far below what any change to the generator moves it by. Seed 1 sees glass
# (the IR-dropout blobs draw), seed 2 does not. Key: (seed, width, height, num_frames, noise,
# frame); the camera path depends on num_frames. Value: (share of pixels with depth, their mean
# depth m, mean colour RGB, the labels present, instances, camera position m).
GOLDEN_FRAMES = {
    (1, 160, 120, 30, True, 0): (0.8458, 2.3648, (92.92, 88.93, 83.43), [1, 2, 5, 7, 9, 11, 15, 16, 22], 12,
                                 (0.899265, 2.221992, 1.42381)),
    (1, 160, 120, 30, True, 1): (0.8441, 2.3698, (93.28, 89.22, 83.63), [1, 2, 5, 7, 9, 11, 15, 16, 22], 12,
                                 (0.894111, 2.230177, 1.432559)),
    (2, 160, 120, 30, True, 0): (0.9845, 1.4884, (48.21, 55.10, 56.28), [1, 2, 8, 29], 4, (2.416682, -1.317261, 1.016716)),
    (2, 160, 120, 30, True, 1): (0.9835, 1.4989, (48.25, 55.20, 56.28), [1, 2, 8, 29], 4, (2.416871, -1.309553, 1.018217)),
    (0, 320, 240, 10, False, 0): (1.0, 1.9379, (106.66, 88.19, 104.86), [1, 4, 9, 18, 32], 8, (-0.010879, -0.628894, 1.339359)),
    (0, 640, 480, 8, True, 0): (0.8680, 1.8987, (106.66, 88.18, 104.86), [1, 4, 9, 18, 32], 8, (-0.010879, -0.628894, 1.339359)),
}


def _fingerprint(f) -> tuple:
    depth = np.asarray(f.depth, np.float64)
    valid = depth > 0
    return (valid.mean(), depth[valid].mean(), np.asarray(f.color, np.float64).reshape(-1, 3).mean(0),
            np.flatnonzero(np.bincount(np.asarray(f.labels).ravel())).tolist(), len(np.unique(f.instances)),
            np.asarray(f.pose)[:3, 3])


def test_frames_keep_their_content():
    for (seed, w, h, n, noise, i), want in GOLDEN_FRAMES.items():
        seq = open_synthetic_sequence(SyntheticConfig(seed=seed, width=w, height=h, num_frames=n, noise=noise))
        share, depth, colour, labels, instances, position = _fingerprint(seq[i])
        where = f"seed {seed} {w}x{h} noise={noise} frame {i} changed (bump tasks.synthetic.VERSION)"
        assert abs(share - want[0]) < 2e-3 and abs(depth - want[1]) < 2e-3, where
        assert np.allclose(colour, want[2], atol=0.3), where
        assert labels == want[3] and instances == want[4], where
        assert np.allclose(position, want[5], atol=1e-5), where


def test_frame_does_not_depend_on_the_shading_split(monkeypatch):
    import tasks.synthetic.render as render

    cfg = SyntheticConfig(seed=1, num_frames=1, width=320, height=240)
    split = open_synthetic_sequence(cfg)[0]
    monkeypatch.setattr(render, "_POOL_SIZE", 1)
    assert _frames_equal(split, open_synthetic_sequence(cfg)[0])


def test_frames_read_two_at_once_are_the_frames_in_order():
    from tasks.geometry.frames import read_checked_frames

    cfg = SyntheticConfig(seed=2, num_frames=5, **SMALL)
    seq = open_synthetic_sequence(cfg)
    got = list(read_checked_frames(open_synthetic_sequence(cfg), workers=2))
    assert [i for i, *_ in got] == list(range(5)) and all(err is None for *_, err in got)
    for i, frame, checked, _ in got:
        assert _frames_equal(frame, seq[i]), f"frame {i} differs when read on two threads"
        assert np.array_equal(checked.depth, frame.depth)


# ---------------------------------------------------------------- layout


def test_no_two_objects_interpenetrate(scenes):
    rng = np.random.default_rng(0)
    for seed, sc in scenes.items():
        solids = [(k, b) for k, o in enumerate(sc.objects) for b in o.solids()]
        owner = np.array([k for k, _ in solids])
        C, R, H = stack_obbs([b for _, b in solids])
        # 1. separating-axis test of every pair of boxes of different objects (1 mm tolerance)
        structure = np.array([sc.objects[k].mount == "structure" for k in owner])
        i, j = np.triu_indices(len(solids), 1)
        keep = (owner[i] != owner[j]) & ~(structure[i] & structure[j])  # walls meet floor and ceiling
        i, j = i[keep], j[keep]
        hit = obb_overlap(C[i], R[i], H[i], C[j], R[j], H[j], tol=1e-3)
        pairs = {(sc.objects[owner[a]].name, sc.objects[owner[b]].name) for a, b in zip(i[hit], j[hit])}
        assert not pairs, f"seed {seed}: overlapping volumes {sorted(pairs)[:5]}"
        # 2. sampled: points inside one object's solids are inside no other object's solids
        for k, b in solids:
            if sc.objects[k].mount == "structure":
                continue
            pts = b.center + (rng.uniform(-1, 1, (64, 3)) * np.maximum(b.half - 2e-3, 0)) @ b.R.T
            loc = np.einsum("kji,kpj->kpi", R, pts[None] - C[:, None])
            inside = np.all(np.abs(loc) < np.maximum(H - 1e-3, 0)[:, None], axis=2) & (owner != k)[:, None]
            assert not inside.any(), f"seed {seed}: {sc.objects[k].name} inside {sc.objects[owner[np.argmax(inside.any(1))]].name}"


def test_meshes_lie_in_their_solids_and_objects_stay_in_the_room(scenes):
    for seed, sc in scenes.items():
        for o in sc.furniture():
            C, R, H = stack_obbs(o.solids())
            loc = np.einsum("kji,kpj->kpi", R, o.vertices[None] - C[:, None])
            inside_any = np.all(np.abs(loc) <= H[:, None] + 1e-4, axis=2).any(0)
            assert inside_any.all(), f"seed {seed}: {o.name} has vertices outside its solids"
            assert points_in_polygon(o.vertices[:, :2], sc.footprint).all(), f"seed {seed}: {o.name} outside the room"
            assert o.vertices[:, 2].min() >= -1e-6 and o.vertices[:, 2].max() <= sc.height + 1e-6, f"seed {seed}: {o.name}"


def test_class_statistics_over_a_batch_of_seeds(scenes):
    rooms = collections.Counter()
    for sc in scenes.values():
        rooms.update(set(o.label for o in sc.objects))
    print("\nrooms (of %d) containing each ScanNet benchmark class:" % len(scenes))
    for lid in SCANNET20_IDS:
        print(f"  {NYU40_NAMES[lid]:>16s} {rooms[lid]:3d}")
    present = [lid for lid in SCANNET20_IDS if rooms[lid]]
    print("  benchmark classes present: %d / 20; other labels: %s" % (len(present), sorted(NYU40_NAMES[k] for k in rooms if k not in SCANNET20_IDS)))
    assert len(present) >= 10
    for seed, sc in scenes.items():
        labels = [o.label for o in sc.objects]
        assert NYU40_ID["door"] in labels and NYU40_ID["window"] in labels, f"seed {seed}: no door or window"
        assert 5 <= len(sc.furniture()) <= 20, f"seed {seed}: {len(sc.furniture())} objects"


def test_room_sizes_and_non_manhattan_option():
    sizes = []
    for s in range(5):
        sc = generate_scene(SyntheticConfig(seed=s, footprint="oblique", rotated_furniture=1.0))
        d = np.diff(np.vstack([sc.footprint, sc.footprint[:1]]), axis=0)
        ang = np.degrees(np.arctan2(d[:, 1], d[:, 0]) - np.arctan2(d[0, 1], d[0, 0])) % 90.0
        assert np.any((ang > 3) & (ang < 87)), f"seed {s}: oblique room has only right angles"
        sizes.append(np.ptp(sc.footprint, axis=0).max())
        assert 2.4 <= sc.height <= 3.0
    assert max(sizes) - min(sizes) > 0.5


def test_ground_truth_mesh_is_dense_and_labels_each_vertex_once():
    cfg = SyntheticConfig(seed=2, num_frames=1, **SMALL)
    gt = open_synthetic_sequence(cfg).ground_truth()
    v, f = gt.vertices, gt.faces
    edges = np.linalg.norm(v[f] - v[np.roll(f, 1, axis=1)], axis=-1)
    assert edges.max() <= cfg.gt_max_edge_m + 1e-9
    inst = gt.vertex_instances[f]
    assert np.all(inst[:, 0] == inst[:, 1]) and np.all(inst[:, 0] == inst[:, 2]), "a face spans two objects"
    assert gt.vertex_labels.dtype == np.uint16 and gt.vertex_instances.dtype == np.int32 and gt.vertex_colors.dtype == np.uint8
    assert np.all(gt.vertex_instances > 0) and len(np.unique(f)) == len(v)


# ---------------------------------------------------------------- rendering


def _wall_only(seed=0) -> tuple[Scene, object]:
    """A rotated room's longest wall (7 m), alone."""
    sc = generate_scene(SyntheticConfig(seed=seed, rotate_room=True, room_size_m=(7.0, 6.0), footprint="rect"))
    wall = max((o for o in sc.objects if o.label == NYU40_ID["wall"]), key=lambda o: np.ptp(o.vertices, axis=0).max())
    return dataclasses.replace(sc, objects=[wall]), wall


def _facing(wall, distance, yaw=0.0, pitch=0.0):
    """Pose facing the wall's centre from ``distance`` (turned by yaw, pitch), wall normal n."""
    n = wall.pose[:3, 1]
    centre = wall.vertices.mean(0)
    eye = centre + distance * n
    base = np.arctan2(-n[1], -n[0])
    return look_pose(eye, base + yaw, pitch), centre, n


def test_exact_depth_is_the_z_distance_and_pixels_backproject_onto_the_wall():
    sc, wall = _wall_only()
    cam = SyntheticConfig(**SMALL).camera()
    r = SceneRenderer(sc, cam)
    T, centre, n = _facing(wall, 1.0)
    out = r.render(T, None)
    assert np.all(out.labels == NYU40_ID["wall"]) and np.all(out.instances == wall.instance_id)
    np.testing.assert_allclose(out.depth, 1.0, atol=2e-6)  # fronto-parallel: z-depth = distance everywhere
    T, centre, n = _facing(wall, 1.0, yaw=np.radians(20), pitch=np.radians(8))
    out = r.render(T, None)
    assert out.depth.min() > 0
    pts = transform(T, backproject(out.depth, cam).reshape(-1, 3))
    err = np.abs((pts - centre) @ n)
    assert err.max() < 2e-5, f"pixel centres: max off-plane {err.max():.2e} m"
    # the same depth read with centres at u + 0.5 misses the plane by millimetres: the test sees half pixels
    shifted = dataclasses.replace(cam, cx=cam.cx + 0.5, cy=cam.cy + 0.5)
    err_half = np.abs((transform(T, backproject(out.depth, shifted).reshape(-1, 3)) - centre) @ n)
    assert err_half.max() > 1e-3


def test_noise_model_std_grows_with_distance_and_range_is_limited():
    sc, wall = _wall_only(1)
    cam = SyntheticConfig(**SMALL).camera()
    r = SceneRenderer(sc, cam, SensorModel())
    stds = []
    for k, d in enumerate((0.8, 1.6, 2.4, 3.2)):
        T, _, _ = _facing(wall, d)
        exact = r.render(T, None).depth
        noisy = r.render(T, np.random.default_rng(k)).depth
        ok = noisy > 0
        assert ok[exact > 0].mean() > 0.9, f"at {d} m only {ok[exact > 0].mean():.2f} valid"
        stds.append(np.std(noisy[ok] - exact[ok]))
        model = SensorModel.axial_std(d)
        assert 0.5 * model < stds[-1] < 2.5 * model + d * d / (39.4 * 8), f"at {d} m std {stds[-1]:.4f} vs model {model:.4f}"
    assert all(a < b for a, b in zip(stds, stds[1:])), f"std does not grow with distance: {stds}"
    for d, rng in ((0.25, None), (0.25, np.random.default_rng(0)), (4.7, None), (4.7, np.random.default_rng(1))):
        T, _, _ = _facing(wall, d)
        assert np.all(r.render(T, rng).depth == 0), f"depth at {d} m should be out of range"
    T, _, _ = _facing(wall, 4.3, yaw=np.radians(20))
    dep = r.render(T, np.random.default_rng(2)).depth
    assert np.all((dep == 0) | ((dep >= 0.3) & (dep <= 4.5)))


def test_noise_makes_holes_at_depth_edges_and_grazing_angles():
    cfg = SyntheticConfig(seed=0, num_frames=60, **SMALL)
    seq = open_synthetic_sequence(cfg)
    clean = open_synthetic_sequence(dataclasses.replace(cfg, noise=False))
    edge_holes, flat_holes = [], []
    for i in (0, 20, 40, 59):
        exact, noisy = clean[i].depth, seq[i].depth
        z = np.where(exact > 0, exact, np.nan)
        jump = np.zeros(z.shape, bool)
        dz = np.abs(np.diff(z, axis=1)) > 0.1 * np.fmin(z[:, 1:], z[:, :-1])
        jump[:, 1:] |= dz
        jump[:, :-1] |= dz
        far = np.ones(z.shape, bool)
        for s in range(-3, 4):
            far &= ~np.roll(jump, s, axis=1) & ~np.roll(jump, s, axis=0)
        if jump.any():
            edge_holes.append(np.mean(noisy[jump & (exact > 0)] == 0))
        flat_holes.append(np.mean(noisy[far & (exact > 0) & (seq[i].labels == NYU40_ID["wall"])] == 0))
    assert np.mean(edge_holes) > 0.3, f"holes at depth edges: {edge_holes}"
    assert np.mean(flat_holes) < 0.1, f"holes on plain walls: {flat_holes}"
    # grazing incidence: a wall seen at more than 80 deg from its normal loses most of its depth
    sc, wall = _wall_only(2)
    cam = cfg.camera()
    r = SceneRenderer(sc, cam)
    T, _, n = _facing(wall, 0.5, yaw=np.radians(65))
    noisy = r.render(T, np.random.default_rng(0)).depth
    exact = r.render(T, None).depth
    v, u = np.mgrid[0 : cam.height, 0 : cam.width]
    d = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones(u.shape)], -1) @ T[:3, :3].T
    incidence = np.degrees(np.arccos(np.abs(d @ n) / np.linalg.norm(d, axis=-1)))
    hit = exact > 0
    assert np.mean(noisy[hit & (incidence > 80)] == 0) > 0.5
    assert np.mean(noisy[hit & (incidence < 60)] == 0) < 0.05


def test_labels_and_colours_agree_with_the_ground_truth_mesh():
    cfg = SyntheticConfig(seed=1, num_frames=40, noise=False, **SMALL)
    seq = open_synthetic_sequence(cfg)
    gt = seq.ground_truth()
    tree = cKDTree(gt.vertices)
    for i in (0, 39):
        f = seq[i]
        ok = f.depth > 0
        pts = transform(f.pose, backproject(f.depth, seq.depth_camera)[ok])
        dist, nn = tree.query(pts)
        assert np.mean(dist < 0.03) > 0.99, f"frame {i}: points far from the GT mesh"
        assert np.mean(gt.vertex_labels[nn] == f.labels[ok]) > 0.97
        assert np.mean(gt.vertex_instances[nn] == f.instances[ok]) > 0.95
        close = dist < 0.004
        diff = np.abs(gt.vertex_colors[nn[close]].astype(int) - f.color[ok][close].astype(int))
        assert close.sum() > 20 and np.median(diff) <= 6, f"frame {i}: colours differ by {np.median(diff)}"


def test_colour_has_texture_gradients():
    f = open_synthetic_sequence(SyntheticConfig(seed=6, num_frames=2, noise=False, **SMALL))[1]
    g = f.color.astype(float).mean(2)
    inner = f.instances == np.roll(f.instances, 1, axis=1)
    grad = np.abs(np.diff(g, axis=1))[inner[:, 1:]]
    assert np.mean(grad > 0.5) > 0.2, "surfaces look flat-shaded"


# ---------------------------------------------------------------- camera path and sequence


def test_camera_path_stays_in_free_space_and_is_smooth(scenes):
    for seed, sc in list(scenes.items())[:6]:
        cfg = SyntheticConfig(seed=seed)
        path = camera_path(sc, cfg)
        p = path.poses[:, :3, 3]
        assert all(is_rigid(T) for T in path.poses)
        assert points_in_polygon(p[:, :2], sc.footprint).all() and distance_to_polygon_edges(p[:, :2], sc.footprint).min() > 0.2
        assert p[:, 2].min() >= 1.0 and p[:, 2].max() <= 1.8
        for o in sc.furniture():
            for b in o.solids():
                assert not b.contains(p, margin=0.15).any(), f"seed {seed}: camera inside {o.name}"
        v = np.diff(p, axis=0) * cfg.fps
        a = np.diff(v, axis=0) * cfg.fps
        assert np.linalg.norm(v, axis=1).max() < 2.5 * cfg.speed_mps
        assert np.linalg.norm(a, axis=1).max() < 3.0, f"seed {seed}: acceleration {np.linalg.norm(a, axis=1).max():.1f} m/s2"
        R = path.poses[:, :3, :3]
        cos = (np.einsum("nji,nji->n", R[:-1], R[1:]) - 1) / 2
        w = np.degrees(np.arccos(np.clip(cos, -1, 1))) * cfg.fps
        assert w.max() < 1.5 * cfg.max_angular_speed_dps, f"seed {seed}: {w.max():.0f} deg/s"
    fast = camera_path(scenes[0], SyntheticConfig(seed=0, fast_motion=True))
    vf = np.linalg.norm(np.diff(fast.poses[:, :3, 3], axis=0), axis=1) * 30
    assert vf.max() > 1.5 * 0.3 * 1.25


def test_sequence_contract():
    cfg = SyntheticConfig(seed=7, num_frames=3, **SMALL)
    seq = open_synthetic_sequence(cfg)
    assert (seq.dataset, seq.name, len(seq)) == ("synthetic", "room0007", 3)
    assert seq.has_poses and seq.has_labels and seq.depth_to_color is None
    c = seq.color_camera
    assert (c.width, c.height, c.fx, c.cx, c.cy) == (160, 120, 131.25, 79.5, 59.5)
    f = seq[2]
    assert f.index == 2 and f.timestamp == pytest.approx(2 / 30)
    assert f.color.shape == (120, 160, 3) and f.color.dtype == np.uint8
    assert f.depth.dtype == np.float32 and f.labels.dtype == np.uint16 and f.instances.dtype == np.int32
    assert is_rigid(f.pose) and (f.depth > 0).mean() > 0.3
    assert set(np.unique(f.labels)) <= set(range(41))
    with pytest.raises(IndexError):
        seq[3]
