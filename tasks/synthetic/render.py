"""Rendering of the synthetic rooms with Open3D's RaycastingScene: z-depth, NYU40 labels,
instance ids and shaded colour, plus a Kinect-like depth noise model.

Rays are built here with pixel centres at INTEGER coordinates (``tasks.geometry.camera``): the camera-frame
direction of pixel (u, v) is ((u - cx) / fx, (v - cy) / fy, 1), so the hit distance along it is the
z-depth. (Open3D's ``create_rays_pinhole`` would put the centres at u + 0.5.)

Depth model when ``noise`` is on (Kinect v1 structured light, baseline b = 7.5 cm, disparity in
1/8 pixel at the sensor's native 640-pixel width, f' = fx * 640 / width):

* holes where the IR projector (at +b along the camera's x) cannot see the point (occlusion
  shadows beside foreground edges, from a second ray cast), at depth discontinuities (ragged:
  pixels next to a depth jump > 4 % drop with p = 0.6, the ring around them with p = 0.2),
  at grazing incidence (p rising from 0 at 72 deg to 1 at 85 deg), on glass (material
  ``ir_dropout``, in blobs), and 0.1 % speckle;
* axial noise: Gaussian in disparity with the depth std of Nguyen et al. 2012,
  sigma_z(z) = 0.0012 + 0.0019 (z - 0.4)^2 m, then disparity quantisation: d = round(8 f' b / z) / 8;
* range: depth outside [min_depth_m, max_depth_m] is 0 (with noise off as well).

Colour: albedo (procedural texture, ``tasks.synthetic.appearance``) x Lambertian shading
interpolated from the ground-truth mesh's vertices, so pixels and GT vertex colours agree; with
noise on, Gaussian sensor noise of ``color_noise_std`` 8-bit levels.
"""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d

from tasks.geometry.camera import PinholeCamera
from tasks.synthetic import render_kernels as kernels
from tasks.synthetic.appearance import _FLAT, _ROW, TEX_SIZE
from tasks.synthetic.scene import Scene, SceneMesh, scene_mesh

INVALID = np.iinfo(np.uint32).max
_POOL_SIZE = 2
_POOL: ThreadPoolExecutor | None = None
_POOL_LOCK = threading.Lock()


def _pool() -> ThreadPoolExecutor:
    """Threads for the per-pixel shading (the kernel releases the GIL; the result does not depend
    on the split)."""
    global _POOL
    with _POOL_LOCK:  # frames may be rendered on several threads at once
        if _POOL is None:
            _POOL = ThreadPoolExecutor(_POOL_SIZE, thread_name_prefix="synthetic-shade")
        return _POOL


@dataclass(frozen=True)
class SensorModel:
    """Depth sensor parameters (see the module docstring)."""

    min_depth_m: float = 0.3
    max_depth_m: float = 4.5
    baseline_m: float = 0.075
    disparity_subpixel: int = 8
    grazing_deg: tuple = (72.0, 85.0)
    edge_jump_rel: float = 0.04
    speckle: float = 0.001
    color_noise_std: float = 2.0

    @staticmethod
    def axial_std(z: np.ndarray) -> np.ndarray:
        """Depth noise std (m) at depth z (m), Nguyen et al. 2012."""
        return 0.0012 + 0.0019 * (z - 0.4) ** 2


@dataclass
class Render:
    color: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32 metres, 0 = invalid
    labels: np.ndarray  # (H, W) uint16 NYU40
    instances: np.ndarray  # (H, W) int32
    depth_exact: np.ndarray  # (H, W) float32 exact z-depth (inf = no hit)


