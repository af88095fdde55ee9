"""The consistent masks' figures as mean +- sd over many synthetic scenes, per scene beside it.

``benchmarks/masks.py`` pools its scores over 5 scenes; five are too few to decide on (seeds
777-781 and 901-905 gave +7.1 and +15.3 points). This script scores each scene on its own with
the same code (``masks.evaluate``, the simulated segmenter at its default strength, ground-truth
poses, 60 frames at 320x240, keyframes every 5th), then prints per scene and mean +- sd:

* 2D mIoU of raw R_rgb, R*, the online and the final-pass masks, and the final pass's gain;
* the ground-truth consistency and the ground-truth-free agreement (``tasks.metrics.mask_agreement``);
* 3D label-fusion mIoU on the observed GT vertices;
* the scenes below the targets (+10 points, 95 % consistency) with their weakest classes.

The default seeds, 5000-5019, were used for nothing before (the masks' defaults were chosen on
100-104, the network trained on 1000-1019). Run from the repository root:
    .venv/bin/python benchmarks/masks_scenes.py [--seeds 5000 ... 5019] [--csv out.csv]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
from masks import Timer, evaluate, load_scene  # noqa: E402

from tasks.segmentation.segmenter_sim import DEFAULT_STRENGTH  # noqa: E402

METHODS = ("raw", "filtered", "online", "final")
COLUMNS = [("miou", m) for m in METHODS] + [("consistency", "raw"), ("consistency", "final"), ("agreement", "raw"),
                                            ("agreement", "final"), ("miou3d_count", "raw"), ("miou3d_count", "final")]  # fmt: skip


def scene_rows(args) -> list[dict]:
    rows = []
    for seed in args.seeds:
        t0 = time.perf_counter()
        scene = load_scene(seed, args, Timer())
        r = evaluate([scene], DEFAULT_STRENGTH, Timer(), with_3d=True, methods=METHODS)
        row = {"seed": seed, **{f"{k}_{m}": r[m].get(k) for k, m in COLUMNS}}
        row["gain"] = r["final"]["miou"] - r["raw"]["miou"]
        row["seconds"] = time.perf_counter() - t0
        rows.append(row)
        print(f"seed {seed}: " + "  ".join(f"{k}={_pct(v)}" for k, v in row.items() if k not in ("seed", "seconds"))
              + f"  ({row['seconds']:.0f} s)", flush=True)  # fmt: skip
    return rows


def _pct(x) -> str:
    return "-" if x is None or not np.isfinite(x) else f"{100 * x:.1f}"


def summary(rows: list[dict]) -> dict[str, tuple[float, float]]:
    keys = [k for k in rows[0] if k not in ("seed", "seconds")]
    out = {}
    for k in keys:
        v = np.array([r[k] for r in rows if r[k] is not None], float)
        out[k] = (float(v.mean()), float(v.std(ddof=1)) if len(v) > 1 else 0.0)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=list(range(5000, 5020)))
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--fps", type=float, default=6.0)
    ap.add_argument("--every", type=int, default=5)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--csv", default="", help="write the per-scene rows here")
    args = ap.parse_args()
    args.no_3d, args.profile = False, False
    t0 = time.perf_counter()
    rows = scene_rows(args)
    s = summary(rows)
    print(f"\n{len(rows)} scenes (seeds {args.seeds[0]}-{args.seeds[-1]}), strength {DEFAULT_STRENGTH}; mean +- sd over scenes, %:")
    print("| figure | raw R_rgb | R* | online | final pass |")
    print("|---|---|---|---|---|")
    for k, name in (("miou", "2D mIoU"),):
        print(f"| {name} | " + " | ".join(f"{100 * s[f'{k}_{m}'][0]:.1f} +- {100 * s[f'{k}_{m}'][1]:.1f}" for m in METHODS) + " |")
    for k, name in (("consistency", "GT consistency"), ("agreement", "GT-free agreement"), ("miou3d_count", "3D mIoU (label fusion)")):
        cell = {m: f"{100 * s[f'{k}_{m}'][0]:.1f} +- {100 * s[f'{k}_{m}'][1]:.1f}" for m in ("raw", "final")}
        print(f"| {name} | {cell['raw']} | - | - | {cell['final']} |")
    g = s["gain"]
    print(f"final pass - raw: {100 * g[0]:+.1f} +- {100 * g[1]:.1f} points (target +10); "
          f"final consistency {100 * s['consistency_final'][0]:.1f} % (target 95)")
    low = [r for r in rows if r["gain"] < 0.10 or (r["consistency_final"] or 0) < 0.95]
    print("below a target: " + (", ".join(f"{r['seed']} ({100 * r['gain']:+.1f}, {_pct(r['consistency_final'])} %)" for r in low) or "none"))
    if args.csv:
        import pandas as pd

        pd.DataFrame(rows).to_csv(args.csv, index=False)
        print(f"rows -> {args.csv}")
    print(f"total {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
