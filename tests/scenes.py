"""Tiny exact scenes for unit tests: a box room with a sphere, rendered with integer pixel centres."""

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