class SceneRenderer:
    """Renders one scene from camera-to-world poses. Building it costs one BVH build."""

    def __init__(self, scene: Scene, camera: PinholeCamera, sensor: SensorModel = SensorModel(), mesh: SceneMesh | None = None, nthreads: int = 0):
        self.camera, self.sensor, self.nthreads = camera, sensor, nthreads
        m = scene_mesh(scene) if mesh is None else mesh
        self.mesh = m
        self.rs = o3d.t.geometry.RaycastingScene(nthreads=nthreads)
        self.rs.add_triangles(o3d.core.Tensor(m.vertices.astype(np.float32)), o3d.core.Tensor(m.faces.astype(np.uint32)))
        self.table, _ = scene.materials()
        self.face_label = np.append(np.array([o.label for o in scene.objects], np.uint16)[m.face_object], np.uint16(0))
        self.face_inst = np.append(np.array([o.instance_id for o in scene.objects], np.int32)[m.face_object], np.int32(0))
        self.face_mat = m.face_material.astype(np.int32)
        self.faces = m.faces
        # per face: uv at vertex 0 and its two edge deltas, shading at vertex 0 and its deltas
        uv, sh = m.uv[m.faces], m.shade[m.faces].astype(np.float64)
        attr = np.column_stack([uv[:, 0], uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0], sh[:, 0], sh[:, 1] - sh[:, 0], sh[:, 2] - sh[:, 0]])
        self.face_attr = np.vstack([attr, np.zeros((1, 9))]).astype(np.float32)  # last row: "no hit" (shade 0)
        self.face_mat = np.append(self.face_mat, np.int32(0))
        # IR dropout of each face's material; the "no hit" entry drops nothing
        self.face_ir = np.append(self.table.ir_dropout[m.face_material], np.float32(0)).astype(np.float32)
        self.tint = np.asarray(scene.lighting.tint, np.float32)
        v, u = np.mgrid[0 : camera.height, 0 : camera.width]
        self.dirs = np.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones(u.shape)], -1).reshape(-1, 3).astype(np.float32)
        self.inv_norm = (1.0 / np.linalg.norm(self.dirs, axis=1)).astype(np.float32)
        self.f_native = camera.fx * 640.0 / camera.width

    def _cast(self, T_wc: np.ndarray):
        R, t = T_wc[:3, :3], T_wc[:3, 3]
        rays = np.empty((len(self.dirs), 6), np.float32)
        rays[:, :3] = t
        rays[:, 3:] = self.dirs @ R.T.astype(np.float32)
        out = self.rs.cast_rays(o3d.core.Tensor.from_numpy(rays), nthreads=self.nthreads)  # no copy
        return rays, {k: out[k].numpy() for k in ("t_hit", "primitive_ids", "primitive_uvs", "primitive_normals")}

    def render(self, T_wc: np.ndarray, rng: np.random.Generator | None = None) -> Render:
        """Colour, depth, labels and instances at pose ``T_wc``; ``rng`` None = no noise."""
        cam = self.camera
        shape = (cam.height, cam.width)
        T_wc = np.asarray(T_wc, dtype=np.float64)
        rays, hit = self._cast(T_wc)
        n = len(rays)
        color = np.empty((n, 3), np.uint8)
        labels = np.empty(n, np.uint16)
        inst = np.empty(n, np.int32)
        z = np.empty(n, np.float32)
        valid = np.empty(n, bool)
        ir_drop = np.empty(n, np.float32)
        s = self.sensor
        # colour noise first: the draws' order is part of the frames' bytes (colour, then depth)
        if rng is not None and s.color_noise_std > 0:
            noise = rng.standard_normal((n, 3), dtype=np.float32)
        else:
            noise = np.empty((0, 3), np.float32)
        t = self.table
        args = (hit["primitive_ids"], hit["t_hit"], hit["primitive_uvs"], self.face_attr, self.face_mat, self.face_label,
                self.face_inst, self.face_ir, len(self.faces), t.base, t.delta, t.tex_offset, t.half_amount, t.texels_per_m,
                _FLAT, TEX_SIZE - 1, _ROW, self.tint, noise, np.float32(s.color_noise_std / 255.0),
                color, labels, inst, z, valid, ir_drop)  # fmt: skip
        # every pixel is shaded (a miss reads the appended all-zero face: black), in contiguous
        # parts on the pool's threads (the kernel releases the GIL; the result does not depend
        # on the split)
        cuts = np.linspace(0, n, _POOL_SIZE + 1).astype(int) if n > 20000 else np.array([0, n])
        list(_pool().map(lambda k: kernels.shade_pixels(cuts[k], cuts[k + 1], *args), range(len(cuts) - 1)))
        if rng is not None:
            depth = self._noisy_depth(T_wc, z, valid, ir_drop, rays, hit, rng)
        else:
            depth = np.where(np.isfinite(z) & (z >= s.min_depth_m) & (z <= s.max_depth_m), z, 0.0).astype(np.float32)
        return Render(color.reshape(shape + (3,)), depth.reshape(shape), labels.reshape(shape), inst.reshape(shape), z.reshape(shape))

    def _noisy_depth(self, T_wc, z, valid, ir_drop, rays, hit, rng) -> np.ndarray:
        """The sensor's depth (the module docstring's model) of the exact z-depth ``z``, range
        limits applied."""
        s, cam = self.sensor, self.camera
        H, W = cam.height, cam.width
        n = len(z)
        r = rng.random((3, n), dtype=np.float32)
        d = rays[:, 3:]
        # grazing incidence and depth discontinuities: neighbours whose depths differ by more
        # than 4 % plus what a surface seen at 70 deg incidence changes over one pixel (so
        # slanted planes are no edges); jumps drop with p = 0.6, the ring around them with 0.2
        fb = self.f_native * s.baseline_m
        c0, c1 = np.cos(np.radians(s.grazing_deg[0])), np.cos(np.radians(s.grazing_deg[1]))
        rel = np.float32(s.edge_jump_rel + np.tan(np.radians(70.0)) / cam.fx)
        jump = np.empty((H, W), np.uint8)
        ring = np.empty((H, W), bool)
        z_min = kernels.depth_edges(z.reshape(H, W), valid.reshape(H, W), rel, jump, ring)
        keep = np.empty(n, bool)
        kernels.keep_mask(valid, hit["primitive_normals"], d, self.inv_norm, float(c0), float(c1), r[0], r[1],
                          jump.reshape(-1), ring.reshape(-1), np.float32(0.6), np.float32(0.2), keep)  # fmt: skip
        # projector shadows: the ray from the projector (baseline along the camera's x) to the
        # point hits something first. A shadow lies along the image row within fb / z_near
        # pixels of a depth edge, so only pixels that near an edge are tested.
        if jump.any():
            z_near = max(float(z_min), s.min_depth_m) if np.isfinite(z_min) else 1.0
            reach = int(np.ceil(fb / z_near * W / 640.0)) + 1
            near = cv2.dilate(jump, np.ones((1, 2 * reach + 1), np.uint8)).astype(bool).ravel() & valid
            idx = np.flatnonzero(near)
            origin = T_wc[:3, 3].astype(np.float32)
            proj = (T_wc[:3, 3] + s.baseline_m * T_wc[:3, 0]).astype(np.float32)
            srays = np.empty((len(idx), 6), np.float32)
            srays[:, :3] = proj
            srays[:, 3:] = origin - proj + np.take(z, idx)[:, None] * np.take(d, idx, axis=0)
            occl = self.rs.test_occlusions(o3d.core.Tensor(srays), tnear=0.0, tfar=0.995, nthreads=self.nthreads).numpy()
            keep[idx[occl]] = False
        # glass and other IR-dark materials: blobs of missing depth
        blob = np.empty(0, np.float32)
        if ir_drop.any():
            coarse = rng.random((max(2, H // 12), max(2, W // 12))).astype(np.float32)
            blob = cv2.resize(coarse, (W, H), interpolation=cv2.INTER_LINEAR).ravel()
        # speckle, axial noise and disparity quantisation, range
        g = rng.standard_normal(n, dtype=np.float32)
        q = s.disparity_subpixel
        out = np.empty(n, np.float32)
        kernels.sensor_depth(z, valid, keep, blob, ir_drop, r[2], np.float32(s.speckle), g, np.float32(fb), np.float32(q),
                             np.float32(1.0 / q), np.float32(s.min_depth_m), np.float32(s.max_depth_m), out)  # fmt: skip
        return out
