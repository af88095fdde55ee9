"""Where the network's finest-level route should read the views: voxel centres or surface points.

On the ablation's held-out synthetic scenes (the same cached flow as ``benchmarks/ablation.py``:
``conf/train.yaml`` scenes, ``segmenter=simulated``), a pixel lookup over every keyframe's masks
(label fusion's vote, ``tasks.segmentation.label_fusion.fuse_labels``: nearest pixel, depth test, one vote per
view) is scored on the ground-truth vertices (ScanNet rules, unreconstructed vertices count as
errors) three ways:

  vertex        at each TSDF mesh vertex: the label-fusion baseline, variant (e)
  voxel-centre  at the centre of each voxel, copied to its vertices: what the route reads with
                ``SPBlockConfig.fine_sampling="centre"``
  voxel-points  at the vertices, then the majority of a voxel's vertex labels copied to all of
                them: what the route reads with ``fine_sampling="points"``

These need no network: they measure the input a network starts from (``fine_init``).
``--checkpoints`` adds networks run through the flow's network steps on the same scenes and masks
(``--views`` spread keyframes), ``--untrained PRESET`` a freshly initialised one (torch seed 0,
the route's classifier weights at ``fine_init``); the per-class table (Table II layout) shows
where a network departs from the lookup.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/fine_lookup.py [--masks consistent|oracle] \
        [--checkpoints outputs/ablation-fine/small-fine-pts-seed0-aug/model.pt] [--untrained small-fine-pts]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile

import numpy as np
from omegaconf import OmegaConf

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from flows.config import ROOT, compose  # noqa: E402
from flows.reconstruct import reconstruct  # noqa: E402
from flows.artifacts import read_camera  # noqa: E402
from flows.store import ArtifactStore  # noqa: E402
from flows.train import scene_config  # noqa: E402
from tasks.segmentation import label_fusion  # noqa: E402
from tasks.metrics import semantic as sm
from tasks.nn.scene_inputs import voxelize_points  # noqa: E402

WAYS = ("vertex", "voxel-centre", "voxel-points")


def voxel_majority(labels: np.ndarray, point_to_voxel: np.ndarray, num_voxels: int) -> np.ndarray:
    """Per point: the most frequent non-zero label among the points of its voxel (0 if none)."""
    votes = np.zeros((num_voxels, 41), np.int64)
    np.add.at(votes, (point_to_voxel, labels.astype(np.int64)), 1)
    votes[:, 0] = 0  # unlabelled points do not vote
    best = np.where(votes.sum(axis=1) > 0, votes.argmax(axis=1), 0)
    return best[point_to_voxel]


def scene_confusions(store, run, masks: str, voxel_size: float) -> dict[str, np.ndarray]:
    group = lambda step: store.open(run.outcomes[step].ref)  # noqa: E731
    fr, po, ts, ms = group("frames"), group("poses"), group("tsdf"), group("masks")
    poses, keys, verts = po["poses"][:], ms["keyframes"][:], ts["vertices"][:]
    camera = read_camera(fr)

    def keyframes():
        for k, i in enumerate(keys):
            labels = ms["labels"][k] if masks == "consistent" else fr["labels"][i]
            yield labels, None, None, fr["depth"][i], poses[i]

    def confusion(labels):
        return label_fusion.score_on_ground_truth(verts, labels, poses, fr["gt_poses"][:], fr["gt_vertices"][:],
                                                  fr["gt_vertex_labels"][:], 0.05).confusion

    vox = voxelize_points(verts, ts["colors"][:], voxel_size)
    centres = vox.origin + (vox.coords[:, 1:] + 0.5) * voxel_size
    at_vertices = label_fusion.fuse_labels(verts, keyframes(), camera).labels
    at_centres = label_fusion.fuse_labels(centres, keyframes(), camera).labels
    return {"vertex": confusion(at_vertices),
            "voxel-centre": confusion(at_centres[vox.point_to_voxel]),
            "voxel-points": confusion(voxel_majority(at_vertices, vox.point_to_voxel, len(vox)))}


def untrained_checkpoint(preset: str) -> str:
    """A checkpoint file of ``preset`` with fresh weights (torch seed 0), in a temporary folder."""
    import torch

    from tasks.nn.checkpoints import save_checkpoint
    from tasks.nn.sp_block import SemanticReconNet

    torch.manual_seed(0)
    path = os.path.join(tempfile.mkdtemp(prefix="fine_lookup_"), f"untrained_{preset}.pt")
    return str(save_checkpoint(path, SemanticReconNet(preset), preset, {"untrained": True}))


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--test-seeds", type=int, nargs="+", default=list(range(2000, 2005)))
    p.add_argument("--masks", choices=("consistent", "oracle"), default="consistent")
    p.add_argument("--voxel-size", type=float, default=0.05)
    p.add_argument("--out", default=os.path.join(ROOT, "outputs", "ablation-fine"),
                   help="folder of the ablation's scene runs (shared cache)")
    p.add_argument("--checkpoints", nargs="*", default=[], help="networks to score beside the lookups")
    p.add_argument("--untrained", default=None, help="also score this preset with fresh weights")
    p.add_argument("--views", type=int, default=10, help="spread keyframes for the networks")
    args = p.parse_args(argv)
    networks = {os.path.relpath(c, ROOT): c for c in args.checkpoints}
    if args.untrained:
        networks[f"untrained {args.untrained}"] = untrained_checkpoint(args.untrained)
    cfg = compose(["runner.progress=false", "segmenter=simulated", "network.checkpoint=null"],
                  config_name="train")
    store = ArtifactStore(cfg.paths.store)
    rows = (*WAYS, *networks)
    pooled = {r: 0 for r in rows}
    for seed in args.test_seeds:
        scene = scene_config(cfg, seed)
        OmegaConf.update(scene, "network.checkpoint", None)
        folder = os.path.join(args.out, "scenes", f"seed{seed}")
        conf = scene_confusions(store, reconstruct(scene, folder), args.masks, args.voxel_size)
        for name, path in networks.items():
            for key, value in {"network.checkpoint": path, "network.num_views": args.views,
                               "network.masks": args.masks}.items():
                OmegaConf.update(scene, key, value)
            run = reconstruct(scene, folder)
            conf[name] = store.open(run.outcomes["net_score"].ref)["gt_confusion"][:]
        pooled = {r: pooled[r] + conf[r] for r in rows}
        print(f"scene {seed}: " + "  ".join(f"{r} {sm.miou(conf[r]):.4f}" for r in rows), flush=True)
    print(f"\n{len(args.test_seeds)} held-out scenes, {args.masks} masks, {args.voxel_size * 100:g} cm voxels"
          f"{f', {args.views} views for the networks' if networks else ''}; 3D mIoU / mAcc on the GT "
          "vertices, confusions pooled")
    for r in rows:
        print(f"  {r:13s} mIoU {sm.miou(pooled[r]):.4f}  mAcc {sm.macc(pooled[r]):.4f}")
    print("\nper-class IoU %")
    print(sm.per_class_table(pooled, with_mean=True).to_string())


if __name__ == "__main__":
    main()
