"""``semrecon train``: training scenes through the cached flow, then ``tasks.nn.training.train``.

Each scene (a synthetic seed) is reconstructed by ``flows.reconstruct.reconstruct`` with the
config's groups (``conf/train.yaml``: ground-truth poses, oracle segmenter), so its frames, poses
and TSDF mesh are cached in the store and a second ``semrecon train`` reads them back instead of
rendering and fusing again. A scene's sample is then read from the artifacts: the TSDF mesh's
vertices and colours voxelised (``voxelize_points``, origin 0 = the SP-Block's), targets from the
ground-truth vertex labels (nearest ground-truth vertex within ``train.target_distance_m``), and
per keyframe the frames' ground-truth label maps with probability 1 (the paper trains on
ground-truth 2D labels), depth and poses. With ``train.mask_views`` > 0 each training scene also
runs the segment and masks steps with ``train.mask_segmenter`` (the simulated segmenter), and its
sample keeps the consistent masks of the same keyframes beside the labels.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import time
from dataclasses import dataclass

import numpy as np
from omegaconf import DictConfig, OmegaConf, open_dict

from flows import config as _config  # noqa: F401  (registers the resolvers)
from flows.config import CONF_DIR
from flows import datasets
from flows.reconstruct import reconstruct
from flows.artifacts import read_camera
from flows.store import ArtifactStore
from tasks.nn.network_config import NetworkConfig, network_config
from tasks.nn.scene_inputs import point_targets, voxel_targets, voxelize_points
from tasks.nn.augment import NO_AUGMENT
from tasks.nn.training import Augment, Keyframes, SceneSample, TrainParams, TrainResult, train

log = logging.getLogger("semrecon")


def scene_config(cfg: DictConfig, seed: int) -> DictConfig:
    """``cfg`` with the synthetic scene of ``seed``."""
    scene = cfg.copy()
    with open_dict(scene):
        scene.dataset.seed = int(seed)
    return scene


def sample_scene_config(cfg: DictConfig, seed: int) -> DictConfig:
    """``scene_config`` with the semantic and network steps off: a sample reads only the frames,
    poses and TSDF artifacts, and the steps after them (oracle masks, label fusion, scores, the
    shipped network) cost ~10 s a cached scene for nothing (their keys do not enter those three)."""
    scene = scene_config(cfg, seed)
    with open_dict(scene):
        scene.segmenter.backend = "none"
        scene.network.checkpoint = None
    return scene


def sample_from_artifacts(name: str, frames, poses, tsdf, network: NetworkConfig,
                          target_distance_m: float) -> SceneSample:
    """A scene's ``SceneSample`` from its frames / poses / tsdf artifact groups."""
    if "gt_vertex_labels" not in frames:
        raise ValueError(f"{name}: training needs ground-truth vertex labels")
    vertices = tsdf["vertices"][:]
    colors = tsdf["colors"][:]
    normals = tsdf["normals"][:] if network.minkunet.in_channels == 6 else None
    vox = voxelize_points(vertices, colors, network.sp_block.voxel_size, normals=normals,
                          origin=network.sp_block.origin)
    ptargets = point_targets(vertices, frames["gt_vertices"][:], frames["gt_vertex_labels"][:],
                             target_distance_m)
    targets = voxel_targets(vox, ptargets)
    # the points themselves, for geometric augmentation (rotate / scale, then voxelise again)
    pfeats = np.asarray(colors, np.float64)
    pfeats = (pfeats / 255.0 if np.asarray(colors).dtype == np.uint8 else pfeats) - 0.5
    if normals is not None:
        pfeats = np.concatenate([pfeats, np.asarray(normals, np.float64)], axis=1)
    points = (np.asarray(vertices, np.float32), pfeats.astype(np.float32), ptargets)
    keys = [int(i) for i in poses["keyframes"][:]]
    labels = np.stack([frames["labels"][i] for i in keys]).astype(np.int64)
    keyframes = Keyframes(labels=labels, probabilities=(labels > 0).astype(np.float32),
                          poses=np.stack([poses["poses"][i] for i in keys]),
                          camera=read_camera(frames),
                          depth=np.stack([frames["depth"][i] for i in keys]))
    return SceneSample(name, vox, targets, keyframes, points=points)


def mask_scene_config(cfg: DictConfig, seed: int) -> DictConfig:
    """``scene_config`` with the segmenter group ``train.mask_segmenter`` and the network off: the
    run that gives a training scene its masks (frames, poses and TSDF are the cached ones: the
    segmenter is not in their keys)."""
    scene = scene_config(cfg, seed)
    with open_dict(scene):
        scene.segmenter = OmegaConf.load(os.path.join(CONF_DIR, "segmenter", f"{cfg.train.mask_segmenter}.yaml"))
        scene.network.checkpoint = None
    return scene


def mask_keyframes(sample: SceneSample, masks) -> Keyframes:
    """``sample``'s keyframes with the consistent masks and their probabilities as the maps."""
    kf = sample.keyframes
    labels, probabilities = masks["labels"][:].astype(np.int64), masks["probability"][:].astype(np.float32)
    if len(labels) != len(kf):
        raise ValueError(f"{sample.name}: {len(labels)} masks for {len(kf)} keyframes")
    return Keyframes(labels=labels, probabilities=probabilities, poses=kf.poses, camera=kf.camera, depth=kf.depth)


