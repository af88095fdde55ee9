"""Relocalisation of a lost frame against keyframes: ORB features (OpenCV) matched to each
keyframe's features, whose 3D points come from the keyframe's depth; a RANSAC PnP absolute pose
(``pycolmap.estimate_and_refine_absolute_pose``: LO-RANSAC + non-linear refinement); the caller
then refines it by ICP against the keyframe and accepts it only when both agree.

Conventions: ``tasks.geometry.camera`` (pixel centres at integer coordinates; the same convention is used
for the 2D points and COLMAP's principal point, so no shift is needed). 3D points are in the
keyframe's camera frame, so a keyframe whose pose a loop closure later changes keeps valid
features. Pure functions: images and arrays in, arrays out.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from tasks.geometry.camera import PinholeCamera

VERSION = "1"


@dataclass(frozen=True)
class RelocalisationParams:
    enabled: bool = True  # try it on lost frames (costs ORB on each keyframe, when first needed)
    num_features: int = 600  # ORB keypoints per image
    ratio: float = 0.8  # Lowe's ratio test of the nearest / second-nearest descriptor distance
    min_matches: int = 25  # a keyframe needs this many ratio-test matches to be tried
    keyframes_to_try: int = 3  # the keyframes with the most matches, best first
    max_error_px: float = 3.0  # RANSAC reprojection threshold
    min_inliers: int = 20  # PnP inliers needed
    min_inlier_ratio: float = 0.3  # PnP inliers / matches needed
    max_icp_disagreement_m: float = 0.05  # PnP and its ICP refinement must agree this well ...
    max_icp_disagreement_deg: float = 3.0  # ... in translation and rotation
    # Keyframe memory (tasks.tracking.icp_tracker): besides the current keyframe, the full pyramid (~2.7 MB
    # at 320x240) is kept for this many most recently made or used keyframes; older ones keep only
    # their features and the coarser pyramid levels (~0.6 MB: 160x120 and 80x60 vertex/normal maps),
    # against which relocalisation's ICP check runs.
    full_keyframes: int = 2
    max_keyframes: int = 0  # relocalisation targets kept at most (0: all); over it the most redundant goes
    # A keyframe's ORB features are made at the first relocalisation that needs them, from the grey
    # image and millimetre depth it keeps until then (0.9 MB at 640x480), not when it is made: most
    # sequences never lose a frame (benchmarks/tracking.py, v6 variant: 0.32-0.51 ms more per frame
    # in 3 of 4 sequences; DESIGN.md "Lazy keyframe features"). False: made with the keyframe.
    lazy_features: bool = True


@dataclass
class Features:
    """ORB keypoints (n, 2) float64 pixels, descriptors (n, 32) uint8 and, for keyframes, 3D points
    (n, 3) in the camera frame (metres) of the keypoints that have depth."""

    uv: np.ndarray
    descriptors: np.ndarray
    points: Optional[np.ndarray] = None


def _gray(color: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.cvtColor(np.ascontiguousarray(color, dtype=np.uint8), cv2.COLOR_RGB2GRAY)


def _orb(gray: np.ndarray, params: RelocalisationParams):
    import cv2

    orb = cv2.ORB_create(nfeatures=int(params.num_features))
    kps, desc = orb.detectAndCompute(gray, None)
    if desc is None:
        return np.zeros((0, 2)), np.zeros((0, 32), np.uint8)
    return np.array([k.pt for k in kps], dtype=np.float64), desc


def frame_features(color: np.ndarray, params: RelocalisationParams = RelocalisationParams()) -> Features:
    uv, desc = _orb(_gray(color), params)
    return Features(uv, desc)


@dataclass
class KeyframeImage:
    """What a keyframe keeps to make its features later (``lazy_features``): the grey image and
    the depth in millimetres (uint16; 0 = none), rounded to 0.5 mm at most."""

    gray: np.ndarray
    depth_mm: np.ndarray

    @classmethod
    def of(cls, color: np.ndarray, depth: np.ndarray) -> "KeyframeImage":
        from tasks.mapping.tsdf_mesh import depth_to_mm  # one compiled pass

        mm = np.empty(depth.shape, np.uint16)
        depth_to_mm(np.asarray(depth, dtype=np.float32), mm)
        return cls(_gray(color), mm)

    def features(self, camera: PinholeCamera, params: RelocalisationParams, depth_min_m: float, depth_max_m: float) -> Features:
        depth = self.depth_mm.astype(np.float32) / np.float32(1000.0)
        return _keyframe_features(self.gray, depth, camera, params, depth_min_m, depth_max_m)


def keyframe_features(
    color: np.ndarray, depth: np.ndarray, camera: PinholeCamera, params: RelocalisationParams = RelocalisationParams(),
    depth_min_m: float = 0.1, depth_max_m: float = 5.0, max_rel_spread: float = 0.03,
) -> Features:
    """Features of a keyframe with their 3D points; keypoints without depth, or on a depth edge
    (the 3x3 neighbourhood spreads more than ``max_rel_spread`` of z: the point would be a guess
    between two surfaces), are dropped."""
    return _keyframe_features(_gray(color), depth, camera, params, depth_min_m, depth_max_m, max_rel_spread)


def _keyframe_features(
    gray: np.ndarray, depth: np.ndarray, camera: PinholeCamera, params: RelocalisationParams,
    depth_min_m: float = 0.1, depth_max_m: float = 5.0, max_rel_spread: float = 0.03,
) -> Features:
    uv, desc = _orb(gray, params)
    if len(uv) == 0:
        return Features(uv, desc, np.zeros((0, 3)))
    # ORB's keypoint coordinates put pixel centres at integers, as semrecon does.
    u = np.clip(np.rint(uv[:, 0]).astype(int), 1, depth.shape[1] - 2)
    v = np.clip(np.rint(uv[:, 1]).astype(int), 1, depth.shape[0] - 2)
    win = np.stack([depth[v + dv, u + du] for dv in (-1, 0, 1) for du in (-1, 0, 1)], 1)
    z = depth[v, u].astype(np.float64)
    ok = (z >= depth_min_m) & (z <= depth_max_m) & (win.min(1) > 0)
    ok &= (win.max(1) - win.min(1)) <= max_rel_spread * np.maximum(z, 1e-6)
    z = z[ok]
    pts = np.stack([(uv[ok, 0] - camera.cx) / camera.fx * z, (uv[ok, 1] - camera.cy) / camera.fy * z, z], 1)
    return Features(uv[ok], desc[ok], pts)


def match(query: Features, train: Features, ratio: float) -> np.ndarray:
    """(m, 2) index pairs (query, train) passing the ratio test, one per train feature at most."""
    import cv2

    if len(query.descriptors) < 2 or len(train.descriptors) < 2:
        return np.zeros((0, 2), int)
    knn = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(query.descriptors, train.descriptors, k=2)
    pairs = {}
    for m in knn:
        if len(m) == 2 and m[0].distance < ratio * m[1].distance:
            best = pairs.get(m[0].trainIdx)
            if best is None or m[0].distance < best[1]:
                pairs[m[0].trainIdx] = (m[0].queryIdx, m[0].distance)
    return np.array([(q, t) for t, (q, _) in pairs.items()], int).reshape(-1, 2)


def rank_keyframes(query: Features, keyframes: list[Features], params: RelocalisationParams) -> list[tuple[int, np.ndarray]]:
    """(keyframe index, matches) of the keyframes with at least ``min_matches``, most first."""
    found = [(k, match(query, f, params.ratio)) for k, f in enumerate(keyframes)]
    found = [(k, m) for k, m in found if len(m) >= params.min_matches]
    found.sort(key=lambda km: -len(km[1]))
    return found[: params.keyframes_to_try]


def absolute_pose(
    query: Features, keyframe: Features, matches: np.ndarray, camera: PinholeCamera, params: RelocalisationParams
) -> tuple[Optional[np.ndarray], int, str]:
    """(T keyframe-camera -> query-camera 4x4, inliers, "") by RANSAC PnP, or (None, inliers, why)."""
    import pycolmap

    cam = pycolmap.Camera(model="PINHOLE", width=camera.width, height=camera.height,
                          params=[camera.fx, camera.fy, camera.cx, camera.cy])
    opts = pycolmap.AbsolutePoseEstimationOptions()
    opts.ransac.max_error = float(params.max_error_px)
    opts.ransac.random_seed = 0  # reproducible runs
    res = pycolmap.estimate_and_refine_absolute_pose(
        query.uv[matches[:, 0]], keyframe.points[matches[:, 1]], cam, opts
    )
    if res is None:
        return None, 0, "PnP found no pose"
    inliers = int(res["num_inliers"])
    if inliers < params.min_inliers or inliers < params.min_inlier_ratio * len(matches):
        return None, inliers, f"PnP: {inliers} inliers of {len(matches)} matches"
    T = np.eye(4)
    T[:3, :] = res["cam_from_world"].matrix()
    return T, inliers, ""
