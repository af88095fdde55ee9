"""3RScan (v2): Tango RGB-D sequences with annotated meshes.

Layout (``root`` = the 3RScan data folder, ``scene`` = a scan id; or ``root`` = the scan folder):

* ``<scan>/sequence/`` (or the released ``sequence.zip``, read without unpacking):
  ``frame-NNNNNN.color.jpg`` (960x540), ``frame-NNNNNN.depth.pgm`` (16-bit PGM, millimetres,
  ``m_depthShift`` = 1000), ``frame-NNNNNN.pose.txt`` (4x4 camera-to-world of the RGB camera, metres)
  and ``_info.txt`` (``key = value``: ``m_colorWidth``, ``m_colorHeight``, ``m_depthWidth``,
  ``m_depthHeight``, ``m_depthShift``, ``m_calibrationColorIntrinsic`` /
  ``m_calibrationDepthIntrinsic`` as 16 numbers of a row-major 4x4, fx=[0] cx=[2] fy=[5] cy=[6],
  as 3RScan's ``rio_lib`` reads them, ``m_frames.size``). Colour and depth are registered and
  differ only in size (3RScan FAQ), so ``depth_to_color`` is None. No timestamps: frame N / 30 s.
* Orientation: the frames are stored as the tablet recorded them, i.e. turned by 90 degrees
  (tools that show them upright rotate 90 degrees clockwise, e.g. ``3rscan2bag``). The
  ``_info.txt`` intrinsics and the poses refer to the images *as stored* (3RScan's own
  ``Backproject`` uses them unrotated and the points land on the mesh), so by default frames are
  returned as stored. ``rotate_upright=True`` rotates every image 90 degrees clockwise and
  converts the cameras (w' = h, fx' = fy, cx' = h - 1 - cy, cy' = cx) and poses
  (``T @ R_UPRIGHT``: upright camera axes x' = -y, y' = x of the stored ones) so the geometry is unchanged.
* ``<scan>/labels.instances.annotated.v2.ply`` (ascii in v2; vertex ``objectId`` = instance id,
  ``globalId``, ``NYU40``, ``Eigen13``, ``RIO27``), ``mesh.refined.v2.obj`` (same vertices),
  ``semseg.v2.json`` (segGroups ``objectId`` -> raw ``label``). Vertex labels are the ``NYU40``
  property; without it, ``globalId`` or the semseg label is mapped to NYU40 through
  ``3RScan.v2 Semantic Classes - Mapping.csv`` (comma-separated, header row, then per class:
  global id, label, NYU40 id, NYU40 name, Eigen13 id, name, RIO27 id, name, RIO7 id, name; read
  by position as 3DSSG's ``util_label.py`` does).
* splits: ``train.txt`` / ``val.txt`` / ``test.txt`` (references) or ``train_scans.txt`` /
  ``validation_scans.txt`` / ``test_scans.txt`` (with rescans).
"""

from __future__ import annotations

import csv
import io
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from tasks.geometry.camera import PinholeCamera, check_pose
from tasks.io import _common as C
from tasks.io.images import decode_color, decode_depth
from tasks.io.meshfiles import read_obj, read_ply_mesh
from tasks.geometry.sequence import Frame, RGBDSequence, SceneGroundTruth

