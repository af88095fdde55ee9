"""How much the 2D branch of a trained ``SemanticReconNet`` uses its views, per held-out scene.

For each scene (built as ``semrecon train`` builds it: ``conf/train.yaml``, ground-truth poses,
views = the frames' ground-truth label maps with probability 1) and ``--num-views`` spread
keyframes (as validation in ``tasks.nn.training``), on the voxels with a target:

* ``seen``: share of those voxels in some view's B_k (the SP-Block's visibility tests: in
  front, inside the image, on a segmented pixel, depth test);
* ``oracle``: accuracy of the pixel lookup, i.e. the NYU40 label (as a ScanNet-20 train id) of the
  pixel the voxel's centre projects to in the first view that sees it, on the seen voxels only:
  what the views alone give without any learning;
* per checkpoint: the network's voxel accuracy with the views, without any view (the 3D branch
  with zero extras), and the share of voxels where the two predictions agree, plus mIoU with
  views (``tasks.metrics.semantic`` rules).

    .venv/bin/python benchmarks/network_views.py checkpoints/synthetic_small.pt other.pt \
        --seeds 2000 2001 2002 2003 2004 [--untrained small-fine]

``--untrained PRESET`` adds a freshly initialised network of that preset (torch seed 0): with
``small-fine`` (``fine_init``) that is the pixel lookup the training starts from.

Scenes are read back from the store (``reconstruct`` with ``network.checkpoint=null`` and
``segmenter.backend=none``: only the frames, poses and TSDF the samples need). One torch thread.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from flows.config import ROOT, compose  # noqa: E402
from flows.train import build_samples  # noqa: E402
from tasks.metrics import semantic as sm  # noqa: E402
from tasks.nn.checkpoints import load_model  # noqa: E402
from tasks.nn.network_config import network_config  # noqa: E402
from tasks.nn.scene_inputs import nyu40_to_train_ids  # noqa: E402
from tasks.nn.sp_block import SemanticReconNet, project_to_view, voxel_centres  # noqa: E402
from tasks.nn.training import collate, scene_views, voxel_confusion  # noqa: E402


def pixel_lookup(sample, views, config) -> tuple[np.ndarray, np.ndarray]:
    """Per voxel: seen by some view (bool), and the train id of its pixel in the first such view."""
    sp = config.sp_block
    coords = torch.as_tensor(sample.voxels.coords)
    centres = voxel_centres(coords, 1, sp.voxel_size, sp.origin)
    seen = torch.zeros(len(coords), dtype=torch.bool)
    lab = torch.zeros(len(coords), dtype=torch.long)
    K = views.intrinsics.double()
    for k in range(len(views)):
        depth = None if views.depth is None else views.depth[k]
        idx, cam = project_to_view(centres, views.poses[k], K[k], views.labels[k], depth,
                                   sp.depth_tolerance * sp.voxel_size, sp.min_depth)
        z = cam[:, 2]
        u = (K[k, 0, 0] * cam[:, 0] / z + K[k, 0, 2]).round().long()
        v = (K[k, 1, 1] * cam[:, 1] / z + K[k, 1, 2]).round().long()
        new = ~seen[idx]
        lab[idx[new]] = views.labels[k][v, u][new].long()
        seen[idx] = True
    return seen.numpy(), nyu40_to_train_ids(lab.numpy())


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoints", nargs="*", help="tasks/nn/checkpoints.py files")
    p.add_argument("--untrained", nargs="*", default=[], help="presets to add, freshly initialised")
    p.add_argument("--seeds", type=int, nargs="+", default=[2000, 2001, 2002, 2003, 2004])
    p.add_argument("--num-views", type=int, default=5)
    p.add_argument("--network", default="small", help="preset the scenes are voxelised for")
    p.add_argument("--out", default=os.path.join(ROOT, "outputs", "network_views"))
    p.add_argument("--override", action="append", default=[], dest="overrides",
                   help="a conf/train.yaml override (repeatable), e.g. dataset.num_frames=100")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    cfg = compose([*args.overrides, "runner.progress=false", "network.checkpoint=null",
                   "segmenter.backend=none"], config_name="train")
    net = network_config(args.network)
    t0 = time.perf_counter()
    samples = build_samples(cfg, args.seeds, net, args.out)
    print(f"scenes read in {time.perf_counter() - t0:.1f} s")
    names = [os.path.basename(c) for c in args.checkpoints]
    if len(set(names)) < len(names):  # e.g. several runs' model.pt: name them by their folder
        names = [os.path.join(os.path.basename(os.path.dirname(os.path.abspath(c))), n)
                 for c, n in zip(args.checkpoints, names)]
    models = [(n, load_model(c)[0]) for n, c in zip(names, args.checkpoints)]
    for preset in args.untrained:
        torch.manual_seed(0)
        models.append((f"untrained:{preset}", SemanticReconNet(network_config(preset)).eval()))
    rows, pooled = [], {name: np.zeros((20, 21), np.int64) for name, _ in models}
    for seed, s in zip(args.seeds, samples):
        t = np.asarray(s.targets)
        valid = t >= 0
        row = {"seed": seed, "voxels": len(t), "targeted": int(valid.sum())}
        for name, model in models:
            if model.config.sp_block.voxel_size != net.sp_block.voxel_size:
                raise ValueError(f"{name}: voxel size differs from the {args.network} preset")
            views = scene_views(model, s, args.num_views, "spread")
            if "seen" not in row and views is not None:
                seen, lookup = pixel_lookup(s, views, model.config)
                m = seen & valid
                row["seen"] = m.sum() / max(valid.sum(), 1)
                row["oracle"] = float((lookup[m] == t[m]).mean()) if m.any() else float("nan")
            model.eval()
            with torch.no_grad():
                x, _, v = collate([s], [views])
                a = model(x, v).feats.argmax(1).numpy()
                x2, _, _ = collate([s], [None])
                b = model(x2, None).feats.argmax(1).numpy()
            conf = voxel_confusion(a, t)
            pooled[name] += conf
            row[f"{name}:views"] = float((a[valid] == t[valid]).mean())
            row[f"{name}:no_views"] = float((b[valid] == t[valid]).mean())
            row[f"{name}:agree"] = float((a == b).mean())
            row[f"{name}:miou"] = sm.miou(conf)
        rows.append(row)
    import pandas as pd

    table = pd.DataFrame(rows)
    mean = table.drop(columns=["seed"]).mean(numeric_only=True)
    with pd.option_context("display.width", 200, "display.max_columns", 50,
                           "display.float_format", "{:.3f}".format):
        print(table.to_string(index=False))
        print("mean over scenes:")
        print(mean.to_string())
    for name in pooled:
        print(f"{name}: pooled voxel mIoU {sm.miou(pooled[name]):.4f}, "
              f"mAcc {sm.macc(pooled[name]):.4f} (with {args.num_views} spread views)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
