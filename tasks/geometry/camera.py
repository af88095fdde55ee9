"""The one camera model and the one pose convention of semrecon.

Conventions, used everywhere (readers convert to them):

* Poses are camera-to-world 4x4 matrices in metres (``T_wc``); the camera looks along +z, x right,
  y down (OpenCV / ScanNet / Open3D).
* Pixel centres lie at integer coordinates: pixel ``(u, v)`` covers ``[u - 0.5, u + 0.5]`` and a
  camera point projects to ``u = fx * x / z + cx``. This is the OpenCV, ScanNet, ICL-NUIM and
  Open3D-integration convention (cx = 319.5 for a centred 640-wide image). Sources that put pixel
  centres at ``u + 0.5`` (Open3D's ``create_rays_pinhole``, the NICE-SLAM Replica renders) are
  converted at the reader by subtracting 0.5 from cx, cy: half a pixel there moved the mean
  surface error on Replica from 0.6 mm to 1.7 mm (see DESIGN.md).
* Depth is z-depth in metres, float32, 0 = invalid.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PinholeCamera:
    """A pinhole camera of ``width`` x ``height`` pixels (no distortion)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"camera size must be positive, got {self.width}x{self.height}")
        if not (self.fx > 0 and self.fy > 0):
            raise ValueError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")

    @property
    def K(self) -> np.ndarray:
        """The 3x3 intrinsic matrix (float64)."""
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], dtype=np.float64)

    @classmethod
    def from_K(cls, K: np.ndarray, width: int, height: int) -> "PinholeCamera":
        K = np.asarray(K, dtype=np.float64)
        return cls(int(width), int(height), float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))

    def scaled(self, width: int, height: int) -> "PinholeCamera":
        """The same camera resampled to ``width`` x ``height`` (pixel-centre convention kept)."""
        sx, sy = width / self.width, height / self.height
        # With centres at integer u, the image edge is at -0.5: scale about it.
        return PinholeCamera(
            width, height, self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5
        )

    def check_image(self, image: np.ndarray, what: str) -> None:
        """Raise ``ValueError`` naming ``what`` when ``image`` does not match the camera size."""
        if image.shape[0] != self.height or image.shape[1] != self.width:
            raise ValueError(
                f"{what}: image is {image.shape[1]}x{image.shape[0]} but the camera is "
                f"{self.width}x{self.height}"
            )

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in ("width", "height", "fx", "fy", "cx", "cy")}

    @classmethod
    def from_dict(cls, d: dict) -> "PinholeCamera":
        return cls(int(d["width"]), int(d["height"]), float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"]))


def backproject(depth: np.ndarray, camera: PinholeCamera) -> np.ndarray:
    """Camera-frame points (H, W, 3) of a depth image in metres; invalid pixels give z = 0."""
    v, u = np.mgrid[0 : depth.shape[0], 0 : depth.shape[1]]
    z = depth.astype(np.float64)
    x = (u - camera.cx) / camera.fx * z
    y = (v - camera.cy) / camera.fy * z
    return np.stack([x, y, z], axis=-1)


def project(points_cam: np.ndarray, camera: PinholeCamera) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (N, 2) and z-depths (N,) of camera-frame points (N, 3)."""
    z = points_cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = camera.fx * points_cam[:, 0] / z + camera.cx
        v = camera.fy * points_cam[:, 1] / z + camera.cy
    return np.stack([u, v], axis=-1), z


def transform(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 rigid transform to (N, 3) points."""
    return points @ T[:3, :3].T + T[:3, 3]


def is_rigid(T: np.ndarray, tol: float = 1e-4) -> bool:
    """True when ``T`` is a finite 4x4 rigid transform (orthonormal rotation, det +1)."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return False
    R = T[:3, :3]
    return (
        np.allclose(R @ R.T, np.eye(3), atol=tol)
        and abs(np.linalg.det(R) - 1.0) < tol
        and np.allclose(T[3], [0, 0, 0, 1], atol=tol)
    )


# Pose files of real datasets store rotations to a few digits: the official 7-Scenes files are
# orthonormal only to 1e-4..4e-4 (det 0.9995-0.9999). A rotation off by up to this much is read as
# the nearest rotation (SVD); one farther off is not a rotation that lost digits but a wrong file.
POSE_ORTHONORMAL_TOL = 1e-2


def nearest_rigid(T: np.ndarray, where: str, tol: float = POSE_ORTHONORMAL_TOL) -> tuple[np.ndarray, float]:
    """``(T', correction)``: ``T`` with its rotation replaced by the nearest rotation (SVD
    projection) and its last row set to 0 0 0 1, and the largest absolute change of any rotation
    entry. ``ValueError`` naming ``where`` when ``T`` is not 4x4, not finite, or farther than
    ``tol`` from rigid (``R R^T - I``, ``det R - 1`` or the last row)."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"{where}: pose has shape {T.shape}, expected 4x4")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{where}: pose contains NaN or inf (ScanNet marks invalid poses with -inf)")
    R = T[:3, :3]
    off = max(float(np.abs(R @ R.T - np.eye(3)).max()), abs(float(np.linalg.det(R)) - 1.0),
              float(np.abs(T[3] - [0, 0, 0, 1]).max()))
    if off > tol:
        raise ValueError(f"{where}: pose is not rigid (rotation not orthonormal or last row not 0 0 0 1: "
                         f"off by {off:.2g}, more than the {tol:g} that rounded files need)")
    U, _, Vt = np.linalg.svd(R)
    fixed = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    out = T.copy()
    out[:3, :3] = fixed
    out[3] = (0.0, 0.0, 0.0, 1.0)
    return out, float(np.abs(fixed - R).max())


def check_pose(T: np.ndarray, where: str) -> np.ndarray:
    """``T`` as a float64 rigid 4x4 (rounding in the file corrected, see ``nearest_rigid``), or
    ``ValueError`` saying what is wrong and ``where``."""
    return nearest_rigid(T, where)[0]


def quaternion_to_matrix(qx: float, qy: float, qz: float, qw: float) -> np.ndarray:
    """3x3 rotation of a Hamilton unit quaternion (scalar last, as TUM writes it)."""
    q = np.array([qw, qx, qy, qz], dtype=np.float64)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < 1e-8:
        raise ValueError(f"quaternion {q} has no rotation (zero or non-finite norm)")
    w, x, y, z = q / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """Hamilton unit quaternion ``(qx, qy, qz, qw)`` of a 3x3 rotation, with qw >= 0."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        w, x, y, z = 0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        w, x, y, z = (R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        w, x, y, z = (R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        w, x, y, z = (R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s
    q = np.array([x, y, z, w])
    q /= np.linalg.norm(q)
    return q if q[3] >= 0 else -q
