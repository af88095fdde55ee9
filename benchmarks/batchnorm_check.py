"""Is BatchNorm's running statistics what a trained network loses between training and test?

Trained with one scene per iteration (``train.batch_scenes=1``), each BatchNorm layer normalises
by that one scene's statistics in training and by the running averages (momentum 0.1: mostly the
last ~10 augmented scenes) at test. This benchmark scores checkpoints three ways on the given
scenes (voxel mIoU / accuracy, pooled; views as at evaluation, ``spread``):

  running      eval mode, as ``semrecon run`` and ``tasks.nn.training.evaluate`` score;
  per-scene    each BatchNorm normalises by the scene's own statistics (train-mode BatchNorm with
               the running averages left untouched), the way training saw every scene;
  precise      the running averages recomputed with the final weights over the training scenes
               (a cumulative average of per-scene statistics, no augmentation: "precise BN"),
               then eval mode.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/batchnorm_check.py CHECKPOINT [...] \\
        --train-seeds 1000 ... 1019 --seeds 4000 4001 4002 [--views 5]

Scenes are built (or read back) as ``semrecon train`` builds them. Validation seeds, never the
ablation's test seeds, when a recipe is chosen from it.
"""

from __future__ import annotations

import argparse
import copy
import os
import sys
import tempfile

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from flows.config import compose  # noqa: E402
from flows.train import build_samples  # noqa: E402
from tasks.metrics import semantic as sm  # noqa: E402
from tasks.nn.checkpoints import load_model  # noqa: E402
from tasks.nn.training import collate, evaluate, scene_views, surface_of, voxel_confusion  # noqa: E402


def _norms(model):
    return [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]


@torch.no_grad()
def per_scene(model, samples, views: int) -> np.ndarray:
    """Confusion with every BatchNorm on the scene's own statistics (running averages unchanged)."""
    model = copy.deepcopy(model).eval()
    for m in _norms(model):
        m.train()
        m.momentum = 0.0  # batch statistics used, running averages kept as they are
    total = 0
    for s in samples:
        x, _, v = collate([s], [scene_views(model, s, views, "spread")])
        total = total + voxel_confusion(model(x, v, surface=surface_of([s], model)).feats.argmax(1).numpy(), s.targets)
    return total


@torch.no_grad()
def precise(model, train_samples, views: int):
    """A copy of ``model`` whose running averages are the mean of the training scenes' statistics."""
    model = copy.deepcopy(model).eval()
    for m in _norms(model):
        m.reset_running_stats()
        m.train()
        m.momentum = None  # cumulative average over the forwards below
    for s in train_samples:
        x, _, v = collate([s], [scene_views(model, s, views, "spread")])
        model(x, v, surface=surface_of([s], model))
    return model.eval()


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoints", nargs="+")
    p.add_argument("--train-seeds", type=int, nargs="+", default=list(range(1000, 1020)))
    p.add_argument("--seeds", type=int, nargs="+", default=[4000, 4001, 4002])
    p.add_argument("--views", type=int, default=5)
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    cfg = compose(["runner.progress=false"], config_name="train")
    first, _ = load_model(a.checkpoints[0])
    out = tempfile.mkdtemp(prefix="bn-check-")
    train = build_samples(cfg, a.train_seeds, first.config, out)
    test = build_samples(cfg, a.seeds, first.config, out)
    print(f"{len(train)} training scenes ({a.train_seeds[0]}..), scored on seeds {a.seeds}, {a.views} views")
    print("| checkpoint | running: mIoU / acc | per-scene: mIoU / acc | precise: mIoU / acc | training scenes, running / per-scene mIoU |")
    print("|---|---|---|---|---|")
    for path in a.checkpoints:
        model, _ = load_model(path)
        model.eval()
        rows = [evaluate(model, test, a.views), per_scene(model, test, a.views),
                evaluate(precise(model, train, a.views), test, a.views)]
        fit = (sm.miou(evaluate(model, train, a.views)), sm.miou(per_scene(model, train, a.views)))
        cells = " | ".join(f"{sm.miou(c):.3f} / {np.trace(c[:, :20]) / max(c.sum(), 1):.3f}" for c in rows)
        print(f"| {path} | {cells} | {fit[0]:.3f} / {fit[1]:.3f} |", flush=True)


if __name__ == "__main__":
    main()
