"""ScanNetV2: exported scene folders, raw ``.sens`` streams, 2D labels, scene ground truth, splits.

Layout (``root`` = the ScanNet root with ``scans/`` (or ``scans_test/``), or a scene folder):

* exported frames (``SensorData.py`` export): ``color/N.jpg`` (1296x968), ``depth/N.png`` (uint16,
  ``depth_shift`` units per metre, 1000), ``pose/N.txt`` (4x4 camera-to-world; ScanNet writes rows
  of ``-inf`` for frames its tracker lost: those come back as a NaN pose, ``Frame.pose`` stays
  a 4x4 so callers can count and skip them), ``intrinsic/{intrinsic,extrinsic}_{color,depth}.txt``.
  There are no timestamps: frame N gets N / 30 s.
* ``<scene>.sens``, the raw stream, read directly and lazily (``tasks.io.scannet_sens``): frame
  offsets are indexed once at open, ``seq[i]`` decodes frame i only. Timestamps are the depth
  stamps (s), or N / 30 when the file has none. A truncated file raises ``ValueError`` naming the
  file and the frame where it ends.
* 2D labels: ``label-filt/N.png`` (raw ScanNet ids, mapped to NYU40 through
  ``scannetv2-labels.combined.tsv``, columns ``id`` -> ``nyu40id``) and ``instance-filt/N.png``
  (instance ids as stored, 0 = none), from the folders or the ``<scene>_2d-*-filt.zip`` archives.
  They are returned in the colour camera; an image of another resolution with the same aspect
  ratio (a downsampled export) is resampled to it by nearest pixel centre.
* scene ground truth: ``<scene>_vh_clean_2.ply`` (mesh, colours), ``<scene>_vh_clean_2.labels.ply``
  (vertex ``label``: NYU40 ids in practice, although ScanNet's README calls them ScanNet ids:
  ScanNet issue #90; three scenes hold ids > 40 (issue #20), which become 0), instances from
  ``<scene>_vh_clean_2.0.010000.segs.json`` + ``<scene>.aggregation.json`` (segGroups ->
  ``objectId + 1``, as ScanNet's ``export_train_mesh_for_evaluation.py``).
* splits: ``scannetv2_{train,val,test}.txt`` (one scene per line).

Cameras: colour and depth have different sizes and intrinsics, both returned. The extrinsics map
each camera to the rig's base frame (identity in ScanNet, so ``depth_to_color`` is None); in
general ``depth_to_color = inv(E_color) @ E_depth`` and the depth pose is ``pose @ E_depth``.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from tasks.geometry.camera import PinholeCamera
from tasks.io import _common as C
from tasks.io.images import decode_label_image, depth_to_metres, read_color, read_depth
from tasks.io.meshfiles import read_ply, read_ply_mesh
from tasks.io.scannet_sens import SensIndex, read_sens_frame, read_sens_index  # noqa: F401 (re-exported)
from tasks.io.trajectory import read_scannet_pose
from tasks.geometry.sequence import Frame, RGBDSequence, SceneGroundTruth

LABEL_MAP_NAME = "scannetv2-labels.combined.tsv"


# ----------------------------------------------------------------------------- label mapping
@dataclass(frozen=True)
class ScanNetLabelMap:
    """``by_id[raw_id]`` = NYU40 id (0 for unknown ids); ``by_name[raw_category]`` = NYU40 id."""

    by_id: np.ndarray
    by_name: dict
    source: str = ""

    def map_ids(self, raw: np.ndarray) -> np.ndarray:
        raw = np.asarray(raw, dtype=np.int64)
        safe = np.where((raw >= 0) & (raw < len(self.by_id)), raw, 0)
        return self.by_id[safe].astype(np.uint16)


def read_scannet_label_map(path: str | Path) -> ScanNetLabelMap:
    """The ScanNet id -> NYU40 map of ``scannetv2-labels.combined.tsv`` (tab-separated, header row
    with columns ``id``, ``raw_category``, ``nyu40id``, as ScanNet's ``util.read_label_mapping``)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: ScanNet label map not found")
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f, delimiter="\t"))
    if not rows or "id" not in rows[0] or "nyu40id" not in rows[0]:
        raise ValueError(f"{path}: not a ScanNet label map (needs tab-separated columns 'id' and 'nyu40id')")
    ids, by_name = {}, {}
    for lineno, row in enumerate(rows, start=2):
        try:
            nyu = int(row["nyu40id"]) if (row["nyu40id"] or "").strip() else 0
            ids[int(row["id"])] = nyu if 0 <= nyu <= 40 else 0
        except ValueError:
            raise ValueError(f"{path}:{lineno}: 'id' / 'nyu40id' is not an integer") from None
        if row.get("raw_category"):
            by_name[row["raw_category"]] = ids[int(row["id"])]
    lut = np.zeros(max(ids) + 1, dtype=np.uint16)
    lut[list(ids)] = list(ids.values())
    return ScanNetLabelMap(lut, by_name, str(path))


