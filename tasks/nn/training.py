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
checkpoint (``tasks/nn/training_state.py``) and ``metrics.csv`` / ``metrics.png``
(``tasks/nn/training_files.py``) in ``out_dir``. The scenes (``SceneSample``, ``Keyframes``) are
in ``tasks/nn/train_samples.py``, their augmentation in ``tasks/nn/augment.py``; all are
re-exported here.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from tasks.metrics import semantic as semantic_metrics
from tasks.nn.augment import NO_AUGMENT, Augment, augment_sample
from tasks.nn.checkpoints import without_later_defaults
from tasks.nn.network_config import NetworkConfig
from tasks.nn.scene_inputs import (IGNORE_INDEX, NUM_TRAIN_CLASSES, select_views,
                                   train_ids_to_nyu40)
from tasks.nn.sp_block import SemanticReconNet, SurfacePoints, Views
from tasks.nn.sparse import SparseTensor
from tasks.nn.train_samples import Keyframes, SceneSample
from tasks.nn.training_files import (METRIC_COLUMNS, METRICS_FILE, PLOT_FILE,  # noqa: F401
                                     plot_metrics, write_metrics)
from tasks.nn.training_state import Progress, atomic_save, load_training_state, training_state

VERSION = "1"
STATE_FILE = "last.pt"
LR_SCHEDULES = ("constant", "poly", "cosine")


