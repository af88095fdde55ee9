"""Compile (or load from numba's cache) the ICP tracker's kernels before a timed loop.

numba compiles a kernel at its first call for the argument types of that call, not their sizes.
On an empty cache the tracker's kernels took minutes on a loaded 2-core machine, inside the first
frames, and the run reported that as tracking speed (1.8 fps). ``warm_up`` runs the tracker with
the run's parameters on a few tiny frames of an analytic scene (a box room with a sphere), so
the per-frame path (pyramid, Gauss-Newton levels, checks), a keyframe switch with its refinement
and a lost frame are compiled before the real frames; whatever a run reaches only later (say loop
closure) still compiles when first used. On a warm cache the warm-up loads the kernels (~1 s).
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from tasks.geometry.camera import PinholeCamera

# A 4 x 3 x 2.5 m room seen from inside, and a 0.4 m sphere in it (the box room of the tests).
_ROOM_MIN = np.array([-2.0, -1.5, -1.25])
_ROOM_MAX = np.array([2.0, 1.5, 1.25])
_SPHERE_C = np.array([0.5, 0.3, 0.2])
_SPHERE_R = 0.4


def _look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, [0.0, -1.0, 0.0])
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, np.cross(z, x), z, eye
    return T


def _render(camera: PinholeCamera, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(colour uint8 HxWx3, z-depth float32 metres) of the room, pixel centres at integers."""
    v, u = np.mgrid[0 : camera.height, 0 : camera.width]
    d = np.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones(u.shape)], -1) @ pose[:3, :3].T
    o = pose[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(d > 0, (_ROOM_MAX - o) / d, (_ROOM_MIN - o) / d).min(-1)  # the wall the ray leaves by
        oc = o - _SPHERE_C
        b = d @ oc
        a = (d * d).sum(-1)
        disc = b * b - a * (oc @ oc - _SPHERE_R**2)
        ts = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
    t = np.where((disc > 0) & (ts > 0) & (ts < t), ts, t)  # z of d is 1 in the camera: t is the depth
    p = o + t[..., None] * d
    grey = 128 + 35 * (np.sin(p[..., 0] / 0.037) + np.sin(p[..., 1] / 0.027) + np.sin(p[..., 2] / 0.03))
    grey = np.repeat(grey.clip(0, 255).astype(np.uint8)[..., None], 3, axis=2)
    return grey, t.astype(np.float32)


def warm_up_frames(camera: PinholeCamera, num_frames: int = 8) -> tuple[list, PinholeCamera]:
    """(``num_frames`` (valid, colour, depth) frames, their camera): ``camera`` scaled to 160 pixels
    wide, a walk of 4 cm and ~2 deg per frame towards the sphere (a keyframe switch after ~5
    frames), and one frame without depth (a lost frame) before the last."""
    w = 160
    cam = camera.scaled(w, max(8, int(round(camera.height * w / camera.width))))
    frames = []
    for k in range(num_frames):
        eye = np.array([-1.2 + 0.04 * k, 0.05 * np.sin(0.3 * k), -0.5 + 0.01 * k])
        target = np.array([0.5, 0.3 - 0.03 * k, 0.2])
        color, depth = _render(cam, _look_at(eye, target))
        if k == num_frames - 2:
            depth = np.zeros_like(depth)
        frames.append((True, color, depth))
    return frames, cam


def warm_up(camera: PinholeCamera, params) -> float:
    """Seconds spent compiling (or loading) the tracker's kernels for ``params``
    (``tasks.tracking.icp_params.ICPParams``) on tiny frames; the result of that tracking is dropped."""
    from tasks.tracking.icp_tracker import track_icp

    t0 = time.perf_counter()
    frames, cam = warm_up_frames(camera)
    # Loop closure's pose graph is Open3D (nothing to compile) and ~0.1 s on its own: left out.
    lc = dataclasses.replace(params.loop_closure, enabled=False)
    try:
        track_icp(frames, len(frames), cam, dataclasses.replace(params, loop_closure=lc), prefetch=0)
    except ValueError:  # settings under which these frames do not track (depth_max_m < 1 m): compiled so far
        pass
    return time.perf_counter() - t0