def build_samples(cfg: DictConfig, seeds, network: NetworkConfig, output_dir: str,
                  with_masks: bool = False) -> list[SceneSample]:
    """Reconstruct (or reuse) the scene of each seed and read its sample (``with_masks``: and its
    ``mask_keyframes``, from a second run with the mask segmenter)."""
    if cfg.tracker.method != "groundtruth":
        # targets come from the ground-truth mesh: the reconstruction must be in its frame
        raise ValueError("training scenes need tracker=groundtruth (the mesh in the ground truth's frame)")
    store = ArtifactStore(cfg.paths.store)
    samples = []
    for seed in seeds:
        scene = sample_scene_config(cfg, seed)
        t0 = time.perf_counter()
        run = reconstruct(scene, os.path.join(output_dir, "scenes", f"seed{int(seed)}"))
        groups = {k: store.open(run.outcomes[k].ref) for k in ("frames", "poses", "tsdf")}
        s = sample_from_artifacts(f"{scene.dataset.name}/{datasets.scene_id(scene.dataset)}", **groups,
                                  network=network, target_distance_m=float(cfg.train.target_distance_m))
        if with_masks:
            masked = reconstruct(mask_scene_config(cfg, seed), os.path.join(output_dir, "scenes", f"seed{int(seed)}-masks"))
            keys = store.open(masked.outcomes["segment"].ref)["keyframes"][:]
            if not np.array_equal(keys, groups["poses"]["keyframes"][:]):
                raise ValueError(f"{s.name}: the masks run chose other keyframes than the labels")
            s = dataclasses.replace(s, mask_keyframes=mask_keyframes(s, store.open(masked.outcomes["masks"].ref)))
        log.info("[train] scene seed %s: %d voxels, %d keyframes (%.1f s)", seed, len(s.voxels),
                 len(s.keyframes), time.perf_counter() - t0)
        samples.append(s)
    return samples


def augment_params(a: DictConfig | None) -> Augment:
    """``train.augment`` as an ``Augment`` (absent: no augmentation)."""
    if a is None:
        return NO_AUGMENT
    return Augment(rotate=bool(a.get("rotate", False)), scale=float(a.get("scale", 0.0)),
                   color_shift=float(a.get("color_shift", 0.0)),
                   color_noise=float(a.get("color_noise", 0.0)),
                   color_drop=float(a.get("color_drop", 0.0)),
                   random_view_count=bool(a.get("random_view_count", False)))


def train_params(t: DictConfig) -> TrainParams:
    return TrainParams(epochs=int(t.epochs), lr=float(t.lr), momentum=float(t.momentum),
                       weight_decay=float(t.weight_decay), num_views=int(t.num_views),
                       batch_scenes=int(t.batch_scenes), seed=int(t.seed),
                       checkpoint_every=int(t.checkpoint_every), progress=bool(t.progress),
                       augment=augment_params(t.get("augment")),
                       lr_schedule=str(t.get("lr_schedule", "constant")),
                       class_balance=float(t.get("class_balance", 0.0)),
                       mask_views=float(t.get("mask_views", 0.0)))


@dataclass
class TrainingRun:
    result: TrainResult
    model_path: str
    metrics_path: str
    build_seconds: float


def run_training(cfg: DictConfig, output_dir: str) -> TrainingRun:
    """The whole of ``semrecon train``: scenes, training (resumed when ``train.resume``), and the
    model checkpoint (``tasks.nn.checkpoints`` format) at ``train.export``."""
    from tasks.nn.checkpoints import save_checkpoint

    t = cfg.train
    network = network_config(str(t.network))
    t0 = time.perf_counter()
    train_set = build_samples(cfg, list(t.scenes), network, output_dir,
                              with_masks=float(t.get("mask_views", 0.0)) > 0 and network.use_2d)
    val_set = build_samples(cfg, list(t.val_scenes), network, output_dir)
    build_seconds = time.perf_counter() - t0
    result = train(network, train_set, val_set, train_params(t), str(t.checkpoint_dir),
                   resume=bool(t.resume))
    last = result.metrics.iloc[-1].to_dict() if len(result.metrics) else {}
    extra = {"train": OmegaConf.to_container(t, resolve=True),
             "scene": {k: OmegaConf.to_container(cfg[k], resolve=True)
                       for k in ("dataset", "tracker", "keyframes", "tsdf")},
             "metrics": [{k: float(v) for k, v in row.items()}
                         for row in result.metrics.to_dict("records")],
             "final": {k: float(v) for k, v in last.items()}}
    model_path = str(save_checkpoint(str(t.export), result.model, network, extra))
    return TrainingRun(result, model_path, os.path.join(str(t.checkpoint_dir), "metrics.csv"),
                       build_seconds)


def summary_lines(run: TrainingRun) -> list[str]:
    m = run.result.metrics
    last = m.iloc[-1] if len(m) else None
    resumed = run.result.resumed_from
    lines = [f"scenes: built or read in {run.build_seconds:.1f} s; training {run.result.seconds:.1f} s"
             + (f" (resumed from the checkpoint after {resumed[0]} epochs and {resumed[1]} iterations)"
               if resumed else "")]
    if last is not None:
        lines.append(f"final epoch {int(last['epoch'])}: train loss {last['train_loss']:.4f}, "
                     f"val mIoU {last['val_miou']:.4f}, val mAcc {last['val_macc']:.4f}")
    lines += [f"checkpoint: {run.model_path}", f"metrics: {run.metrics_path}",
              f"resume state: {run.result.state_path}"]
    return lines