@dataclass(frozen=True)
class TrainParams:
    """``checkpoint_every``: iterations between mid-epoch checkpoints (0: epoch ends only).
    ``batch_scenes``: scenes per iteration (the paper's batch is 12 scenes on 4 GPUs).
    ``augment``: training-time augmentation (``Augment``: its defaults are the recipe; ``NO_AUGMENT``).
    ``lr_schedule``: ``"constant"`` (the paper's fixed lr), ``"poly"`` (``lr (1 - i / T)**0.9``)
    or ``"cosine"`` (``lr (1 + cos(pi i / T)) / 2``), i the iteration, T = epochs x iterations
    per epoch; set before every step from (epoch, step) alone, so a resumed run stays
    bit-identical (and, the schedule depending on it, must keep the epoch count).
    ``class_balance``: cross-entropy class weights ``f_c ** -class_balance`` from the training
    scenes' voxel target frequencies ``f_c`` (0: unweighted, the paper; 0.5: inverse square
    root; 1: inverse frequency), scaled so the voxel-weighted mean weight is 1 (``class_weights``).
    ``mask_views``: the share of a scene's training iterations whose views are a segmenter's masks
    (``SceneSample.mask_keyframes``: the simulated segmenter's consistent masks, with their
    probabilities) instead of ground-truth labels, so that the network meets wrong masks in
    training and learns when not to trust one; drawn per scene and iteration (0: ground truth
    only, the paper).
    Walls and floors are ~75 % of the synthetic rooms' voxels: unweighted, 200 iterations on 20
    rooms fit them and little else (``benchmarks/overfit.py``)."""

    epochs: int = 10
    lr: float = 0.01
    momentum: float = 0.9
    weight_decay: float = 1e-4
    num_views: int = 5
    batch_scenes: int = 1
    seed: int = 0
    checkpoint_every: int = 20  # conf/train.yaml's; not part of a run's identity
    progress: bool = True
    augment: Augment = field(default_factory=lambda: Augment())
    lr_schedule: str = "constant"
    class_balance: float = 0.0
    mask_views: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.mask_views <= 1.0:
            raise ValueError(f"mask_views must be in [0, 1], got {self.mask_views}")
        if self.class_balance < 0:
            raise ValueError(f"class_balance must be >= 0, got {self.class_balance}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"lr_schedule must be one of {LR_SCHEDULES}, got {self.lr_schedule!r}")

    def identity(self) -> dict:
        """What a resumed run must share with the one that wrote the checkpoint (with a constant
        lr epochs may grow: a finished run resumed with more epochs continues)."""
        d = dataclasses.asdict(self)
        for free in ("checkpoint_every", "progress"):
            d.pop(free)
        if self.augment == NO_AUGMENT:  # no augmentation: the identity of the runs before it
            d.pop("augment")
        if self.lr_schedule == "constant":  # the identity of the runs before schedules
            d.pop("lr_schedule")
            d.pop("epochs")
        if not self.class_balance:  # unweighted: the identity of the runs before weights
            d.pop("class_balance")
        if not self.mask_views:  # ground-truth views only: the identity of the runs before masks
            d.pop("mask_views")
        return d

    def lr_at(self, iteration: int, total: int) -> float:
        """The learning rate of 0-based ``iteration`` out of ``total``."""
        f = min(iteration / max(total, 1), 1.0)
        if self.lr_schedule == "poly":
            return self.lr * (1.0 - f) ** 0.9
        if self.lr_schedule == "cosine":
            return self.lr * 0.5 * (1.0 + math.cos(math.pi * f))
        return self.lr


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


def surface_of(samples: Sequence[SceneSample], model: SemanticReconNet | None = None
               ) -> SurfacePoints | None:
    """The kept points of ``samples`` as ``collate``'s batch's surface (rows offset by the voxel
    counts before them); None when a scene kept none (the route then reads voxel centres) or
    when ``model`` does not read surface points (``fine_sampling``)."""
    if model is not None and (model.sp_block is None
                              or model.config.sp_block.fine_sampling != "points"):
        return None
    if not samples or any(s.points is None for s in samples):
        return None
    offsets = np.cumsum([0] + [len(s.voxels) for s in samples[:-1]])
    return SurfacePoints(
        torch.as_tensor(np.concatenate([np.asarray(s.points[0], np.float64) for s in samples])),
        torch.as_tensor(np.concatenate([np.asarray(s.voxels.point_to_voxel, np.int64) + o
                                        for s, o in zip(samples, offsets)])))


def scene_views(model: SemanticReconNet, sample: SceneSample, num_views: int, mode: str,
                generator: torch.Generator | None = None, keyframes: Keyframes | None = None
                ) -> Views | None:
    """The views the network sees for ``sample`` (None for the 3D branch alone), from
    ``keyframes`` (default: the sample's ground-truth label keyframes)."""
    keyframes = sample.keyframes if keyframes is None else keyframes
    if model.sp_block is None or keyframes is None or num_views <= 0:
        return None
    index = select_views(len(keyframes), num_views, mode, generator)
    return keyframes.views(index, model.config) if len(index) else None


def training_views(model: SemanticReconNet, sample: SceneSample, params: "TrainParams",
                   gen: torch.Generator) -> Views | None:
    """A training iteration's views of ``sample``: ``num_views`` random keyframes, or a uniform
    count in 1..num_views (``augment.random_view_count``); the segmenter's masks instead of the
    labels in a ``mask_views`` share of the iterations. Nothing is drawn for an option that is
    off, so the runs from before an option keep their random streams."""
    if model.sp_block is None or sample.keyframes is None:
        return None
    keyframes = sample.keyframes
    if params.mask_views > 0 and torch.rand((), generator=gen).item() < params.mask_views:
        keyframes = sample.mask_keyframes
    n = params.num_views
    if params.augment.random_view_count and n > 1:
        n = int(torch.randint(1, n + 1, (1,), generator=gen).item())
    return scene_views(model, sample, n, "random", gen, keyframes)


# -- evaluation -----------------------------------------------------------------------------------
def voxel_confusion(pred_train_ids, target_train_ids) -> np.ndarray:
    """ScanNet-20 confusion (20, 21) of per-voxel predictions against targets (train ids;
    ``IGNORE_INDEX`` targets count nowhere), by ``tasks.metrics.semantic``' rules."""
    return semantic_metrics.confusion_matrix(train_ids_to_nyu40(target_train_ids),
                                             train_ids_to_nyu40(pred_train_ids))


@torch.no_grad()
def predict(model: SemanticReconNet, sample: SceneSample, num_views: int) -> np.ndarray:
    """Train ids (N,) of the scene's voxels, eval mode, ``spread`` views."""
    was_training = model.training
    model.eval()
    try:
        x, _, views = collate([sample], [scene_views(model, sample, num_views, "spread")])
        return model(x, views, surface=surface_of([sample], model)).feats.argmax(1).numpy()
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


# -- checkpoints ---------------------------------------------------------------------------------
def _config_dict(config: NetworkConfig) -> dict:
    return without_later_defaults(dataclasses.asdict(config))


def _identity(config: NetworkConfig, params: TrainParams, train: Sequence[SceneSample],
              val: Sequence[SceneSample]) -> dict:
    return {"network": _config_dict(config), "params": params.identity(),
            "train_scenes": [s.name for s in train], "val_scenes": [s.name for s in val]}


def class_weights(samples: Sequence[SceneSample], power: float) -> torch.Tensor | None:
    """Cross-entropy weights (NUM_TRAIN_CLASSES,) ``f_c ** -power`` of the voxel target
    frequencies ``f_c`` over ``samples`` (0 for absent classes), scaled so that
    ``sum_c f_c w_c = 1``; None for ``power`` 0."""
    if not power:
        return None
    counts = np.zeros(NUM_TRAIN_CLASSES)
    for s in samples:
        t = np.asarray(s.targets)
        counts += np.bincount(t[(t >= 0) & (t < NUM_TRAIN_CLASSES)], minlength=NUM_TRAIN_CLASSES)
    f = counts / max(counts.sum(), 1.0)
    w = np.where(counts > 0, np.maximum(f, 1e-12) ** -float(power), 0.0)
    return torch.as_tensor(w / max((w * f).sum(), 1e-12), dtype=torch.float32)


# -- the loop -------------------------------------------------------------------------------------
IterationCallback = Callable[[int, int, float], None]  # (epoch, iteration in epoch, loss)


def _train_batch(model: SemanticReconNet, optimizer, batch: list, params: TrainParams,
                 config: NetworkConfig, gen: torch.Generator, weight, lr: float,
                 progress: Progress) -> float:
    """One SGD step on ``batch`` (views drawn, then augmented); the loss, also added to
    ``progress`` with the batch's confusion. A NaN loss (every target ignored) takes no step."""
    views = [training_views(model, s, params, gen) for s in batch]
    if params.augment.geometric or params.augment.colour:
        batch, views = map(list, zip(*[augment_sample(s, v, params.augment, config, gen)
                                       for s, v in zip(batch, views)]))
    x, targets, v = collate(batch, views)
    for group in optimizer.param_groups:
        group["lr"] = lr
    logits = model(x, v, surface=surface_of(batch, model)).feats
    loss = F.cross_entropy(logits, targets, weight=weight, ignore_index=IGNORE_INDEX)
    optimizer.zero_grad(set_to_none=True)
    value = loss.item()
    if np.isfinite(value):  # NaN when every target of the batch is ignored
        loss.backward()
        optimizer.step()
        progress.loss_sum += value
        progress.loss_count += 1
    progress.confusion += voxel_confusion(logits.detach().argmax(1).numpy(), targets.numpy())
    return value


def _epoch_row(model: SemanticReconNet, val_scenes: Sequence[SceneSample], params: TrainParams,
               progress: Progress, seconds: float) -> dict:
    """The metrics table's row of the epoch ``progress`` has just finished."""
    val_miou, val_macc = _score(evaluate(model, val_scenes, params.num_views)) \
        if val_scenes else (float("nan"), float("nan"))
    train_miou, train_macc = _score(progress.confusion)
    return {"epoch": progress.epoch + 1, "iterations": len(progress.order),
            "train_loss": progress.loss_sum / max(progress.loss_count, 1),
            "train_miou": train_miou, "train_macc": train_macc,
            "val_miou": val_miou, "val_macc": val_macc, "seconds": round(seconds, 3)}


def train(config: NetworkConfig, train_scenes: Sequence[SceneSample],
          val_scenes: Sequence[SceneSample], params: TrainParams, out_dir: str,
          resume: bool = True, on_iteration: IterationCallback | None = None) -> TrainResult:
    """Train a fresh ``SemanticReconNet(config)`` (or resume ``out_dir/last.pt``) and return it
    with the per-epoch metrics (also in ``out_dir/metrics.csv``). ``on_iteration`` is called
    after each iteration's checkpoint (a test raises from it to simulate a kill)."""
    from tqdm.auto import tqdm

    if not train_scenes:
        raise ValueError("no training scenes")
    if params.mask_views > 0:
        unmasked = [s.name for s in train_scenes if s.mask_keyframes is None]
        if unmasked and config.use_2d:
            raise ValueError(f"mask_views={params.mask_views} needs each training scene's masks "
                             f"(SceneSample.mask_keyframes); none for {', '.join(unmasked[:3])}")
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
        save = (lambda p: atomic_save(  # noqa: E731
            training_state(model, optimizer, gen, p, VERSION, identity), state_path))
        progress, resumed_from = Progress(), None
        if resume and os.path.exists(state_path):
            progress = load_training_state(state_path, VERSION, identity, model, optimizer, gen)
            resumed_from = (progress.epoch, progress.step)
        n, b = len(train_scenes), max(1, params.batch_scenes)
        weight = class_weights(train_scenes, params.class_balance)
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
                lr = params.lr_at(progress.epoch * len(progress.order) + progress.step,
                                  params.epochs * len(progress.order))
                value = _train_batch(model, optimizer, batch, params, config, gen, weight, lr,
                                     progress)
                progress.step += 1
                bar.update(1)
                bar.set_postfix(loss=f"{value:.3f}")
                epoch_done = progress.step == len(progress.order)
                if (params.checkpoint_every and not epoch_done
                        and progress.step % params.checkpoint_every == 0):
                    progress.seconds = time.perf_counter() - t0
                    save(progress)
                if on_iteration is not None:
                    on_iteration(progress.epoch, progress.step, value)
            bar.close()
            progress.rows.append(_epoch_row(model, val_scenes, params, progress,
                                            time.perf_counter() - t0))
            progress = Progress(epoch=progress.epoch + 1, rows=progress.rows)
            save(progress)
            write_metrics(progress.rows, out_dir)
        table = write_metrics(progress.rows, out_dir)
    finally:
        torch.use_deterministic_algorithms(deterministic)
    model.eval()
    return TrainResult(model, table, state_path, resumed_from, time.perf_counter() - t_call)


__all__ = ["Augment", "Keyframes", "LR_SCHEDULES", "METRIC_COLUMNS", "SceneSample", "TrainParams", "TrainResult",
           "atomic_save", "augment_sample", "class_weights", "collate", "evaluate", "plot_metrics", "predict", "scene_views",
           "surface_of", "train", "training_views", "voxel_confusion"]
