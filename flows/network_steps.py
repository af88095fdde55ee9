"""The 2D-3D network's inference as cached steps (paper section V), run after the semantic steps
when ``network.checkpoint`` names a checkpoint (``tasks/nn/checkpoints.py``):

    net_inputs  the TSDF mesh voxelised at the network's voxel size + the views (keyframes chosen
                per ``network.view_selection``: spread in time, or the most voxels seen together),
                label / probability maps per ``network.masks``,
                tracked poses, depth) at the network's image size
    pyramid     ResNet-18 feature pyramid per view (levels L1..L4)
    projection  per encoder level: the (voxel, view) pairs of B_k and their sampled features
    dot         per encoder level: DoT + max over views, one feature row per voxel
    decode      MinkUNet with the fused features -> per-voxel logits and labels (the best class
                of all, or of those the views show: ``network.classes``), per-vertex labels
    net_score   the vertex labels scored on the ground-truth mesh as the ``labels`` step scores

A checkpoint whose network has no 2D branch (``use_2d`` false, the ``-3d`` presets) runs
``net_inputs -> decode -> net_score`` (no views stored, decode without extras).

Cache keys: the weights' file digest is in the version of every step that reads the weights
(pyramid, dot, decode); ``net_inputs`` and ``projection`` read only the network's configuration,
so theirs holds the digest of that (a retrained checkpoint reuses them). The checkpoint's path is
not in any key: a copy of the same file reuses everything. ``network.device`` / ``threads`` are
not in the keys either. Arrays of a level are named by encoder level ``l`` (tensor stride 2**l):
``_l4`` holds pyramid level L1, ..., ``_l1`` L4; ``_l0`` the finest-level route (the views'
encoded images at the stride-1 voxels, ``SPBlockConfig.fine_route``) when the checkpoint has it;
that route reads the views at the mesh vertices (``surface_points`` in ``net_inputs``) when the
checkpoint's ``fine_sampling`` is ``points``.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import os
from dataclasses import dataclass
from typing import Mapping

import numpy as np
import torch
import zarr
from omegaconf import DictConfig, OmegaConf

from flows.artifacts import read_camera, read_segmentation
from flows.semantic_steps import score_vertex_labels
from flows.steps import SceneContext
from flows.store import ArtifactWriter
from tasks.segmentation import label_fusion
from tasks.metrics import semantic as semantic_metrics
from tasks.nn import checkpoints
from tasks.nn.network_config import PAPER_LEVELS, NetworkConfig, encoder_level
from tasks.nn.scene_inputs import (argmax_over, classes_in_views, coverage_views, make_views, select_views,
                                   train_ids_to_nyu40, voxelize_points)
from tasks.nn.sp_block import SemanticReconNet, SurfacePoints, Views
from tasks.nn.sparse import SparseTensor

VERSION = "1"  # of this module's logic (view choice, voxelisation call, what is stored)
MASK_SOURCES = ("consistent", "raw", "oracle")
VIEW_SELECTIONS = ("spread", "coverage")
CLASS_RULES = ("all", "views")  # network.classes
LEVELS = tuple(encoder_level(i) for i in PAPER_LEVELS)  # 4, 3, 2, 1


# -- the checkpoint --------------------------------------------------------------------------------
@dataclass(frozen=True)
class CheckpointInfo:
    path: str
    digest: str  # of the file: the weights
    config_digest: str  # of the network configuration stored in it
    config: NetworkConfig


@functools.lru_cache(maxsize=8)
def _checkpoint_info(path: str, mtime_ns: int, size: int) -> CheckpointInfo:
    payload = checkpoints.read_checkpoint(path)
    config = checkpoints.config_from_dict(payload["network_config"], where=path)
    config_digest = hashlib.blake2b(json.dumps(payload["network_config"], sort_keys=True).encode(), digest_size=16)
    return CheckpointInfo(path, checkpoints.file_digest(path), config_digest.hexdigest(), config)


def checkpoint_info(cfg: DictConfig) -> CheckpointInfo:
    """The configured checkpoint (read once per file version); a clear error naming it when it is
    missing or unusable."""
    path = cfg.network.checkpoint
    if path is None:
        raise ValueError("network.checkpoint is null: the network steps do not run")
    path = os.path.abspath(str(path))
    if not os.path.isfile(path):
        raise FileNotFoundError(f"network.checkpoint={path}: no such file (train one with `semrecon train`, "
                                "or set network.checkpoint=null to skip the network steps)")
    st = os.stat(path)
    return _checkpoint_info(path, st.st_mtime_ns, st.st_size)


@functools.lru_cache(maxsize=2)
def _model(path: str, digest: str, device: str) -> SemanticReconNet:
    model, meta = checkpoints.load_model(path, device)
    if meta["digest"] != digest:
        raise RuntimeError(f"{path} changed while the run was using it")
    return model


def _load(ctx: SceneContext) -> SemanticReconNet:
    info = checkpoint_info(ctx.cfg)
    return _model(info.path, info.digest, str(ctx.cfg.network.device))


@contextlib.contextmanager
def _torch_threads(cfg: DictConfig):
    """``network.threads`` intra-op threads while a step runs (torch's setting is process-wide)."""
    before = torch.get_num_threads()
    torch.set_num_threads(int(cfg.network.threads))
    try:
        with torch.inference_mode():
            yield
    finally:
        torch.set_num_threads(before)


# -- reading the stored inputs back ----------------------------------------------------------------
def _voxels(ni: zarr.Group, device) -> tuple[SparseTensor, tuple[float, float, float]]:
    """The voxel tensor (a fresh coordinate manager each time: the coarse sets are rebuilt exactly
    as the first time) and the origin of its coordinates."""
    x = SparseTensor(torch.as_tensor(ni["feats"][:], device=device), torch.as_tensor(ni["coords"][:], device=device))
    return x, tuple(ni.attrs["origin"])


def _surface(ni: zarr.Group, device) -> SurfacePoints | None:
    """The mesh vertices and their voxel rows, when the finest-level route reads them."""
    if "surface_points" not in ni:
        return None
    return SurfacePoints(torch.as_tensor(ni["surface_points"][:], device=device),
                         torch.as_tensor(ni["point_to_voxel"][:], device=device))


def _views(ni: zarr.Group, config: NetworkConfig, device) -> Views:
    depth = ni["view_depth"][:] if "view_depth" in ni else None
    return Views.from_semantic(
        torch.as_tensor(ni["view_labels"][:].astype(np.int64)), torch.as_tensor(ni["view_probability"][:]),
        torch.as_tensor(ni["view_poses"][:]), torch.as_tensor(ni["view_intrinsics"][:]),
        None if depth is None else torch.as_tensor(depth), mode=config.semantic_encoding,
        num_classes=config.num_semantic_classes,
    ).to(device)


def _keyframe_maps(ctx: SceneContext, inputs: Mapping[str, zarr.Group], picked: np.ndarray):
    """Label and probability maps (V, H, W) of the picked keyframes, from ``network.masks``."""
    fr, sg, ms = inputs["frames"], inputs["segment"], inputs["masks"]
    source = str(ctx.cfg.network.masks)
    if source == "consistent":
        return np.stack([ms["labels"][k] for k in picked]), np.stack([ms["probability"][k] for k in picked])
    if source == "raw":
        segs = [read_segmentation(sg, int(k)) for k in picked]
        return np.stack([s.label_map() for s in segs]), np.stack([s.probability_map for s in segs])
    if source == "oracle":
        if not fr.attrs["has_labels"]:
            raise ValueError(f"network.masks=oracle: {ctx.dataset}/{ctx.scene} has no 2D labels")
        keys = sg["keyframes"][:]
        labels = np.stack([fr["labels"][keys[k]] for k in picked])
        return labels, (labels > 0).astype(np.float32)  # ground truth: certain where labelled
    raise ValueError(f"network.masks must be one of {MASK_SOURCES}, got {source!r}")


def _pick_views(ctx: SceneContext, fr: zarr.Group, poses: np.ndarray, frames_idx: np.ndarray,
                vertices: np.ndarray, point_to_voxel: np.ndarray, num_voxels: int) -> np.ndarray:
    """Which of the tracked keyframes (frames ``frames_idx``) the network sees, per
    ``network.view_selection``: ``spread`` evenly over the sequence, or ``coverage``, the views
    that together see the most voxels (each keyframe's depth-tested mesh vertices, by label
    fusion's visibility rule, mapped to their voxels)."""
    num_views, mode = int(ctx.cfg.network.num_views), str(ctx.cfg.network.view_selection)
    if mode == "spread":
        return select_views(len(frames_idx), num_views, "spread")
    if mode != "coverage":
        raise ValueError(f"network.view_selection must be one of {VIEW_SELECTIONS}, got {mode!r}")
    # label fusion's default tolerances, not the fusion group's: those are not in this step's key
    camera, params = read_camera(fr), label_fusion.FusionParams()
    seen = [point_to_voxel[label_fusion.visible_pixels(vertices, fr["depth"][int(i)], poses[int(i)], camera, params)[0]]
            for i in frames_idx]  # fmt: skip
    return coverage_views(seen, num_views, num_voxels)


# -- the steps -------------------------------------------------------------------------------------
def compute_net_inputs(ctx: SceneContext, inputs: Mapping[str, zarr.Group], w: ArtifactWriter) -> None:
    config = checkpoint_info(ctx.cfg).config
    fr, po, ts = inputs["frames"], inputs["poses"], inputs["tsdf"]
    vertices = ts["vertices"][:]
    if len(vertices) == 0:
        raise ValueError(f"{ctx.dataset}/{ctx.scene}: the TSDF mesh is empty, nothing for the network to label")
    if config.minkunet.in_channels not in (3, 6):
        raise ValueError(f"{checkpoint_info(ctx.cfg).path}: the network takes {config.minkunet.in_channels} "
                         "input channels; voxels carry colour (3) or colour + normal (6)")
    normals = ts["normals"][:] if config.minkunet.in_channels == 6 else None
    # The origin the network was trained with (flows/train.py voxelises with it too).
    vox = voxelize_points(vertices, ts["colors"][:], config.sp_block.voxel_size, normals, config.sp_block.origin)
    w.put("coords", vox.coords)
    w.put("feats", vox.feats)
    w.put("point_to_voxel", vox.point_to_voxel)
    if config.use_2d and config.fine_route != "none" and config.sp_block.fine_sampling == "points":
        w.put("surface_points", np.asarray(vertices, np.float64))  # the finest-level route reads these
    w.attrs.update(voxel_size=vox.voxel_size, origin=[float(o) for o in vox.origin], use_2d=config.use_2d)
    if not config.use_2d:
        return  # the 3D branch alone reads no views: its inputs do not change with network.masks
    keys, poses = inputs["segment"]["keyframes"][:], po["poses"][:]
    tracked = np.flatnonzero(np.all(np.isfinite(poses[keys].reshape(len(keys), -1)), axis=1))
    picked = tracked[_pick_views(ctx, fr, poses, keys[tracked], vertices, vox.point_to_voxel, len(vox.coords))]
    w.attrs["num_views"] = len(picked)  # not the mask source: equal maps must give equal digests
    if len(picked) == 0:
        return  # no tracked keyframe: the SP-Block contributes zeros
    labels, probs = _keyframe_maps(ctx, inputs, picked)
    frames_idx = keys[picked]
    views = make_views(labels, probs, poses[frames_idx], read_camera(fr),
                       np.stack([fr["depth"][i] for i in frames_idx]), config)
    w.put("view_frames", frames_idx.astype(np.int64))
    w.put("view_labels", views.labels.numpy().astype(np.uint16))
    w.put("view_probability", views.images[:, -1].numpy())  # R_p is the encoding's last channel
    w.put("view_poses", poses[frames_idx])
    w.put("view_intrinsics", views.intrinsics[0].double().numpy())
    w.put("view_depth", views.depth.numpy())


def compute_pyramid(ctx: SceneContext, inputs: Mapping[str, zarr.Group], w: ArtifactWriter) -> None:
    model, ni = _load(ctx), inputs["net_inputs"]
    if "view_labels" in ni:
        with _torch_threads(ctx.cfg):
            fmaps = model.sp_block.feature_pyramid(_views(ni, model.config, ctx.cfg.network.device))
        for i, lvl in zip(PAPER_LEVELS, LEVELS):
            w.put(f"features_l{lvl}", fmaps[i - 1].cpu().numpy())
    w.attrs["num_views"] = int(ni.attrs["num_views"])


def compute_projection(ctx: SceneContext, inputs: Mapping[str, zarr.Group], w: ArtifactWriter) -> None:
    model, ni, py = _load(ctx), inputs["net_inputs"], inputs["pyramid"]
    device = ctx.cfg.network.device
    x, origin = _voxels(ni, device)
    volumes = {}
    if f"features_l{LEVELS[0]}" in py:  # views were given
        fmaps = [torch.as_tensor(py[f"features_l{lvl}"][:], device=device) for lvl in LEVELS]
        with _torch_threads(ctx.cfg):
            volumes = model.sp_block.project(x, _views(ni, model.config, device), fmaps, origin, _surface(ni, device))
    for lvl, (rows, view, feats) in volumes.items():
        w.put(f"rows_l{lvl}", rows.cpu().numpy())
        w.put(f"view_l{lvl}", view.cpu().numpy())
        w.put(f"feats_l{lvl}", feats.cpu().numpy())
    w.attrs["pairs"] = {f"l{lvl}": int(v[0].numel()) for lvl, v in volumes.items()}


def compute_dot(ctx: SceneContext, inputs: Mapping[str, zarr.Group], w: ArtifactWriter) -> None:
    model, ni, pj = _load(ctx), inputs["net_inputs"], inputs["projection"]
    device = ctx.cfg.network.device
    x, _ = _voxels(ni, device)
    volumes = None
    if f"rows_l{LEVELS[0]}" in pj:
        volumes = {lvl: tuple(torch.as_tensor(pj[f"{a}_l{lvl}"][:], device=device) for a in ("rows", "view", "feats"))
                   for lvl in model.sp_block.levels}  # fmt: skip
    with _torch_threads(ctx.cfg):
        pooled = model.sp_block.fuse(x, volumes)
    for lvl, f in pooled.items():
        w.put(f"pooled_l{lvl}", f.cpu().numpy())


def _allowed_classes(ctx: SceneContext, ni: zarr.Group) -> np.ndarray | None:
    """The classes a voxel may take, per ``network.classes``: ``all``, or ``views``, those the
    views' masks show, and wall and floor (a class no view shows is one the network has no 2D
    evidence of, and under ScanNet's pooled rules one predicted in a room without it scores an
    IoU of 0). None (every class) for ``all`` and for a network or scene without views."""
    mode = str(ctx.cfg.network.classes)
    if mode not in CLASS_RULES:
        raise ValueError(f"network.classes must be one of {CLASS_RULES}, got {mode!r}")
    if mode == "all" or "view_labels" not in ni:
        return None
    return classes_in_views(ni["view_labels"][:])


def compute_decode(ctx: SceneContext, inputs: Mapping[str, zarr.Group], w: ArtifactWriter) -> None:
    model, ni = _load(ctx), inputs["net_inputs"]
    device = ctx.cfg.network.device
    x, _ = _voxels(ni, device)
    with _torch_threads(ctx.cfg):
        extra = None
        if model.sp_block is not None:
            dot = inputs["dot"]
            levels = model.sp_block.levels  # LEVELS, then 0 with the finest-level route
            extra = model.sp_block.extras(x, {lvl: torch.as_tensor(dot[f"pooled_l{lvl}"][:], device=device) for lvl in levels})
        logits = model.decode(x, extra).feats.float().cpu().numpy()
    voxel_labels = train_ids_to_nyu40(argmax_over(logits, _allowed_classes(ctx, ni))).astype(np.uint16)
    w.put("logits", logits)  # not restricted: the network's own scores
    w.put("voxel_labels", voxel_labels)
    w.put("vertex_labels", voxel_labels[ni["point_to_voxel"][:]])  # each TSDF vertex takes its voxel's
    w.attrs["network"] = model.config.name


def compute_net_score(ctx: SceneContext, inputs: Mapping[str, zarr.Group], w: ArtifactWriter) -> None:
    dec = inputs["decode"]
    labels = dec["vertex_labels"][:]
    metrics: dict = {"network": dec.attrs["network"], "network_labelled_vertex_share": float((labels > 0).mean())}
    scored = score_vertex_labels(labels, inputs, float(ctx.cfg.network.transfer_distance_m))
    if scored is not None:
        metrics.update(scored.metrics(""))
        w.put("gt_confusion", scored.confusion)
        w.put("gt_confusion_all", scored.confusion_all)
    w.attrs["metrics"] = metrics


# -- what the step graph (flows.pipeline) asks of the checkpoint ----------------------------------
def config_version(cfg: DictConfig) -> str:
    """The version of the steps that read the network's configuration only (a retrained checkpoint
    reuses them)."""
    return f"{VERSION}.cfg-{checkpoint_info(cfg).config_digest}"


def weights_version(cfg: DictConfig) -> str:
    """The version of the steps that read the weights."""
    return f"{VERSION}.w-{checkpoint_info(cfg).digest}"


# The pyramid step's own logic: 2 = the stem convolves only the input channels a view shows
# (tasks/nn/resnet18_pyramid.py ResNet18.stem_conv: the same features up to float rounding).
PYRAMID_VERSION = "2"


def pyramid_version(cfg: DictConfig) -> str:
    return f"{weights_version(cfg)}.p{PYRAMID_VERSION}"


def score_version(cfg: DictConfig) -> str:
    return f"{VERSION}.{label_fusion.VERSION}.{semantic_metrics.VERSION}"


def uses_2d(cfg: DictConfig) -> bool:
    """Whether the configured checkpoint's network has the 2D branch (the pyramid, projection and
    DoT steps, and the decode that reads them). Raises, naming the file, when the checkpoint is
    missing or unusable, or ``network.masks`` is not a mask source: a run fails before any work."""
    if str(cfg.network.masks) not in MASK_SOURCES:
        raise ValueError(f"network.masks must be one of {MASK_SOURCES}, got {cfg.network.masks!r}")
    return checkpoint_info(cfg).config.use_2d
