"""TUM RGB-D and ICL-NUIM (its TUM-compatible release).

TUM RGB-D (``rgbd_dataset_freiburgN_<name>/``): ``rgb.txt`` and ``depth.txt`` (``timestamp file``
per line, ``#`` comments), ``rgb/*.png`` (640x480 8-bit), ``depth/*.png`` (16-bit, 5000 units per
metre, 0 = invalid; 65535 is invalid too: it would read as 13.1 m, beyond any Kinect's range;
registered to the colour camera by the driver, so one camera serves both), ``groundtruth.txt``
(``timestamp tx ty tz qx qy qz qw``, camera-to-world). Colour and depth are paired as TUM's
``associate.py`` does: candidate pairs with ``|t_rgb - t_depth| < max_difference`` (0.02 s), taken
greedily by increasing difference (ties by stamp), each stamp used once, then sorted by colour
stamp. Frames are paired to ground-truth poses the same way; a frame with no pose within
``max_difference`` gets a NaN pose. Timestamps are the colour stamps. A folder with an
``associations.txt`` (``t file t file``, either order) instead of rgb.txt / depth.txt is read as it
pairs them.

Default intrinsics come from the folder name (TUM's published calibrated colour camera, 640x480;
distortion is not modelled): freiburg1 517.3 516.5 318.6 255.3, freiburg2 520.9 521.0 325.1
249.7, freiburg3 535.4 539.2 320.1 247.6; any other name gets the ROS default 525 525 319.5
239.5. The image size is read from the first frame.

ICL-NUIM (``living_room_traj0_frei_png/`` etc.): ``associations.txt`` with lines
``0 depth/0.png 0 rgb/0.png`` (the frame number as timestamp), ``rgb/``, ``depth/`` (16-bit,
5000 per metre), ground truth ``livingRoom0.gt.freiburg`` (TUM format, frame numbers 1..N as
stamps, so frame 0 has no pose: NaN). Intrinsics fx=481.20, fy=480.0, cx=319.5, cy=239.5. ICL's
published K has fy = -480: its renderer's camera has y up, and the ``.gt.freiburg`` poses are for
that camera (used with fy = +480 their y comes out mirrored: InfiniTAM issue #65, ElasticFusion's
``-icl`` flag). With ``flip_y`` (default) each pose becomes ``S @ T @ S``, S = diag(1, -1, 1, 1):
the y-down camera of semrecon in the y-mirrored ICL world, a rigid right-handed pose that
projects with fy = +480. (Mirror an ICL model's y to compare with it.)
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Optional

import numpy as np

from tasks.metrics import trajectory as trajectory_metrics
from tasks.geometry.camera import PinholeCamera
from tasks.io import _common as C
from tasks.io.images import read_color, read_depth
from tasks.io.trajectory import read_tum_trajectory
from tasks.geometry.sequence import Frame, RGBDSequence

TUM_INTRINSICS = {
    "freiburg1": (517.3, 516.5, 318.6, 255.3),
    "freiburg2": (520.9, 521.0, 325.1, 249.7),
    "freiburg3": (535.4, 539.2, 320.1, 247.6),
}
ROS_DEFAULT_INTRINSICS = (525.0, 525.0, 319.5, 239.5)
ICL_INTRINSICS = (481.20, 480.0, 319.5, 239.5)
TUM_DEPTH_SCALE = 5000.0
INVALID_DEPTH = 65535
ASSOCIATION_NAMES = ("associations.txt", "association.txt", "associate.txt", "assoc.txt")
_FLIP_Y = np.diag([1.0, -1.0, 1.0, 1.0])


def read_file_list(path: str | Path) -> list[tuple[float, list[str]]]:
    """``(timestamp, fields)`` rows of a TUM list file, as ``associate.read_file_list`` parses it."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: file not found")
    rows = []
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        parts = [p for p in line.replace(",", " ").replace("\t", " ").split(" ") if p.strip()]
        if not parts or parts[0].startswith("#") or len(parts) < 2:
            continue
        try:
            rows.append((float(parts[0]), parts[1:]))
        except ValueError:
            raise ValueError(f"{path}:{lineno}: timestamp {parts[0]!r} is not a number") from None
    return rows


def associate(first, second, max_difference: float = 0.02, offset: float = 0.0) -> list[tuple[int, int]]:
    """Index pairs ``(i, j)`` of stamps ``first[i]`` and ``second[j] + offset`` paired as TUM's
    ``associate.py`` does (see ``tasks.metrics.trajectory.associate``), sorted by ``first``."""
    ia, ib = trajectory_metrics.associate(np.asarray(first, np.float64), np.asarray(second, np.float64), max_difference, offset)
    return [(int(i), int(j)) for i, j in zip(ia, ib)]


