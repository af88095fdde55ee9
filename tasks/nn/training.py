"""Training of ``SemanticReconNet`` (paper section V): SGD (lr 0.01, momentum 0.9), cross entropy
over ScanNet-20 voxel targets (``IGNORE_INDEX`` ignored), random keyframe views per iteration
(``spread`` views at evaluation), ``batch_scenes`` scenes per iteration, epochs.

Resumable bit for bit: ``train`` writes ``last.pt`` (atomically: temporary file, then
``os.replace``) after every epoch and every ``checkpoint_every`` iterations, holding the model,
the optimizer, the torch RNG and the view/order ``torch.Generator`` states, the epoch's scene
order, the position in it and the epoch's running sums. A run killed anywhere resumes from the
last checkpoint and ends with the same weights and the same metrics table (``seconds`` aside) as
an uninterrupted run of the same seed, provided it runs with the same torch thread count (CPU
reductions are ordered by thread).

Pure: arrays and dataclasses in, a model and a pandas table out; the only files are the
checkpoint and ``metrics.csv`` in ``out_dir``.
"""

from __future__ import annotations

import dataclasses
import os
import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from tasks import semantic_metrics
from tasks.camera import PinholeCamera
from tasks.nn.network_config import NetworkConfig
from tasks.nn.scene_inputs import (IGNORE_INDEX, NUM_TRAIN_CLASSES, VoxelInput, make_views,
                                   select_views, train_ids_to_nyu40)
from tasks.nn.sp_block import SemanticReconNet, Views
from tasks.nn.sparse import SparseTensor

VERSION = "1"
STATE_FILE = "last.pt"
METRICS_FILE = "metrics.csv"
METRIC_COLUMNS = ("epoch", "iterations", "train_loss", "train_miou", "train_macc", "val_miou",
                  "val_macc", "seconds")


@dataclass
class Keyframes:
    """The views a scene offers: NYU40 label maps (K, H, W) (0 = unsegmented), probability maps
    (K, H, W) or None, camera-to-world ``poses`` (K, 4, 4), the maps' ``camera``, z-depth
    (K, H, W) or None. Kept at the maps' resolution; ``views`` resizes only the chosen ones, so
    a scene holds a few MB instead of K encoded 41-channel images."""

    labels: np.ndarray
    probabilities: np.ndarray | None
    poses: np.ndarray
    camera: PinholeCamera
    depth: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.labels.shape[0])

    def views(self, index: np.ndarray, config: NetworkConfig) -> Views:
        pick = (lambda a: None if a is None else a[index])  # noqa: E731
        return make_views(self.labels[index], pick(self.probabilities), self.poses[index],
                          self.camera, pick(self.depth), config)


@dataclass
class SceneSample:
    """One training / validation scene: its voxels (``origin`` must be the SP-Block's, 0 by
    default), voxel targets (N,) ScanNet-20 train ids with ``IGNORE_INDEX``, its keyframes."""

    name: str
    voxels: VoxelInput
    targets: np.ndarray
    keyframes: Keyframes | None = None

    def __post_init__(self) -> None:
        if len(self.targets) != len(self.voxels):
            raise ValueError(f"{self.name}: {len(self.targets)} targets for {len(self.voxels)} voxels")


@dataclass(frozen=True)
class TrainParams:
    """``checkpoint_every``: iterations between mid-epoch checkpoints (0: epoch ends only).
    ``batch_scenes``: scenes per iteration (the paper's batch is 12 scenes on 4 GPUs)."""

    epochs: int = 10
    lr: float = 0.01
    momentum: float = 0.9
    weight_decay: float = 1e-4
    num_views: int = 5
    batch_scenes: int = 1
    seed: int = 0
    checkpoint_every: int = 0
    progress: bool = True

    def identity(self) -> dict:
        """What a resumed run must share with the one that wrote the checkpoint (epochs may
        grow: a finished run resumed with more epochs continues)."""
        d = dataclasses.asdict(self)
        for free in ("epochs", "checkpoint_every", "progress"):
            d.pop(free)
        return d


@dataclass
class TrainResult:
    model: SemanticReconNet
    metrics: "pandas.DataFrame"  # noqa: F821  (METRIC_COLUMNS, one row per epoch)
    state_path: str
    resumed_from: tuple[int, int] | None = None  # (epoch, iteration in epoch) of the checkpoint
    seconds: float = 0.0  # wall time of this call


