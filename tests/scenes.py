"""Tiny exact scenes for unit tests: a box room with a sphere, rendered with integer pixel centres."""

import math

import numpy as np

from tasks.geometry.camera import PinholeCamera


def look_at(eye, target):
    """Camera-to-world pose at ``eye`` looking at ``target`` (x right, y down, z forward)."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0, -1, 0])
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, np.cross(z, x), z, eye
    return T


def box_room_scene():
    """An Open3D RaycastingScene of a 4 x 3 x 2.5 m room (inside faces) with a 0.4 m sphere."""
    import open3d as o3d

    box = o3d.geometry.TriangleMesh.create_box(4, 3, 2.5)
    box.translate((-2, -1.5, -1.25))
    sphere = o3d.geometry.TriangleMesh.create_sphere(0.4, 40)
    sphere.translate((0.5, 0.3, 0.2))
    scene = o3d.t.geometry.RaycastingScene()
    for m in (box, sphere):
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(m))
    return scene


def render_depth(scene, camera: PinholeCamera, pose: np.ndarray) -> np.ndarray:
    """Exact z-depth (metres, 0 = no hit) with rays through integer pixel centres."""
    import open3d as o3d

    v, u = np.mgrid[0 : camera.height, 0 : camera.width]
    d = np.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones(u.shape)], -1).reshape(-1, 3)
    d = d @ pose[:3, :3].T
    rays = np.concatenate([np.repeat(pose[None, :3, 3], len(d), 0), d], 1).astype(np.float32)
    t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().reshape(camera.height, camera.width)
    return np.where(np.isfinite(t), t, 0).astype(np.float32)


def orbit_poses(n, radius=0.8, target=(0.5, 0.3, 0.2)):
    poses = []
    for k in range(n):
        a = k / n * 2 * np.pi
        eye = np.array([radius * np.cos(a), 0.3 * np.sin(a), 0.6 * np.sin(a)])
        poses.append(look_at(eye, target))
    return poses


# The ICP tracker's tests: 320x240 renders of the box room, a smooth texture (photometric term) or
# 7 cm blocks of random grey (ORB corners for relocalisation).
CAM = PinholeCamera(640, 480, 525.0, 525.0, 319.5, 239.5).scaled(320, 240)
N = 24


def relative_errors(est, gt):
    """Per-frame translation (m) and rotation (deg) errors of est against gt, both relative to
    their first frame (the tracker's world frame is its first camera)."""
    g0 = np.linalg.inv(gt[0])
    out = []
    for E, G in zip(est, gt):
        D = np.linalg.inv(g0 @ G) @ E
        c = np.clip((np.trace(D[:3, :3]) - 1) / 2, -1, 1)
        out.append((np.linalg.norm(D[:3, 3]), math.degrees(math.acos(c))))
    return np.array(out)


def trajectory(n=N):
    """A hand-held-like path inside the room: ~1 cm and ~0.7 deg per frame, looking at the sphere."""
    poses = []
    for k in range(n):
        a = k / n
        eye = np.array([-0.9 + 0.25 * a, 0.1 * np.sin(3 * a), -0.4 + 0.15 * a])
        target = np.array([0.5 + 0.3 * np.sin(2 * a), 0.3, 0.2 + 0.2 * a])
        poses.append(look_at(eye, target))
    return np.stack(poses)


def texture(points):
    """Grey value in [0, 255] of world points: smooth sinusoids along all three axes."""
    x, y, z = points[..., 0], points[..., 1], points[..., 2]
    s = np.sin(2 * np.pi * x / 0.23) + np.sin(2 * np.pi * y / 0.17) + np.sin(2 * np.pi * z / 0.19)
    return 128 + 35 * s


def render_rgbd(scene, pose):
    depth = render_depth(scene, CAM, pose)
    v, u = np.mgrid[0 : CAM.height, 0 : CAM.width]
    pts = np.stack([(u - CAM.cx) / CAM.fx * depth, (v - CAM.cy) / CAM.fy * depth, depth], -1)
    world = pts @ pose[:3, :3].T + pose[:3, 3]
    grey = np.where(depth > 0, texture(world), 0).clip(0, 255).astype(np.uint8)
    return np.repeat(grey[..., None], 3, axis=2), depth


def blocks(points):
    """Grey value of world points: one pseudo-random value per 7 cm cube."""
    c = np.floor(points / 0.07).astype(np.int64)
    return 30 + 0.8 * ((c[..., 0] * 73856093 ^ c[..., 1] * 19349663 ^ c[..., 2] * 83492791) % 251)


def render_blocks(scene, pose):
    """(colour, depth) of the box room painted with ``blocks``, at ``CAM``: ORB finds corners in it."""
    depth = render_depth(scene, CAM, pose)
    v, u = np.mgrid[0 : CAM.height, 0 : CAM.width]
    pts = np.stack([(u - CAM.cx) / CAM.fx * depth, (v - CAM.cy) / CAM.fy * depth, depth], -1)
    grey = np.where(depth > 0, blocks(pts @ pose[:3, :3].T + pose[:3, 3]), 0).clip(0, 255).astype(np.uint8)
    return np.repeat(grey[..., None], 3, axis=2), depth
