"""Ablation of the 2D-3D network on synthetic scenes (paper Tables II / III, reduced for a CPU).

Variants, each trained on the same scenes with the same preset, epochs and inputs, for several
training seeds:

  (a) 3d          the 3D branch alone (``<preset>-3d``: MinkUNet, no SP-Block)
  (b) sp-raw      + SP-Block, tested on the raw masks (the segment step's R_rgb)
  (c) sp-cons     + SP-Block, tested on the consistent masks (the masks step)
  (d) sp-oracle   + SP-Block, tested on the ground-truth 2D labels
  (e) labelfusion the label-fusion baseline: the consistent masks fused onto the mesh (labels step)

(b)-(d) are one trained network per seed, tested three ways; (e) has no training (its spread
over seeds is 0). Training scenes are built as ``semrecon train`` builds them (``conf/train.yaml``:
ground-truth poses, oracle 2D labels); held-out scenes run the same flow with
``segmenter=simulated`` (detector-like failures for the masks to fix) and the network steps
(``flows/network_steps.py``: ``network.checkpoint=<file> network.masks=raw|consistent|oracle``).
Scores: 3D mIoU / mAcc on the held-out scenes' observed ground-truth vertices (the steps'
``gt_confusion``: the GT vertices the frames saw, ScanNet rules; ``gt_confusion_all``, every GT
vertex, is not used), confusions pooled over the held-out scenes; the
table gives mean and standard deviation over training seeds, the per-class table (Table II's
columns) pools the confusions over seeds too.

    .venv/bin/python benchmarks/ablation.py                     # 20 + 10 scenes, 3 seeds
    .venv/bin/python benchmarks/ablation.py --epochs 10 --seeds 0 1 2

Training uses ``conf/train.yaml``'s ``train.augment`` (rotation, scale, colour jitter / drop,
random view count; ``tasks.nn.training.Augment``), in folders ``<preset>-seed<s>-aug``;
``--no-augment`` trains without it (folders ``<preset>-seed<s>``, those of earlier runs).
``--lr-schedule`` (default ``train.lr_schedule``) other than constant adds ``-<schedule><epochs>``
to the folder (such a run is tied to its epoch count). ``--network small-fine`` ablates the
network with the finest-level route of the views (``SPBlockConfig.fine_route``); its 3D variant
``small-fine-3d`` is the same 3D branch as ``small-3d``. ``--network small-fine-pts`` reads the
views at the mesh vertices in that route (``SPBlockConfig.fine_sampling``); with
``--network-3d small-fine-3d --out outputs/ablation-fine`` it reuses that run's 3D variants. ``--test-views`` gives the network more
(or fewer) views per held-out scene than it trained with (label fusion fuses every keyframe).
``--mask-views P`` trains the (b)-(d) network with the simulated segmenter's consistent masks as
its views in a share P of the iterations (``train.mask_views``; folders ``...-mv<P>``); the 3D
variant has no views and keeps its folders.

``--class-balance-3d B`` gives variant (a) its own class weights (the validation rooms favour
0.5 for the 3D branch alone and 0 for the network with views); ``--test-only`` scores the trained
folders in ``--out`` again (other test rooms or view rules) without building the training scenes.

Everything is cached in the store (scenes, network steps) and in ``--out`` (one training folder
per variant and seed, resumed when present), so a rerun only recomputes what changed.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

import numpy as np
import pandas as pd
import torch
from omegaconf import OmegaConf

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from flows.config import ROOT, compose  # noqa: E402
from flows.reconstruct import reconstruct  # noqa: E402
from flows.store import ArtifactStore  # noqa: E402
from flows.train import augment_params, build_samples, scene_config  # noqa: E402
from tasks.metrics import semantic as sm  # noqa: E402
from tasks.nn.checkpoints import save_checkpoint  # noqa: E402
from tasks.nn.network_config import network_config  # noqa: E402
from tasks.nn.augment import NO_AUGMENT  # noqa: E402
from tasks.nn.training import TrainParams, train  # noqa: E402

MASKS = {"sp-raw": "raw", "sp-cons": "consistent", "sp-oracle": "oracle"}
ORDER = ("3d", "sp-raw", "sp-cons", "sp-oracle", "labelfusion")


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--train-seeds", type=int, nargs="+", default=list(range(1000, 1020)))
    p.add_argument("--test-seeds", type=int, nargs="+",
                   default=[*range(2000, 2005), *range(3000, 3005)])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="training seeds")
    p.add_argument("--network", default="small", help="preset (the 3D variant uses <preset>-3d)")
    p.add_argument("--network-3d", default=None,
                   help="preset of variant (a) (default <preset>-3d; e.g. small-fine-3d for "
                        "small-fine-pts: the same 3D branch, so its trained folders are reused)")
    p.add_argument("--epochs", type=int, default=60)
    p.add_argument("--num-views", type=int, default=5)
    p.add_argument("--test-views", type=int, default=None,
                   help="views per held-out scene for the network (default: --num-views); label "
                        "fusion always fuses every keyframe")
    p.add_argument("--overrides", nargs="*", default=[], help="extra config overrides for every scene")
    p.add_argument("--lr-schedule", default=None, help="constant | poly | cosine (default: "
                   "conf/train.yaml's train.lr_schedule)")
    p.add_argument("--class-balance", type=float, default=None,
                   help="cross-entropy class weights frequency^-b (default: conf/train.yaml's "
                        "train.class_balance); other than 0 adds -cb<b> to the folder")
    p.add_argument("--class-balance-3d", type=float, default=None,
                   help="class weights of variant (a) alone (default: --class-balance); the "
                        "validation rooms favour 0.5 for the 3D branch and 0 with views")
    p.add_argument("--mask-views", type=float, default=0.0,
                   help="share of the (b)-(d) network's training iterations with the simulated "
                        "segmenter's consistent masks as views (train.mask_views)")
    p.add_argument("--test-only", action="store_true",
                   help="score the trained folders in --out without building the training scenes "
                        "(a missing model.pt is an error)")
    p.add_argument("--no-augment", action="store_true",
                   help="train without conf/train.yaml's train.augment (the runs before it)")
    p.add_argument("--out", default=os.path.join(ROOT, "outputs", "ablation"))
    return p.parse_args(argv)


def train_variant(cfg, samples, preset: str, seed: int, args) -> str:
    """Train (or resume) one network; returns its checkpoint file."""
    augment = NO_AUGMENT if args.no_augment else augment_params(cfg.train.get("augment"))
    # augmented runs get their own folders: a folder written without augmentation stays resumable
    suffix = "" if augment == NO_AUGMENT else "-aug"
    schedule = args.lr_schedule or str(cfg.train.get("lr_schedule", "constant"))
    if schedule != "constant":
        suffix += f"-{schedule}{args.epochs}"
    balance = (float(cfg.train.get("class_balance", 0.0)) if args.class_balance is None
               else args.class_balance)
    if args.class_balance_3d is not None and not network_config(preset).use_2d:
        balance = args.class_balance_3d
    if balance:
        suffix += f"-cb{balance:g}"
    mask_views = args.mask_views if network_config(preset).use_2d else 0.0
    if mask_views:
        suffix += f"-mv{mask_views:g}"
    folder = os.path.join(args.out, f"{preset}-seed{seed}{suffix}")
    path = os.path.join(folder, "model.pt")
    if samples is None:  # --test-only: score what was trained
        if not os.path.isfile(path):
            raise SystemExit(f"--test-only: {path} is missing; train it first "
                             "(the same command without --test-only)")
        return path
    params = TrainParams(epochs=args.epochs, num_views=args.num_views, seed=seed,
                         lr=float(cfg.train.lr), momentum=float(cfg.train.momentum),
                         weight_decay=float(cfg.train.weight_decay), checkpoint_every=20,
                         progress=False, augment=augment, lr_schedule=schedule,
                         class_balance=balance, mask_views=mask_views)
    t0 = time.perf_counter()
    res = train(network_config(preset), samples, [], params, folder, resume=True)
    save_checkpoint(path, res.model, network_config(preset),
                    {"train_seeds": list(args.train_seeds), "seed": seed, "epochs": args.epochs,
                     "augment": dataclasses.asdict(augment), "lr_schedule": schedule,
                     "class_balance": balance, "mask_views": mask_views})
    print(f"  trained {preset} seed {seed}: final loss {res.metrics['train_loss'].iloc[-1]:.4f} "
          f"({time.perf_counter() - t0:.0f} s)", flush=True)
    return path


def test_run(cfg, seed: int, overrides: dict, out: str):
    """The (cached) flow run of test scene ``seed`` with ``overrides`` and its artifacts:
    (the scene's config, {step: opened artifact})."""
    scene = scene_config(cfg, seed)
    for k, v in overrides.items():
        OmegaConf.update(scene, k, v)
    run = reconstruct(scene, os.path.join(out, "scenes", f"seed{seed}"))
    store = ArtifactStore(cfg.paths.store)
    return scene, {step: store.open(o.ref) for step, o in run.outcomes.items()}


def test_confusion(cfg, seed: int, overrides: dict, step: str, out: str) -> np.ndarray:
    """The ground-truth-vertex confusion of ``step`` (net_score / labels) on test scene ``seed``."""
    return test_run(cfg, seed, overrides, out)[1][step]["gt_confusion"][:]


def main(argv=None) -> None:
    args = parse_args(argv)
    torch.set_num_threads(1)  # shared cores: one thread is faster than two contending ones
    t_start = time.perf_counter()
    cfg = compose([*args.overrides, "runner.progress=false"], config_name="train")
    test_cfg = compose([*args.overrides, "runner.progress=false", "segmenter=simulated"],
                       config_name="train")
    if not args.test_only:
        print(f"building {len(args.train_seeds)} training scenes ...", flush=True)
    # one set of samples for both presets: "-3d" has the same voxel size and ignores the views
    with_masks = args.mask_views > 0  # the masks of train.mask_segmenter (simulated)
    samples = None if args.test_only else build_samples(
        cfg, args.train_seeds, network_config(args.network), os.path.join(args.out, "train_scenes"),
        with_masks=with_masks)
    pooled: dict[str, dict[int, np.ndarray]] = {v: {} for v in ORDER}
    test_views = args.num_views if args.test_views is None else args.test_views
    for seed in args.seeds:
        ckpt_3d = train_variant(cfg, samples, args.network_3d or f"{args.network}-3d", seed, args)
        ckpt_2d = train_variant(cfg, samples, args.network, seed, args)
        print(f"  testing seed {seed} on {len(args.test_seeds)} held-out scenes ...", flush=True)
        for variant in ORDER[:4]:
            ckpt = ckpt_3d if variant == "3d" else ckpt_2d
            masks = MASKS.get(variant, "consistent")
            pooled[variant][seed] = sum(
                test_confusion(test_cfg, s, {"network.checkpoint": ckpt, "network.masks": masks,
                                             "network.num_views": test_views},
                               "net_score", args.out) for s in args.test_seeds)
    lf = sum(test_confusion(test_cfg, s, {}, "labels", args.out) for s in args.test_seeds)
    pooled["labelfusion"] = {seed: lf for seed in args.seeds}

    rows = []
    for variant in ORDER:
        mi = np.array([sm.miou(c) for c in pooled[variant].values()])
        ma = np.array([sm.macc(c) for c in pooled[variant].values()])
        rows.append({"variant": variant, "seeds": len(mi),
                     "miou_mean": mi.mean(), "miou_std": mi.std(ddof=1) if len(mi) > 1 else 0.0,
                     "macc_mean": ma.mean(), "macc_std": ma.std(ddof=1) if len(ma) > 1 else 0.0,
                     "miou_per_seed": " ".join(f"{x:.4f}" for x in mi)})
    table = pd.DataFrame(rows)
    per_class = sm.per_class_table({v: sum(pooled[v].values()) for v in ORDER}, with_mean=True)
    os.makedirs(args.out, exist_ok=True)
    table.to_csv(os.path.join(args.out, "ablation.csv"), index=False)
    per_class.to_csv(os.path.join(args.out, "ablation_per_class_iou.csv"))
    print(f"\n{len(args.train_seeds)} training scenes (seeds {args.train_seeds[0]}..), "
          f"{len(args.test_seeds)} held-out (seeds {args.test_seeds[0]}..), preset {args.network}, "
          f"{args.epochs} epochs, {args.num_views} views ({test_views} when testing), "
          f"training seeds {args.seeds}" + (f", mask views {args.mask_views:g}" if args.mask_views else ""))
    print(table.to_string(index=False, float_format=lambda x: f"{x:.4f}"))
    print("\nper-class IoU % (Table II layout; confusions pooled over held-out scenes and seeds)")
    print(per_class.to_string())
    print(f"\nwritten: {args.out}/ablation.csv, {args.out}/ablation_per_class_iou.csv "
          f"({time.perf_counter() - t_start:.0f} s)")


if __name__ == "__main__":
    main()