# -- batches --------------------------------------------------------------------------------------
def collate(samples: Sequence[SceneSample], views: Sequence[Views | None]
            ) -> tuple[SparseTensor, torch.Tensor, Views | None]:
    """Scenes as one sparse batch (scene i = batch index i), their targets, their views."""
    coords, feats, targets = [], [], []
    for i, s in enumerate(samples):
        c = torch.as_tensor(s.voxels.coords, dtype=torch.long).clone()
        c[:, 0] = i
        coords.append(c)
        feats.append(torch.as_tensor(s.voxels.feats, dtype=torch.float32))
        targets.append(torch.as_tensor(s.targets, dtype=torch.long))
    x = SparseTensor(torch.cat(feats), torch.cat(coords))
    given = [(i, v) for i, v in enumerate(views) if v is not None and len(v) > 0]
    if not given:
        return x, torch.cat(targets), None
    cat = (lambda name: torch.cat([getattr(v, name) for _, v in given]))  # noqa: E731
    depth = None if any(v.depth is None for _, v in given) else cat("depth")
    batch = torch.cat([torch.full((len(v),), i, dtype=torch.long) for i, v in given])
    return x, torch.cat(targets), Views(cat("images"), cat("labels"), cat("poses"),
                                        cat("intrinsics"), depth, batch)


def scene_views(model: SemanticReconNet, sample: SceneSample, num_views: int, mode: str,
                generator: torch.Generator | None = None) -> Views | None:
    """The views the network sees for ``sample`` (None for the 3D branch alone)."""
    if model.sp_block is None or sample.keyframes is None or num_views <= 0:
        return None
    index = select_views(len(sample.keyframes), num_views, mode, generator)
    return sample.keyframes.views(index, model.config) if len(index) else None


# -- evaluation -----------------------------------------------------------------------------------
def voxel_confusion(pred_train_ids, target_train_ids) -> np.ndarray:
    """ScanNet-20 confusion (20, 21) of per-voxel predictions against targets (train ids;
    ``IGNORE_INDEX`` targets count nowhere), by ``tasks.semantic_metrics``' rules."""
    return semantic_metrics.confusion_matrix(train_ids_to_nyu40(target_train_ids),
                                             train_ids_to_nyu40(pred_train_ids))


@torch.no_grad()
def predict(model: SemanticReconNet, sample: SceneSample, num_views: int) -> np.ndarray:
    """Train ids (N,) of the scene's voxels, eval mode, ``spread`` views."""
    was_training = model.training
    model.eval()
    try:
        x, _, views = collate([sample], [scene_views(model, sample, num_views, "spread")])
        return model(x, views).feats.argmax(1).numpy()
    finally:
        model.train(was_training)


def evaluate(model: SemanticReconNet, samples: Sequence[SceneSample], num_views: int
             ) -> np.ndarray:
    """Confusion (20, 21) pooled over ``samples`` (scores pool voxels, as the benchmark does)."""
    total = np.zeros((NUM_TRAIN_CLASSES, NUM_TRAIN_CLASSES + 1), np.int64)
    for s in samples:
        total += voxel_confusion(predict(model, s, num_views), s.targets)
    return total


def _score(conf: np.ndarray) -> tuple[float, float]:
    return semantic_metrics.miou(conf), semantic_metrics.macc(conf)


# -- checkpoints ----------------------------------------------------------------------------------
def atomic_save(obj, path: str) -> None:
    """``torch.save`` to a temporary file in the same folder, then rename: a reader (or a resumed
    run) sees the previous complete file or the new one, never a torn one."""
    tmp = f"{path}.partial-{os.getpid()}"
    torch.save(obj, tmp)
    os.replace(tmp, path)


def _config_dict(config: NetworkConfig) -> dict:
    return dataclasses.asdict(config)


@dataclass
class _Progress:
    """Where the run is: everything a resumed run needs besides the model and optimizer."""

    epoch: int = 0  # 0-based epoch in progress
    step: int = 0  # iterations done in this epoch
    order: list = field(default_factory=list)  # this epoch's batches of scene indices
    loss_sum: float = 0.0
    loss_count: int = 0
    confusion: np.ndarray = field(
        default_factory=lambda: np.zeros((NUM_TRAIN_CLASSES, NUM_TRAIN_CLASSES + 1), np.int64))
    seconds: float = 0.0  # this epoch's wall time before the checkpoint
    rows: list = field(default_factory=list)  # finished epochs' METRIC_COLUMNS


def _state(model, optimizer, gen, progress: _Progress, identity: dict) -> dict:
    return {"version": VERSION, "identity": identity, "model": model.state_dict(),
            "optimizer": optimizer.state_dict(), "generator": gen.get_state(),
            "torch_rng": torch.get_rng_state(), "progress": dataclasses.asdict(progress)}


def _identity(config: NetworkConfig, params: TrainParams, train: Sequence[SceneSample],
              val: Sequence[SceneSample]) -> dict:
    return {"network": _config_dict(config), "params": params.identity(),
            "train_scenes": [s.name for s in train], "val_scenes": [s.name for s in val]}


def _load_state(path: str, identity: dict, model, optimizer, gen) -> _Progress:
    state = torch.load(path, map_location="cpu", weights_only=False)
    if state.get("version") != VERSION or state["identity"] != identity:
        raise ValueError(f"{path} was written by a different training run (network, scenes or "
                         "hyper-parameters differ); use another checkpoint folder or resume=false")
    model.load_state_dict(state["model"])
    optimizer.load_state_dict(state["optimizer"])
    gen.set_state(state["generator"])
    torch.set_rng_state(state["torch_rng"])
    return _Progress(**state["progress"])