def _find_label_map(root: Path, scene_dir: Path) -> Optional[Path]:
    for d in (root, root.parent, scene_dir.parent, scene_dir.parent.parent, root / "meta_data",
              root / "Tasks" / "Benchmark"):  # fmt: skip
        if (d / LABEL_MAP_NAME).is_file():
            return d / LABEL_MAP_NAME
    return None


# ----------------------------------------------------------------------------- scenes
def _is_scene_dir(d: Path) -> bool:
    return (d / "color").is_dir() or (d / "depth").is_dir() or any(d.glob("*.sens"))


def _scene_dir(root: Path, scene: Optional[str]) -> tuple[Path, str]:
    if scene is None:
        if _is_scene_dir(root):
            return root, root.name
        raise ValueError(f"scannet: {root} is not a scene folder (no color/, depth/ or .sens); pass scene=")
    C.scene_path("scannet", root, scene)  # refuses '..' and absolute scenes
    for d in (root / "scans" / scene, root / "scans_test" / scene, root / scene):
        if d.is_dir():
            return d, scene
    if root.name == scene and root.is_dir():
        return root, scene
    raise FileNotFoundError(f"scannet: scene {scene!r} not found under {root} (looked in scans/, scans_test/, ./)")


def list_scannet_scenes(root: str | Path, split: Optional[str] = None) -> list[str]:
    """Scene names of ``scannetv2_<split>.txt`` (looked up in root and its usual folders), or every
    ``scene*`` folder under ``root/scans`` (and ``scans_test``) when ``split`` is None."""
    root = Path(root)
    if split is None:
        dirs = [d for sub in ("scans", "scans_test") for d in (root / sub).glob("scene*") if d.is_dir()]
        return sorted(d.name for d in dirs)
    name = f"scannetv2_{split}.txt"
    for d in (root, root / "Tasks" / "Benchmark", root / "splits", root / "meta_data", root.parent):
        if (d / name).is_file():
            return [ln.strip() for ln in (d / name).read_text().splitlines() if ln.strip()]
    raise FileNotFoundError(f"scannet: split file {name} not found under {root}")


def _read_matrix(path: Path) -> np.ndarray:
    if not path.is_file():
        raise FileNotFoundError(f"{path}: matrix file not found")
    try:
        M = np.loadtxt(path, dtype=np.float64)
    except (ValueError, OSError) as e:
        raise ValueError(f"{path}: cannot parse matrix ({e})") from None
    if M.shape != (4, 4):
        raise ValueError(f"{path}: matrix has shape {M.shape}, expected 4x4")
    return M


def _scene_info(scene_dir: Path, name: str) -> dict:
    """``key = value`` pairs of ``<scene>.txt`` (sizes, intrinsics, axisAlignment), if present."""
    p = scene_dir / f"{name}.txt"
    if not p.is_file():
        return {}
    return {k.strip(): v.strip() for k, _, v in (ln.partition("=") for ln in p.read_text().splitlines()) if _}


