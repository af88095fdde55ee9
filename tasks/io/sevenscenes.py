"""Microsoft 7-Scenes: ``<root>/<scene>/seq-NN/frame-NNNNNN.{color.png,depth.png,pose.txt}``.

* colour ``frame-N.color.png`` (or ``.jpg``), 640x480 8-bit; depth ``frame-N.depth.png``, 640x480
  uint16 millimetres, 65535 = invalid (as 0); ``frame-N.pose.txt`` 4x4 camera-to-world, metres.
* The official pose files' rotations are orthonormal only to 1e-4..4e-4 (det 0.9995-0.9999): each
  is replaced by the nearest rotation (``tasks.geometry.camera.nearest_rigid``, up to 1e-2 off) and the
  largest change to a rotation entry over the selected frames is ``seq.attrs["pose_correction_max"]``.
  The poses are read when the sequence is opened; a missing or broken pose file fails its own
  frame when loaded (so ``dataset.on_bad_frame=skip`` can skip it), frame 0 included.
* Default intrinsics fx = fy = 585, cx = 320, cy = 240, the values the dataset publishes (for the
  depth camera); overridable with ``intrinsics``. **Colour and depth are not registered**: the
  Kinect's colour camera sits a few centimetres from its depth camera and 7-Scenes gives no
  calibration between them, so ``depth_to_color`` is None only for want of a known extrinsic, and
  the same intrinsics serve both cameras. Treat colour-to-depth pixel correspondence as
  approximate (a few pixels), or supply ``intrinsics={"color": ..., "depth": ...}``.
* No timestamps: frame N gets N / 30 s.
* splits: ``<scene>/TrainSplit.txt`` / ``TestSplit.txt`` list ``sequence1`` ... = ``seq-01``.

``scene`` names a sequence as ``"<scene>/seq-NN"`` (e.g. ``"chess/seq-01"``); ``root`` may also be
the scene folder (then ``scene="seq-01"``) or the sequence folder itself (``scene=None``).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Optional

import numpy as np

from tasks.geometry.camera import PinholeCamera
from tasks.io import _common as C
from tasks.io.images import read_color, read_depth
from tasks.io.trajectory import read_matrix_pose
from tasks.geometry.sequence import Frame, RGBDSequence

SEVENSCENES_INTRINSICS = (585.0, 585.0, 320.0, 240.0)
SEVENSCENES_SIZE = (640, 480)
INVALID_DEPTH = 65535


def _frame_numbers(seq_dir: Path) -> list[int]:
    nums = {C.numeric_stem(p.name) for p in seq_dir.glob("frame-*.depth.png")}
    nums |= {C.numeric_stem(p.name) for p in seq_dir.glob("frame-*.color.*")}
    return sorted(n for n in nums if n is not None)


def open_sevenscenes(
    root: str | Path,
    scene: Optional[str] = None,
    *,
    depth_scale: Optional[float] = None,
    intrinsics: Optional[dict] = None,
    max_depth: Optional[float] = None,
    stride: int = 1,
    max_frames: Optional[int] = None,
) -> RGBDSequence:
    """A 7-Scenes sequence as an ``RGBDSequence`` (see module docstring)."""
    C.check_common_options("sevenscenes", depth_scale, intrinsics, max_depth, stride, max_frames)
    root = Path(root)
    seq_dir = C.scene_path("sevenscenes", root, scene)
    if not seq_dir.is_dir():
        raise FileNotFoundError(f"sevenscenes: sequence folder {seq_dir} not found")
    subs = sorted(d.name for d in seq_dir.glob("seq-*") if d.is_dir())
    if subs and not any(seq_dir.glob("frame-*")):
        raise ValueError(f"sevenscenes: {seq_dir} is a scene with sequences {subs}; name one, e.g. scene='{seq_dir.name}/{subs[0]}'")
    name = scene or f"{seq_dir.parent.name}/{seq_dir.name}"
    numbers = _frame_numbers(seq_dir)
    scale = depth_scale or 1000.0
    poses, pose_errors, correction = _read_poses(seq_dir, numbers, C.selected_indices(len(numbers), stride, max_frames))

    def images(k: int) -> tuple[Path, np.ndarray, np.ndarray]:
        stem = seq_dir / f"frame-{numbers[k]:06d}"
        color_p = next((p for p in (Path(f"{stem}.color.png"), Path(f"{stem}.color.jpg")) if p.is_file()), Path(f"{stem}.color.png"))
        return stem, read_color(color_p), read_depth(f"{stem}.depth.png", scale, invalid_values=(INVALID_DEPTH,))

    def load_raw(k: int) -> Frame:
        stem, color, depth = images(k)
        if k in pose_errors:
            e = pose_errors[k]
            raise type(e)(str(e))
        return Frame(k, 0.0, color, depth, poses[k], source=str(stem))

    fx, fy, cx, cy = SEVENSCENES_INTRINSICS
    sizes = [SEVENSCENES_SIZE, SEVENSCENES_SIZE]
    if numbers:  # the image sizes are read from the first frame (640x480 in the release)
        try:
            _, color0, depth0 = images(0)  # not its pose: a bad pose file fails only its frame
        except (FileNotFoundError, ValueError) as e:
            raise type(e)(f"sevenscenes/{name} frame {numbers[0]}: {e}") from e
        sizes = [(a.shape[1], a.shape[0]) for a in (color0, depth0)]
    color_cam, depth_cam = C.override_cameras(
        PinholeCamera(*sizes[0], fx, fy, cx, cy), PinholeCamera(*sizes[1], fx, fy, cx, cy), intrinsics
    )
    return C.make_sequence(
        dataset="sevenscenes", name=name, source=str(seq_dir), color_camera=color_cam, depth_camera=depth_cam,
        timestamps=np.asarray(numbers, np.float64) / C.DEFAULT_FPS, load_raw=load_raw, stride=stride,
        max_frames=max_frames, max_depth=max_depth, has_poses=True, check_first=False,  # sizes from frame 0
        attrs={"pose_correction_max": correction},
    )  # fmt: skip


def _read_poses(seq_dir: Path, numbers: list[int], selected) -> tuple[dict, dict, float]:
    """``(poses, errors, largest correction)`` of the selected frames' pose files, by frame index."""
    poses, errors, largest = {}, {}, 0.0
    for k in map(int, selected):
        path = seq_dir / f"frame-{numbers[k]:06d}.pose.txt"
        try:
            if not path.is_file():
                raise FileNotFoundError(f"{path}: pose file not found")
            poses[k], corr = read_matrix_pose(path)
            largest = max(largest, corr)
        except (FileNotFoundError, ValueError) as e:
            errors[k] = e
    return poses, errors, largest


def list_sevenscenes_scenes(root: str | Path, split: Optional[str] = None) -> list[str]:
    """``"<scene>/seq-NN"`` of every sequence under ``root``, or of a split (``train`` / ``test``,
    from each scene's ``TrainSplit.txt`` / ``TestSplit.txt``)."""
    root = Path(root)
    scenes = sorted(d for d in root.iterdir() if d.is_dir() and any(d.glob("seq-*")))
    if split is None:
        return [f"{s.name}/{q.name}" for s in scenes for q in sorted(s.glob("seq-*")) if q.is_dir()]
    fname = {"train": "TrainSplit.txt", "test": "TestSplit.txt"}.get(split)
    if fname is None:
        raise ValueError(f"sevenscenes: split must be 'train' or 'test', got {split!r}")
    out = []
    for s in scenes:
        if not (s / fname).is_file():
            raise FileNotFoundError(f"sevenscenes: {s / fname} not found")
        for line in (s / fname).read_text().splitlines():
            m = re.search(r"(\d+)", line)
            if m:
                out.append(f"{s.name}/seq-{int(m.group(1)):02d}")
    return out