def _write_metrics(rows: list, out_dir: str):
    import pandas as pd

    table = pd.DataFrame(rows, columns=list(METRIC_COLUMNS))
    tmp = os.path.join(out_dir, f"{METRICS_FILE}.partial-{os.getpid()}")
    table.to_csv(tmp, index=False)
    os.replace(tmp, os.path.join(out_dir, METRICS_FILE))
    return table


# -- the loop -------------------------------------------------------------------------------------
IterationCallback = Callable[[int, int, float], None]  # (epoch, iteration in epoch, loss)


def train(config: NetworkConfig, train_scenes: Sequence[SceneSample],
          val_scenes: Sequence[SceneSample], params: TrainParams, out_dir: str,
          resume: bool = True, on_iteration: IterationCallback | None = None) -> TrainResult:
    """Train a fresh ``SemanticReconNet(config)`` (or resume ``out_dir/last.pt``) and return it
    with the per-epoch metrics (also in ``out_dir/metrics.csv``). ``on_iteration`` is called
    after each iteration's checkpoint (a test raises from it to simulate a kill)."""
    from tqdm.auto import tqdm

    if not train_scenes:
        raise ValueError("no training scenes")
    t_call = time.perf_counter()
    os.makedirs(out_dir, exist_ok=True)
    state_path = os.path.join(out_dir, STATE_FILE)
    deterministic = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(True, warn_only=True)
    try:
        torch.manual_seed(params.seed)
        model = SemanticReconNet(config)
        optimizer = torch.optim.SGD(model.parameters(), lr=params.lr, momentum=params.momentum,
                                    weight_decay=params.weight_decay)
        gen = torch.Generator().manual_seed(params.seed)
        identity = _identity(config, params, train_scenes, val_scenes)
        progress, resumed_from = _Progress(), None
        if resume and os.path.exists(state_path):
            progress = _load_state(state_path, identity, model, optimizer, gen)
            resumed_from = (progress.epoch, progress.step)
        n, b = len(train_scenes), max(1, params.batch_scenes)
        model.train()
        while progress.epoch < params.epochs:
            t0 = time.perf_counter() - progress.seconds
            if not progress.order:  # a new epoch: draw its scene order
                perm = torch.randperm(n, generator=gen).tolist()
                progress.order = [perm[i:i + b] for i in range(0, n, b)]
            bar = tqdm(total=len(progress.order), initial=progress.step, leave=False,
                       desc=f"epoch {progress.epoch + 1}/{params.epochs}", unit="it",
                       disable=not params.progress, mininterval=1.0)
            while progress.step < len(progress.order):
                batch = [train_scenes[i] for i in progress.order[progress.step]]
                views = [scene_views(model, s, params.num_views, "random", gen) for s in batch]
                x, targets, v = collate(batch, views)
                logits = model(x, v).feats
                loss = F.cross_entropy(logits, targets, ignore_index=IGNORE_INDEX)
                optimizer.zero_grad(set_to_none=True)
                value = loss.item()
                if np.isfinite(value):  # NaN when every target of the batch is ignored
                    loss.backward()
                    optimizer.step()
                    progress.loss_sum += value
                    progress.loss_count += 1
                progress.confusion += voxel_confusion(logits.detach().argmax(1).numpy(),
                                                      targets.numpy())
                progress.step += 1
                bar.update(1)
                bar.set_postfix(loss=f"{value:.3f}")
                epoch_done = progress.step == len(progress.order)
                if (params.checkpoint_every and not epoch_done
                        and progress.step % params.checkpoint_every == 0):
                    progress.seconds = time.perf_counter() - t0
                    atomic_save(_state(model, optimizer, gen, progress, identity), state_path)
                if on_iteration is not None:
                    on_iteration(progress.epoch, progress.step, value)
            bar.close()
            val_miou, val_macc = _score(evaluate(model, val_scenes, params.num_views)) \
                if val_scenes else (float("nan"), float("nan"))
            train_miou, train_macc = _score(progress.confusion)
            progress.rows.append({
                "epoch": progress.epoch + 1, "iterations": len(progress.order),
                "train_loss": progress.loss_sum / max(progress.loss_count, 1),
                "train_miou": train_miou, "train_macc": train_macc,
                "val_miou": val_miou, "val_macc": val_macc,
                "seconds": round(time.perf_counter() - t0, 3)})
            progress = _Progress(epoch=progress.epoch + 1, rows=progress.rows)
            atomic_save(_state(model, optimizer, gen, progress, identity), state_path)
            _write_metrics(progress.rows, out_dir)
        table = _write_metrics(progress.rows, out_dir)
    finally:
        torch.use_deterministic_algorithms(deterministic)
    model.eval()
    return TrainResult(model, table, state_path, resumed_from, time.perf_counter() - t_call)


__all__ = ["Keyframes", "METRIC_COLUMNS", "SceneSample", "TrainParams", "TrainResult",
           "atomic_save", "collate", "evaluate", "predict", "scene_views",
           "train", "voxel_confusion"]