def read_scannet_ground_truth(
    scene_dir: str | Path, scene: Optional[str] = None, label_map: Optional[ScanNetLabelMap] = None
) -> Optional[SceneGroundTruth]:
    """The annotated mesh of a scene (see module docstring), or None when it has no mesh files.
    Without ``_vh_clean_2.labels.ply`` the labels come from the aggregation and ``label_map``."""
    scene_dir = Path(scene_dir)
    name = scene or scene_dir.name
    mesh_p, lab_p = scene_dir / f"{name}_vh_clean_2.ply", scene_dir / f"{name}_vh_clean_2.labels.ply"
    if not mesh_p.is_file() and not lab_p.is_file():
        return None
    verts, faces, colors, v = read_ply_mesh(mesh_p if mesh_p.is_file() else lab_p)
    labels = instances = None
    if lab_p.is_file():
        lv = read_ply(lab_p).get("vertex", {}) if lab_p != mesh_p else v
        if "label" not in lv or len(lv["label"]) != len(verts):
            raise ValueError(f"{lab_p}: needs a vertex property 'label' for each of the {len(verts)} mesh vertices")
        lab = np.asarray(lv["label"], dtype=np.int64)
        labels = np.where((lab >= 0) & (lab <= 40), lab, 0).astype(np.uint16)
    seg_p, agg_p = scene_dir / f"{name}_vh_clean_2.0.010000.segs.json", scene_dir / f"{name}.aggregation.json"
    if seg_p.is_file() and agg_p.is_file():
        seg = np.asarray(json.loads(seg_p.read_text())["segIndices"], dtype=np.int64)
        if len(seg) != len(verts):
            raise ValueError(f"{seg_p}: {len(seg)} segment indices for {len(verts)} mesh vertices")
        uniq, inv = np.unique(seg, return_inverse=True)
        pos = {s: j for j, s in enumerate(uniq.tolist())}
        inst_lut, lab_lut = np.zeros(len(uniq), np.int32), np.zeros(len(uniq), np.uint16)
        for g in json.loads(agg_p.read_text())["segGroups"]:
            rows = [pos[s] for s in g["segments"] if s in pos]
            inst_lut[rows] = int(g["objectId"]) + 1  # 1-based, as ScanNet's export script
            if label_map is not None:
                lab_lut[rows] = label_map.by_name.get(g.get("label", ""), 0)
        instances = inst_lut[inv]
        if labels is None and label_map is not None:
            labels = lab_lut[inv]
    return SceneGroundTruth(verts, faces, labels, instances, colors, source=str(scene_dir))


def _label_image(store: C.FileStore, name: str, cam: PinholeCamera) -> np.ndarray:
    """A label / instance image in the colour camera. One rendered at another resolution of the
    same view (same aspect ratio) is resampled by nearest pixel centre; another aspect is an error."""
    img = decode_label_image(store.read(name, "label image"), store.where(name))
    h, w = img.shape
    if (w, h) == (cam.width, cam.height):
        return img
    if abs(w / h - cam.width / cam.height) > 0.01 * cam.width / cam.height:
        raise ValueError(f"{store.where(name)}: label image is {w}x{h}, not the colour camera's {cam.width}x{cam.height} view")
    rows = ((np.arange(cam.height) + 0.5) * h / cam.height).astype(np.int64)
    cols = ((np.arange(cam.width) + 0.5) * w / cam.width).astype(np.int64)
    return img[rows][:, cols]


# ----------------------------------------------------------------------------- open
@dataclass
class _Layout:
    """What a scene's frames are made of, read from the ``.sens`` header or the exported folders:
    colour and depth intrinsics (3x3 or 4x4), extrinsics (4x4, rig base <- camera), image sizes,
    the depth scale (raw units per metre), the frame numbers, their timestamps, where they are
    read from, and the ``.sens`` index (None for exported folders)."""

    K_c: np.ndarray
    K_d: np.ndarray
    E_c: np.ndarray
    E_d: np.ndarray
    color_size: tuple[int, int]
    depth_size: tuple[int, int]
    scale: float
    numbers: np.ndarray
    stamps: np.ndarray
    where: str
    sens: Optional[SensIndex] = None


