"""Where the network's few views leave it: the held-out rooms' observed ground-truth vertices split
by whether one of the network's views sees them, with the network (c) and label fusion (e)
scored on each part.

Label fusion votes every keyframe onto the mesh; the network sees ``network.num_views`` of them
(5, the paper's) and labels the voxels no view sees from geometry alone, with the 3D branch. This
prints, per view choice (``network.view_selection``), the share of observed GT vertices in a view
and the mIoU / accuracy of both methods on the part in a view and the part in none, confusions
pooled over rooms (ScanNet rules: a class predicted in a room without it scores 0 there). A GT
vertex is "in a view" when the reconstructed vertex it takes its label from passes label
fusion's depth test in one of the network's views.

``--classes views`` bounds the network's labels to the classes its views show
(``network.classes``). It reads the ablation's cached test runs (``benchmarks/ablation.py`` with
the same ``--out``), so it reruns only what is not in the store.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/view_coverage.py \\
        --checkpoint outputs/ablation-i14-200-cov/small-fine-pts-seed0-aug-cb0.5/model.pt \\
        --out outputs/ablation-i14-200-cov --test-seeds 2000 2001 2002 2003 2004 3000 3001 3002 3003 3004
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import ablation  # noqa: E402
from flows.artifacts import read_camera  # noqa: E402
from tasks.metrics import semantic as sm  # noqa: E402
from tasks.segmentation import label_fusion  # noqa: E402


METHODS = ("(c) network", "(e) label fusion")


def room_parts(cfg, seed: int, overrides: dict, out: str) -> dict:
    """One room's confusions of (c) and (e), split into the observed GT vertices in a view / in none."""
    scene, art = ablation.test_run(cfg, seed, overrides, out)
    fr, poses, vertices = art["frames"], art["poses"]["poses"][:], art["tsdf"]["vertices"][:]
    in_view = np.zeros(len(vertices), bool)
    for i in art["net_inputs"]["view_frames"][:]:
        in_view[label_fusion.visible_pixels(vertices, fr["depth"][int(i)], poses[int(i)], read_camera(fr))[0]] = True
    gt_labels, observed = fr["gt_vertex_labels"][:], art["score"]["gt_vertex_observed"][:]
    network, fusion = art["decode"]["vertex_labels"][:], art["labels"]["vertex_labels"][:]
    # the GT vertex -> reconstructed vertex transfer, as the steps score (the same for both methods)
    near = label_fusion.score_on_ground_truth(vertices, network, poses, fr["gt_poses"][:], fr["gt_vertices"][:], gt_labels,
                                              float(scene.network.transfer_distance_m), observed).nearest  # fmt: skip
    hit = near >= 0
    seen = np.where(hit, in_view[np.maximum(near, 0)], False)
    parts = {("share", "in a view"): np.array([(observed & seen).sum(), observed.sum()])}
    for method, labels in zip(METHODS, (network, fusion)):
        pred = np.where(hit, labels[np.maximum(near, 0)], 0)
        for part, mask in (("in a view", observed & seen), ("in no view", observed & ~seen)):
            parts[(method, part)] = sm.confusion_matrix(gt_labels[mask], pred[mask])
    return parts


def absent_classes(parts: dict, method: str) -> dict:
    """{class: GT vertices} that ``method`` labels as a class without GT vertices in the room."""
    c = parts[(method, "in a view")] + parts[(method, "in no view")]
    gt, predicted = c.sum(axis=1), c[:, :len(sm.SCANNET20_SHORT)].sum(axis=0)
    return {sm.SCANNET20_SHORT[i]: int(predicted[i]) for i in np.flatnonzero((gt == 0) & (predicted > 0))}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", required=True, help="the (b)-(d) network of the ablation")
    p.add_argument("--out", required=True, help="the ablation's --out")
    p.add_argument("--test-seeds", type=int, nargs="+", required=True)
    p.add_argument("--views", type=int, default=5)
    p.add_argument("--selections", nargs="+", default=["spread", "coverage"])
    p.add_argument("--classes", default="all", choices=["all", "views"],
                   help="network.classes: the network's labels from every class, or from those its views show")
    p.add_argument("--per-class", action="store_true",
                   help="also the per-class IoU of each part, and per room the classes each method "
                        "predicts on GT vertices though the room has none of them")
    args = p.parse_args(argv)
    cfg = ablation.compose(["runner.progress=false", "segmenter=simulated"], config_name="train")
    print("| views chosen | observed GT vertices in a view | method | mIoU in a view | acc in a view "
          "| mIoU in no view | acc in no view | mIoU all |\n|---|---|---|---|---|---|---|---|")
    for selection in args.selections:
        overrides = {"network.checkpoint": args.checkpoint, "network.masks": "consistent",
                     "network.num_views": args.views, "network.view_selection": selection,
                     "network.classes": args.classes}
        pooled: dict = {}
        for seed in args.test_seeds:
            parts = room_parts(cfg, seed, overrides, args.out)
            for key, c in parts.items():
                pooled[key] = pooled.get(key, 0) + c
            if args.per_class:
                print(f"room {seed} ({selection}), predicted classes the room lacks (GT vertices): "
                      + "; ".join(f"{m} {absent_classes(parts, m)}" for m in METHODS))
        inside, total = pooled.pop(("share", "in a view"))
        if args.per_class:
            print(sm.per_class_table({f"{m}, {part}": c for (m, part), c in pooled.items()},
                                     with_mean=True).to_string())
        for method in METHODS:
            a, b = pooled[(method, "in a view")], pooled[(method, "in no view")]
            acc = (lambda c: np.trace(c[:, :20]) / max(c.sum(), 1))  # noqa: E731
            print(f"| {selection} {args.views}, classes {args.classes} | {inside / total:.3f} ({inside} of {total}) | {method} | "
                  f"{sm.miou(a):.3f} | {acc(a):.3f} | {sm.miou(b):.3f} | {acc(b):.3f} | {sm.miou(a + b):.3f} |")


if __name__ == "__main__":
    main()