def tum_intrinsics_for(name: str) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) of a TUM sequence by its folder name (freiburg1/2/3, fr1/2/3)."""
    m = re.search(r"(?:freiburg|fr)([123])(?!\d)", name.lower())
    return TUM_INTRINSICS[f"freiburg{m.group(1)}"] if m else ROS_DEFAULT_INTRINSICS


def _pairs(seq_dir: Path, association: Optional[Path], max_difference: float):
    """[(rgb stamp, rgb file, depth file)] of a TUM-layout folder."""
    if association is None and (seq_dir / "rgb.txt").is_file() and (seq_dir / "depth.txt").is_file():
        rgb, dep = read_file_list(seq_dir / "rgb.txt"), read_file_list(seq_dir / "depth.txt")
        ij = associate([r[0] for r in rgb], [d[0] for d in dep], max_difference)
        return [(rgb[i][0], rgb[i][1][0], dep[j][1][0]) for i, j in ij]
    if association is None:
        found = [seq_dir / n for n in ASSOCIATION_NAMES if (seq_dir / n).is_file()]
        if not found:
            raise FileNotFoundError(f"{seq_dir}: no rgb.txt + depth.txt and no {' / '.join(ASSOCIATION_NAMES)}")
        association = found[0]
    out = []
    for t, fields in read_file_list(association):
        if len(fields) < 3:
            raise ValueError(f"{association}: expected 't file t file' rows, got {[t] + fields}")
        f1, t2, f2 = fields[0], float(fields[1]), fields[2]
        depth_first = "depth" in f1.lower() and "depth" not in f2.lower()  # ICL writes depth first
        out.append((t2, f2, f1) if depth_first else (t, f1, f2))
    return out


def _open(dataset, root, scene, *, default_K, flip_y, association, groundtruth, max_difference,
          depth_scale, intrinsics, max_depth, stride, max_frames) -> RGBDSequence:  # fmt: skip
    C.check_common_options(dataset, depth_scale, intrinsics, max_depth, stride, max_frames)
    root = Path(root)
    seq_dir = C.scene_path(dataset, root, scene)
    if not seq_dir.is_dir():
        raise FileNotFoundError(f"{dataset}: sequence folder {seq_dir} not found")
    name = scene or seq_dir.name
    pairs = _pairs(seq_dir, Path(association) if association else None, max_difference)
    if not pairs:
        raise C.empty_sequence_error(dataset, str(seq_dir))
    stamps = np.array([p[0] for p in pairs])
    scale = depth_scale or TUM_DEPTH_SCALE
    gt_path = Path(groundtruth) if groundtruth else next(
        (p for p in [seq_dir / "groundtruth.txt", *sorted(seq_dir.glob("*.gt.freiburg"))] if p.is_file()), None
    )  # fmt: skip
    poses = None
    if gt_path is not None:
        gt_t, gt_T = read_tum_trajectory(gt_path)
        if flip_y:
            gt_T = _FLIP_Y @ gt_T @ _FLIP_Y
        poses = np.full((len(pairs), 4, 4), np.nan)
        for i, j in associate(stamps, gt_t, max_difference):
            poses[i] = gt_T[j]
    try:
        h, w = read_color(seq_dir / pairs[0][1]).shape[:2]
        dh, dw = read_depth(seq_dir / pairs[0][2], scale, invalid_values=(INVALID_DEPTH,)).shape
    except (FileNotFoundError, ValueError) as e:
        raise type(e)(f"{dataset}/{name} frame 0: {e}") from e
    fx, fy, cx, cy = default_K(name)
    color_cam, depth_cam = C.override_cameras(PinholeCamera(w, h, fx, fy, cx, cy), PinholeCamera(dw, dh, fx, fy, cx, cy), intrinsics)

    def load_raw(k: int) -> Frame:
        _, rgb_file, depth_file = pairs[k]
        color, depth = read_color(seq_dir / rgb_file), read_depth(seq_dir / depth_file, scale, invalid_values=(INVALID_DEPTH,))
        pose = poses[k] if poses is not None else None
        return Frame(k, 0.0, color, depth, pose, source=f"{seq_dir / rgb_file} + {depth_file}")

    return C.make_sequence(
        dataset=dataset, name=name, source=str(seq_dir), color_camera=color_cam, depth_camera=depth_cam,
        timestamps=stamps, load_raw=load_raw, stride=stride, max_frames=max_frames, max_depth=max_depth,
        has_poses=poses is not None, check_first=False,  # the sizes came from frame 0
    )  # fmt: skip


def open_tum(
    root: str | Path,
    scene: Optional[str] = None,
    *,
    association: Optional[str | Path] = None,
    groundtruth: Optional[str | Path] = None,
    max_difference: float = 0.02,
    depth_scale: Optional[float] = None,
    intrinsics: Optional[dict] = None,
    max_depth: Optional[float] = None,
    stride: int = 1,
    max_frames: Optional[int] = None,
) -> RGBDSequence:
    """A TUM RGB-D sequence (``root/scene`` or ``root``) as an ``RGBDSequence``; see module docstring."""
    return _open("tum", root, scene, default_K=tum_intrinsics_for, flip_y=False, association=association,
                 groundtruth=groundtruth, max_difference=max_difference, depth_scale=depth_scale,
                 intrinsics=intrinsics, max_depth=max_depth, stride=stride, max_frames=max_frames)  # fmt: skip


def open_icl_nuim(
    root: str | Path,
    scene: Optional[str] = None,
    *,
    flip_y: bool = True,
    association: Optional[str | Path] = None,
    groundtruth: Optional[str | Path] = None,
    max_difference: float = 0.02,
    depth_scale: Optional[float] = None,
    intrinsics: Optional[dict] = None,
    max_depth: Optional[float] = None,
    stride: int = 1,
    max_frames: Optional[int] = None,
) -> RGBDSequence:
    """An ICL-NUIM sequence in its TUM-compatible release; see module docstring for ``flip_y``."""
    return _open("icl_nuim", root, scene, default_K=lambda _: ICL_INTRINSICS, flip_y=flip_y,
                 association=association, groundtruth=groundtruth, max_difference=max_difference,
                 depth_scale=depth_scale, intrinsics=intrinsics, max_depth=max_depth, stride=stride,
                 max_frames=max_frames)  # fmt: skip


def list_tum_scenes(root: str | Path, split: Optional[str] = None) -> list[str]:
    """Sequence folders under ``root`` (with rgb.txt or an associations file). No splits."""
    if split is not None:
        raise ValueError(f"TUM RGB-D / ICL-NUIM have no splits (got split={split!r})")
    root = Path(root)
    names = ("rgb.txt",) + ASSOCIATION_NAMES
    return sorted(d.name for d in root.iterdir() if d.is_dir() and any((d / n).is_file() for n in names))
