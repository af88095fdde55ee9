"""What one class's ground-truth vertices are labelled, per held-out room, by the network on
consistent masks (c), on oracle masks (d), and by label fusion (e): where a class's IoU is lost.

It reads the ablation's cached test runs (``benchmarks/ablation.py`` with the same ``--out``), so
it reruns nothing that is in the store. Rooms without the class are skipped.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/class_confusion.py --class bath \\
        --checkpoint outputs/ablation-i14-200-long/small-fine-pts-seed0-aug-cb0.5/model.pt \\
        --out outputs/ablation-i14-200-long \\
        --test-seeds 2000 2001 2002 2003 2004 3000 3001 3002 3003 3004
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import ablation  # noqa: E402
from tasks.metrics import semantic as sm  # noqa: E402

NAMES = list(sm.SCANNET20_SHORT)


def name(i: int) -> str:
    return NAMES[i] if i < len(NAMES) else "unlabelled"


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--class", dest="cls", required=True, choices=NAMES)
    p.add_argument("--checkpoint", required=True, help="the (b)-(d) network of the ablation")
    p.add_argument("--out", required=True, help="the ablation's --out")
    p.add_argument("--test-seeds", type=int, nargs="+", required=True)
    p.add_argument("--views", type=int, default=5)
    p.add_argument("--top", type=int, default=3)
    args = p.parse_args(argv)
    cfg = ablation.compose(["runner.progress=false", "segmenter=simulated"], config_name="train")
    k = NAMES.index(args.cls)
    variants = [("(c) consistent", {"network.masks": "consistent"}, "net_score"),
                ("(d) oracle", {"network.masks": "oracle"}, "net_score"),
                ("(e) label fusion", None, "labels")]
    print(f"| room | {args.cls} GT vertices | variant | labelled as (vertices) |\n|---|---|---|---|")
    for seed in args.test_seeds:
        for label, masks, step in variants:
            overrides = {} if masks is None else {"network.checkpoint": args.checkpoint,
                                                  "network.num_views": args.views, **masks}
            row = ablation.test_confusion(cfg, seed, overrides, step, args.out)[k]
            if row.sum() == 0:
                break
            top = ", ".join(f"{name(i)} {int(row[i])}" for i in np.argsort(-row)[:args.top])
            print(f"| {seed} | {int(row.sum())} | {label} | {top} |")


if __name__ == "__main__":
    main()
