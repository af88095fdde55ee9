"""Sanity checks of the 3D branch's training (issue 14): can it fit what it is trained on?

One run prints, for synthetic training scenes built as ``semrecon train`` builds them (the cached
flow, ``conf/train.yaml``):

1. label check: the voxel targets (nearest ground-truth vertex within ``train.target_distance_m``,
   majority per voxel) against the labels that the keyframes' rendered ground-truth 2D label maps
   fuse onto the same mesh vertices (``tasks.segmentation.label_fusion.fuse_labels``), share of voxels agreeing;
2. reach check: the network's logits come back on exactly the input voxels (same rows, same
   coordinates), so every voxel can be fitted;
3. lr range test (``--lr-range``): one SGD step per learning rate, lr growing geometrically, loss
   printed per step (the usual pick: a decade below where the loss turns up);
4. fit: ``tasks.nn.training.train`` (the real loop: SGD, momentum 0.9, weight decay 1e-4) on
   ``--scenes`` scenes for ``--iterations`` iterations (one epoch = one pass over the scenes),
   then eval-mode voxel accuracy / mIoU on those same scenes, per variant: the recipe of the
   shipped network (constant lr 0.01, rotation + scale augmentation, no class weights) beside
   the variants named by ``--variants``.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/overfit.py                 # 1 scene, 300 its
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/overfit.py --scenes 20 --iterations 200 \\
        --variants recipe no-aug balanced lr0.05 balanced-lr0.05 --no-label-check
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/overfit.py --scenes 20 --iterations 200 \\
        --network small-3d small-const-3d --val-seeds 4000 4001 4002 --no-label-check

``--network`` takes several presets of one voxel size (the scenes are built once); ``--val-seeds``
adds eval-mode voxel mIoU and per-class IoU on those scenes (never the ablation's test seeds when
selecting a recipe).

A single scene reaching >= 0.95 voxel accuracy (``PASS``) means the network, the sparse U-Net's
down/up-sampling and the targets are sound; a many-scene fit far below it is a budget / class
balance / capacity matter (see the printed per-class IoU).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import tempfile
import time

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from tasks.metrics import semantic as sm  # noqa: E402
from tasks.segmentation.labels import SCANNET20_IDS  # noqa: E402
from tasks.nn.network_config import network_config  # noqa: E402
from tasks.nn.scene_inputs import nyu40_to_train_ids, voxel_targets  # noqa: E402
from tasks.nn.sp_block import SemanticReconNet  # noqa: E402
from tasks.nn.augment import NO_AUGMENT  # noqa: E402
from tasks.nn.training import Augment, TrainParams, collate, evaluate, train  # noqa: E402

SHORT = dict(zip(range(len(SCANNET20_IDS)), sm.SCANNET20_SHORT))
EPOCH_ITERATIONS = 25
RECIPE_AUG = Augment(rotate=True, scale=0.1)  # conf/train.yaml's train.augment
# name -> (lr, augment, class_balance)
VARIANTS = {
    "recipe": (0.01, RECIPE_AUG, 0.0),
    "no-aug": (0.01, NO_AUGMENT, 0.0),
    "balanced": (0.01, RECIPE_AUG, 0.5),
    "lr0.05": (0.05, RECIPE_AUG, 0.0),
    "balanced-lr0.05": (0.05, RECIPE_AUG, 0.5),
    "no-aug-balanced-lr0.05": (0.05, NO_AUGMENT, 0.5),
}


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--network", nargs="+", default=["small-3d"],
                   help="presets of one voxel size (a -3d one: the 3D branch alone)")
    p.add_argument("--val-seeds", type=int, nargs="*", default=[],
                   help="held-out scenes scored after each fit (eval mode, voxel targets)")
    p.add_argument("--first-seed", type=int, default=1000, help="scenes first-seed ..")
    p.add_argument("--scenes", type=int, default=1)
    p.add_argument("--iterations", type=int, default=300)
    p.add_argument("--variants", nargs="+", default=["recipe"], choices=sorted(VARIANTS))
    p.add_argument("--lr-range", action="store_true", help="run the lr range test too")
    p.add_argument("--no-label-check", action="store_true")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threshold", type=float, default=0.95)
    return p.parse_args(argv)


def build(seeds, network):
    from flows.config import compose
    from flows.train import build_samples

    cfg = compose(["runner.progress=false"], config_name="train")
    return build_samples(cfg, seeds, network, tempfile.mkdtemp(prefix="overfit-"))


def label_agreement(sample) -> tuple[float, int]:
    """Share of voxels whose target equals the majority of its vertices' labels fused from the
    keyframes' ground-truth label maps (voxels both labelled), and that voxel count."""
    from tasks.segmentation.label_fusion import fuse_labels

    pts = sample.points[0]
    k = sample.keyframes
    fused = fuse_labels(pts, [(k.labels[i], None, None, k.depth[i], k.poses[i])
                              for i in range(len(k))], k.camera)
    rendered = voxel_targets(sample.voxels, nyu40_to_train_ids(fused.labels))
    ok = (rendered >= 0) & (sample.targets >= 0)
    return float((rendered[ok] == sample.targets[ok]).mean()), int(ok.sum())


def reach_check(network, sample) -> bool:
    """Logits on exactly the input voxels (rows and coordinates)."""
    torch.manual_seed(0)
    model = SemanticReconNet(network).eval()
    x, _, _ = collate([sample], [None])
    with torch.no_grad():
        out = model(x, None)
    return out.feats.shape[0] == len(sample.voxels) and torch.equal(out.coords, x.coords)