def _sens_layout(sens_files: list[Path], scene_dir: Path, name: str, depth_scale: Optional[float]) -> _Layout:
    if not sens_files:
        raise FileNotFoundError(f"scannet/{name}: no .sens file in {scene_dir}")
    idx = read_sens_index(sens_files[0])
    numbers = np.arange(len(idx.offsets))
    stamps = idx.timestamps_depth.astype(np.float64) * 1e-6
    if len(stamps) and not np.any(stamps):
        stamps = numbers / C.DEFAULT_FPS
    return _Layout(idx.intrinsic_color, idx.intrinsic_depth, idx.extrinsic_color, idx.extrinsic_depth, idx.color_size,
                   idx.depth_size, depth_scale or idx.depth_shift, numbers, stamps, str(idx.path), idx)


def _exported_layout(scene_dir: Path, name: str, depth_scale: Optional[float]) -> _Layout:
    intr, info = scene_dir / "intrinsic", _scene_info(scene_dir, name)
    K_c, K_d = _read_matrix(intr / "intrinsic_color.txt"), _read_matrix(intr / "intrinsic_depth.txt")
    E_c = _read_matrix(intr / "extrinsic_color.txt") if (intr / "extrinsic_color.txt").is_file() else np.eye(4)
    E_d = _read_matrix(intr / "extrinsic_depth.txt") if (intr / "extrinsic_depth.txt").is_file() else np.eye(4)
    numbers = np.asarray(sorted(n for n in map(C.numeric_stem, C.FileStore(scene_dir / "color").names()) if n is not None), np.int64)
    scale = depth_scale or 1000.0
    if "colorWidth" in info:
        cw, ch, dw, dh = (int(info[k]) for k in ("colorWidth", "colorHeight", "depthWidth", "depthHeight"))
    elif len(numbers):  # sizes from the first frame's images
        ch, cw = read_color(scene_dir / "color" / f"{numbers[0]}.jpg").shape[:2]
        dh, dw = read_depth(scene_dir / "depth" / f"{numbers[0]}.png", scale).shape
    else:
        cw = ch = dw = dh = 1
    return _Layout(K_c, K_d, E_c, E_d, (cw, ch), (dw, dh), scale, numbers, numbers / C.DEFAULT_FPS, str(scene_dir))


def _label_sources(root: Path, scene_dir: Path, name: str, labels: Optional[bool], label_map: Optional[str | Path]):
    """(label map or None, label store, instance store, use labels, use instances) of a scene;
    ``labels`` and ``label_map`` as in ``open_scannet``."""
    map_path = Path(label_map) if label_map is not None else _find_label_map(root, scene_dir)
    lmap = read_scannet_label_map(map_path) if map_path is not None and map_path.is_file() else None
    if label_map is not None and lmap is None:
        raise FileNotFoundError(f"{label_map}: ScanNet label map not found")
    lab_store = C.FileStore(scene_dir / "label-filt", scene_dir / f"{name}_2d-label-filt.zip")
    inst_store = C.FileStore(scene_dir / "instance-filt", scene_dir / f"{name}_2d-instance-filt.zip")
    use_labels = labels is not False and lab_store.exists() and lmap is not None
    if labels and not use_labels:
        raise FileNotFoundError(
            f"scannet/{name}: labels=True but " + ("no label-filt/ images" if not lab_store.exists() else f"no {LABEL_MAP_NAME} found (pass label_map=)")
        )  # fmt: skip
    use_inst = labels is not False and inst_store.exists()
    return lmap, lab_store, inst_store, use_labels, use_inst