MAPPING_NAME = "3RScan.v2 Semantic Classes - Mapping.csv"
# Camera rotation of rotate_upright: p_stored = R_UPRIGHT @ p_upright.
R_UPRIGHT = np.array([[0, 1, 0, 0], [-1, 0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=np.float64)


@dataclass(frozen=True)
class RScanLabelMap:
    """NYU40 ids of 3RScan's global class ids and raw label names (0 where the CSV has none)."""

    by_global_id: dict
    by_name: dict
    source: str = ""


def read_rscan_label_map(path: str | Path) -> RScanLabelMap:
    """The 3RScan class -> NYU40 map of ``3RScan.v2 Semantic Classes - Mapping.csv``."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: 3RScan label mapping not found")
    by_id, by_name = {}, {}
    for row in csv.reader(io.StringIO(path.read_text(encoding="utf-8", errors="replace"))):
        if len(row) < 3 or not row[0].strip().isdigit():
            continue  # header and blank rows
        try:
            nyu = int(row[2])
        except ValueError:
            nyu = 0  # '-' = no NYU40 class
        nyu = nyu if 0 <= nyu <= 40 else 0
        by_id[int(row[0])] = nyu
        by_name[row[1].strip()] = nyu
    if not by_id:
        raise ValueError(f"{path}: no class rows (expected 'global id, label, NYU40 id, ...')")
    return RScanLabelMap(by_id, by_name, str(path))


def read_rscan_info(text: str, where: str = "_info.txt") -> dict:
    """Sizes, intrinsics (3x3) and depth shift of a 3RScan ``_info.txt``."""
    kv = {k.strip(): v.strip() for k, sep, v in (ln.partition("=") for ln in text.splitlines()) if sep}
    try:
        info = {k: int(kv[k]) for k in ("m_colorWidth", "m_colorHeight", "m_depthWidth", "m_depthHeight")}
        info["m_depthShift"] = float(kv.get("m_depthShift", 1000.0))
        for key in ("m_calibrationColorIntrinsic", "m_calibrationDepthIntrinsic"):
            info[key] = np.array([float(x) for x in kv[key].split()], dtype=np.float64).reshape(4, 4)
        for key in ("m_calibrationColorExtrinsic", "m_calibrationDepthExtrinsic"):
            info[key] = np.array([float(x) for x in kv[key].split()]).reshape(4, 4) if key in kv else np.eye(4)
    except KeyError as e:
        raise ValueError(f"{where}: missing {e.args[0]}") from None
    except ValueError as e:
        raise ValueError(f"{where}: malformed value ({e})") from None
    info["m_frames.size"] = int(kv["m_frames.size"]) if "m_frames.size" in kv else None
    return info


def _parse_pose(data: bytes, where: str) -> np.ndarray:
    """A 4x4 camera-to-world of a ``.pose.txt`` (NaN when the file holds non-finite values)."""
    try:
        T = np.loadtxt(io.StringIO(data.decode("ascii", errors="replace")), dtype=np.float64)
    except ValueError as e:
        raise ValueError(f"{where}: cannot parse pose ({e})") from None
    if T.shape != (4, 4):
        raise ValueError(f"{where}: pose has shape {T.shape}, expected 4x4")
    return check_pose(T, where) if np.all(np.isfinite(T)) else C.nan_pose()


def _upright_camera(cam: PinholeCamera) -> PinholeCamera:
    return PinholeCamera(cam.height, cam.width, cam.fy, cam.fx, cam.height - 1 - cam.cy, cam.cx)


def _find_mapping(root: Path, scan_dir: Path) -> Optional[Path]:
    for d in (root, root / "files", root.parent, root.parent / "files", scan_dir.parent):
        if (d / MAPPING_NAME).is_file():
            return d / MAPPING_NAME
    return None


def read_rscan_ground_truth(scan_dir: str | Path, label_map: Optional[RScanLabelMap] = None) -> Optional[SceneGroundTruth]:
    """The annotated mesh of a scan (see module docstring), or None without mesh files."""
    scan_dir = Path(scan_dir)
    ply_p, obj_p = scan_dir / "labels.instances.annotated.v2.ply", scan_dir / "mesh.refined.v2.obj"
    if not ply_p.is_file():
        if not obj_p.is_file():
            return None
        verts, faces = read_obj(obj_p)
        return SceneGroundTruth(verts, faces, source=str(obj_p))
    verts, faces, colors, v = read_ply_mesh(ply_p)
    instances = np.asarray(v["objectId"], dtype=np.int32) if "objectId" in v else None
    labels = None
    if "NYU40" in v:
        labels = np.asarray(v["NYU40"], dtype=np.int64)
    elif label_map is not None and "globalId" in v:
        labels = np.array([label_map.by_global_id.get(int(g), 0) for g in range(int(np.max(v["globalId"], initial=0)) + 1)])[
            np.asarray(v["globalId"], dtype=np.int64)
        ]
    elif label_map is not None and instances is not None and (scan_dir / "semseg.v2.json").is_file():
        groups = json.loads((scan_dir / "semseg.v2.json").read_text())["segGroups"]
        by_obj = {int(g["objectId"]): label_map.by_name.get(g.get("label", ""), 0) for g in groups}
        lut = np.array([by_obj.get(i, 0) for i in range(int(instances.max(initial=0)) + 1)], dtype=np.int64)
        labels = lut[np.clip(instances, 0, None)]
    if labels is not None:
        labels = np.where((labels >= 0) & (labels <= 40), labels, 0).astype(np.uint16)
    return SceneGroundTruth(verts, faces, labels, instances, colors, source=str(ply_p))


def _scan_dir(root: Path, scene: Optional[str]) -> tuple[Path, str]:
    is_scan = lambda d: (d / "sequence").is_dir() or (d / "sequence.zip").is_file()  # noqa: E731
    if scene is None:
        if is_scan(root):
            return root, root.name
        raise ValueError(f"rscan: {root} is not a scan folder (no sequence/ or sequence.zip); pass scene=")
    C.scene_path("rscan", root, scene)  # refuses '..' and absolute scenes
    for d in (root / scene, root / "scans" / scene, root):
        if is_scan(d) and (d is not root or root.name == scene):
            return d, scene
    raise FileNotFoundError(f"rscan: scan {scene!r} not found under {root} (no {scene}/sequence/ or sequence.zip)")


def list_rscan_scenes(root: str | Path, split: Optional[str] = None) -> list[str]:
    """Scan ids of a split file (``train``/``val``/``test``; references, or with rescans when only
    ``*_scans.txt`` exist), or every scan folder under ``root`` when ``split`` is None."""
    root = Path(root)
    if split is None:
        return sorted(d.name for d in root.iterdir() if (d / "sequence").is_dir() or (d / "sequence.zip").is_file())
    names = {"train": ("train.txt", "train_scans.txt"), "val": ("val.txt", "validation_scans.txt"),
             "test": ("test.txt", "test_scans.txt")}.get(split, (f"{split}.txt",))  # fmt: skip
    for d in (root, root / "splits", root / "files", root.parent / "splits"):
        for n in names:
            if (d / n).is_file():
                return [ln.strip() for ln in (d / n).read_text().splitlines() if ln.strip()]
    raise FileNotFoundError(f"rscan: split file {' or '.join(names)} not found under {root}")


def open_rscan(
    root: str | Path,
    scene: Optional[str] = None,
    *,
    rotate_upright: bool = False,
    label_map: Optional[str | Path] = None,
    depth_scale: Optional[float] = None,
    intrinsics: Optional[dict] = None,
    max_depth: Optional[float] = None,
    stride: int = 1,
    max_frames: Optional[int] = None,
) -> RGBDSequence:
    """A 3RScan scan as an ``RGBDSequence`` (see module docstring for orientation and labels)."""
    C.check_common_options("rscan", depth_scale, intrinsics, max_depth, stride, max_frames)
    root = Path(root)
    scan_dir, name = _scan_dir(root, scene)
    store = C.FileStore(scan_dir / "sequence", scan_dir / "sequence.zip")
    info = read_rscan_info(store.read("_info.txt", "camera info").decode("utf-8", errors="replace"), store.where("_info.txt"))
    color_cam = PinholeCamera.from_K(info["m_calibrationColorIntrinsic"], info["m_colorWidth"], info["m_colorHeight"])
    depth_cam = PinholeCamera.from_K(info["m_calibrationDepthIntrinsic"], info["m_depthWidth"], info["m_depthHeight"])
    color_cam, depth_cam = C.override_cameras(color_cam, depth_cam, intrinsics)
    E_c, E_d = info["m_calibrationColorExtrinsic"], info["m_calibrationDepthExtrinsic"]
    depth_to_color = C.registered_or_none(np.linalg.inv(E_c) @ E_d)
    depth_pose = C.registered_or_none(E_d)
    scale = depth_scale or info["m_depthShift"]
    numbers = sorted({n for f in store.names() if f.endswith(".color.jpg") and (n := C.numeric_stem(f)) is not None})
    if rotate_upright:
        color_cam, depth_cam = _upright_camera(color_cam), _upright_camera(depth_cam)
    map_path = Path(label_map) if label_map is not None else _find_mapping(root, scan_dir)
    if label_map is not None and not map_path.is_file():
        raise FileNotFoundError(f"{label_map}: 3RScan label mapping not found")
    lmap = read_rscan_label_map(map_path) if map_path is not None else None

    def load_raw(k: int) -> Frame:
        stem = f"frame-{numbers[k]:06d}"
        color = decode_color(store.read(f"{stem}.color.jpg", "colour image"), store.where(f"{stem}.color.jpg"))
        depth = decode_depth(store.read(f"{stem}.depth.pgm", "depth image"), scale, (), store.where(f"{stem}.depth.pgm"))
        pose = _parse_pose(store.read(f"{stem}.pose.txt", "pose file"), store.where(f"{stem}.pose.txt"))
        if depth_pose is not None:  # the pose is of the RGB camera's rig frame
            pose = pose @ depth_pose
        if rotate_upright:
            color, depth = np.ascontiguousarray(np.rot90(color, -1)), np.ascontiguousarray(np.rot90(depth, -1))
            pose = pose @ R_UPRIGHT
        return Frame(k, 0.0, color, depth, pose, None, None, store.where(stem))

    has_mesh = (scan_dir / "labels.instances.annotated.v2.ply").is_file() or (scan_dir / "mesh.refined.v2.obj").is_file()
    return C.make_sequence(
        dataset="rscan", name=name, source=str(scan_dir), color_camera=color_cam, depth_camera=depth_cam,
        timestamps=np.asarray(numbers, dtype=np.float64) / C.DEFAULT_FPS, load_raw=load_raw, stride=stride,
        max_frames=max_frames, max_depth=max_depth, depth_to_color=depth_to_color, has_poses=True,
        load_ground_truth=(lambda: read_rscan_ground_truth(scan_dir, lmap)) if has_mesh else None,
    )  # fmt: skip