def lr_range(network, samples, lo=1e-4, hi=1.0, steps=24) -> list[tuple[float, float]]:
    torch.manual_seed(0)
    model = SemanticReconNet(network).train()
    opt = torch.optim.SGD(model.parameters(), lr=lo, momentum=0.9, weight_decay=1e-4)
    rows = []
    for i, lr in enumerate(np.geomspace(lo, hi, steps)):
        for g in opt.param_groups:
            g["lr"] = float(lr)
        x, t, _ = collate([samples[i % len(samples)]], [None])
        loss = F.cross_entropy(model(x, None).feats, t, ignore_index=-100)
        opt.zero_grad()
        loss.backward()
        opt.step()
        rows.append((float(lr), float(loss.item())))
        if not np.isfinite(loss.item()):
            break
    return rows


def fit(network, samples, iterations: int, lr: float, aug: Augment, balance: float, seed: int):
    # an epoch of at least EPOCH_ITERATIONS iterations (a few scenes repeated): the per-epoch
    # checkpoint, table and plot then cost little beside the iterations
    repeat = max(1, -(-EPOCH_ITERATIONS // len(samples)))
    epochs = max(1, round(iterations / (repeat * len(samples))))
    samples = list(samples) * repeat
    params = TrainParams(epochs=epochs, lr=lr, seed=seed, progress=False, augment=aug,
                         class_balance=balance)
    with tempfile.TemporaryDirectory(prefix="overfit-train-") as out:
        result = train(network, samples, [], params, out, resume=False)
        table = result.metrics
    conf = evaluate(result.model, samples[:len(samples) // repeat], 0)
    return table, conf, result.seconds, result.model


def per_class_line(conf, counts) -> str:
    iou = sm.iou_per_class(conf)
    return ", ".join(f"{SHORT[i]} {v:.2f}" for i, v in enumerate(iou) if counts[i])


def main(argv=None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(1)
    networks = [network_config(n) for n in args.network]
    if len({n.sp_block.voxel_size for n in networks}) != 1:
        raise SystemExit("--network: presets of one voxel size (the scenes are built once)")
    seeds = list(range(args.first_seed, args.first_seed + args.scenes))
    t0 = time.perf_counter()
    samples = build(seeds, networks[0])
    print(f"{len(samples)} scene(s) {seeds[0]}..{seeds[-1]}: "
          f"{sum(len(s.voxels) for s in samples)} voxels ({time.perf_counter() - t0:.1f} s)")
    t0 = time.perf_counter()
    val = build(args.val_seeds, networks[0]) if args.val_seeds else []
    if val:
        print(f"val: {len(val)} scene(s) {args.val_seeds}: {sum(len(s.voxels) for s in val)} voxels "
              f"({time.perf_counter() - t0:.1f} s)")
    counts = np.bincount(np.concatenate([s.targets[s.targets >= 0] for s in samples]),
                         minlength=20)
    print("voxel targets per class:", {SHORT[i]: int(c) for i, c in enumerate(counts) if c})
    if not args.no_label_check:
        agree = [label_agreement(s) for s in samples]
        share = sum(a * n for a, n in agree) / max(sum(n for _, n in agree), 1)
        print(f"label check: {share:.4f} of {sum(n for _, n in agree)} voxels agree with the "
              "rendered ground-truth labels fused onto the mesh")
    status = 0
    for name, network in zip(args.network, networks):
        status |= fit_network(name, network, samples, val, counts, args)
    return status


def fit_network(name: str, network, samples, val, counts, args) -> int:
    """The reach check, the lr range test (``--lr-range``) and the fits of one preset."""
    print(f"\n== {name}")
    print(f"reach check: logits on every input voxel: {reach_check(network, samples[0])}")
    if args.lr_range:
        print("lr range test (one SGD step each): lr  loss")
        for lr, loss in lr_range(network, samples):
            print(f"  {lr:9.2e}  {loss:8.4f}")
    print(f"\nfit: {name}, {len(samples)} scene(s), ~{args.iterations} iterations"
          + (f"; val = seeds {args.val_seeds}" if val else ""))
    print("| variant | lr | augment | class_balance | loss first / last epoch | voxel acc | mIoU | "
          "val acc | val mIoU | train s |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    status = 0
    for variant in args.variants:
        lr, aug, bal = VARIANTS[variant]
        table, conf, secs, model = fit(network, samples, args.iterations, lr, aug, bal, args.seed)
        acc, miou = sm.overall_accuracy(conf), sm.miou(conf)
        vconf = evaluate(model, val, 5) if val else None  # 5 spread views (3D alone: none)
        vtext = (f"{sm.overall_accuracy(vconf):.3f} | {sm.miou(vconf):.3f}" if val else "- | -")
        print(f"| {variant} | {lr} | {'rot+scale' if aug.geometric else 'none'} | {bal} | "
              f"{table.train_loss.iloc[0]:.3f} / {table.train_loss.iloc[-1]:.3f} | {acc:.3f} | "
              f"{miou:.3f} | {vtext} | {secs:.0f} |", flush=True)
        print("    train IoU: " + per_class_line(conf, counts))
        if val:
            print("    val IoU: " + per_class_line(vconf, counts), flush=True)
        if len(samples) == 1 and variant == args.variants[0]:
            verdict = "PASS" if acc >= args.threshold else "FAIL"
            print(f"    one-scene overfit: {verdict} (voxel acc {acc:.3f}, threshold "
                  f"{args.threshold})")
            status = 0 if acc >= args.threshold else 1
    return status


if __name__ == "__main__":
    sys.exit(main())