def open_scannet(
    root: str | Path,
    scene: Optional[str] = None,
    *,
    source: str = "auto",
    labels: Optional[bool] = None,
    label_map: Optional[str | Path] = None,
    depth_scale: Optional[float] = None,
    intrinsics: Optional[dict] = None,
    max_depth: Optional[float] = None,
    stride: int = 1,
    max_frames: Optional[int] = None,
) -> RGBDSequence:
    """A ScanNetV2 scene as an ``RGBDSequence`` (see module docstring).

    ``source``: "exported" (color/ depth/ pose/ intrinsic/), "sens" (the raw stream) or "auto"
    (exported folders when present, else the ``.sens``). ``labels``: None = 2D labels when both
    the label images and the tsv are found, True = required, False = never. ``label_map``: path
    of ``scannetv2-labels.combined.tsv`` (default: looked up in root and its parents).
    """
    C.check_common_options("scannet", depth_scale, intrinsics, max_depth, stride, max_frames)
    root = Path(root)
    scene_dir, name = _scene_dir(root, scene)
    sens_files = sorted(scene_dir.glob("*.sens"))
    if source == "auto":
        source = "exported" if (scene_dir / "color").is_dir() else "sens" if sens_files else "exported"
    if source not in ("exported", "sens"):
        raise ValueError(f"scannet: source must be 'auto', 'exported' or 'sens', got {source!r}")
    lmap, lab_store, inst_store, use_labels, use_inst = _label_sources(root, scene_dir, name, labels, label_map)
    lay = _sens_layout(sens_files, scene_dir, name, depth_scale) if source == "sens" else _exported_layout(
        scene_dir, name, depth_scale)
    idx, scale, numbers = lay.sens, lay.scale, lay.numbers
    color_cam, depth_cam = C.override_cameras(PinholeCamera.from_K(lay.K_c, *lay.color_size),
                                              PinholeCamera.from_K(lay.K_d, *lay.depth_size), intrinsics)
    depth_to_color = C.registered_or_none(np.linalg.inv(lay.E_c) @ lay.E_d)
    depth_pose = C.registered_or_none(lay.E_d)  # the poses are of the rig's base frame

    def load_raw(k: int) -> Frame:
        n = int(numbers[k])
        if source == "sens":
            color, raw = read_sens_frame(idx, k)
            depth = depth_to_metres(raw, scale, (), f"{idx.path} frame {k} (depth)")
            pose, src = idx.poses[k], f"{idx.path} frame {k}"
        else:
            color, depth = read_color(scene_dir / "color" / f"{n}.jpg"), read_depth(scene_dir / "depth" / f"{n}.png", scale)
            if not (scene_dir / "pose" / f"{n}.txt").is_file():
                raise FileNotFoundError(f"{scene_dir / 'pose' / f'{n}.txt'}: pose file not found")
            pose, src = read_scannet_pose(scene_dir / "pose" / f"{n}.txt"), f"{scene_dir} frame {n}"
        pose = pose if depth_pose is None else pose @ depth_pose
        lab = inst = None
        if use_labels:
            lab = lmap.map_ids(_label_image(lab_store, f"{n}.png", color_cam))
        if use_inst:
            inst = _label_image(inst_store, f"{n}.png", color_cam).astype(np.int32)
        return Frame(k, 0.0, color, depth, pose, lab, inst, src)

    has_mesh = any((scene_dir / f"{name}_vh_clean_2{s}.ply").is_file() for s in ("", ".labels"))
    return C.make_sequence(
        dataset="scannet", name=name, source=lay.where, color_camera=color_cam, depth_camera=depth_cam,
        timestamps=lay.stamps, load_raw=load_raw, stride=stride, max_frames=max_frames, max_depth=max_depth,
        depth_to_color=depth_to_color, has_poses=True, has_labels=use_labels,
        load_ground_truth=(lambda: read_scannet_ground_truth(scene_dir, name, lmap)) if has_mesh else None,
    )  # fmt: skip
