"""Reconstruction and tracking figures of the foundation, printed as one table.

    .venv/bin/python benchmarks/reconstruction.py [--seeds 0 1 2] [--frames 150] [--store /tmp/semrecon-bench]

For each synthetic seed (640x480, 2 cm voxels): exact depth + ground-truth poses, default noise +
ground-truth poses, default noise + the default tracker, without and with loop closure; then the real Augmented ICL-NUIM
livingroom1 frames in ../shared/data (when present) with the default tracker, scored against the
Open3D estimate that ships with them (a peer, not ground truth). Steps are cached in --store, so a
rerun only reprints. Runs without Prefect (runner.orchestrator=none): the same steps and cache.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from flows.config import ROOT, compose  # noqa: E402
from flows.reconstruct import reconstruct  # noqa: E402

LIVINGROOM = os.path.join(ROOT, "..", "shared", "data", "augmented_icl_livingroom1", "clean_211frames")


def run(overrides: list[str], store: str) -> dict:
    cfg = compose([*overrides, f"paths.store={store}", "runner.orchestrator=none", "runner.progress=false"])
    return reconstruct(cfg, tempfile.mkdtemp(prefix="semrecon-bench-")).metrics


def fmt(v, scale=1.0, digits=2):
    return "-" if v is None else f"{v * scale:.{digits}f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--store", default=os.path.join(tempfile.gettempdir(), "semrecon-bench"))
    args = ap.parse_args()
    rows = []
    for seed in args.seeds:
        base = [f"dataset.seed={seed}", f"dataset.num_frames={args.frames}", "tsdf.voxel_size=0.02"]
        for name, extra in (
            ("exact depth, GT poses", ["dataset.noise=false", "tracker=groundtruth"]),
            ("noisy depth, GT poses", ["tracker=groundtruth"]),
            ("noisy depth, tracker", []),
            ("noisy depth, + loop closure", ["tracker.icp.loop_closure.enabled=true"]),
        ):
            m = run(base + extra, args.store)
            rows.append((f"room{seed:04d}", name, m))
    if os.path.isdir(LIVINGROOM):
        ref = os.path.join(LIVINGROOM, "open3d_estimated_trajectory.log")
        m = run(["dataset=redwood", f"dataset.root={LIVINGROOM}", f"scoring.reference_trajectory={ref}"], args.store)
        rows.append(("livingroom1 (211 real frames)", "tracker vs Open3D estimate", m))
        m = run(["dataset=redwood", f"dataset.root={LIVINGROOM}", f"scoring.reference_trajectory={ref}",
                 "tracker.icp.loop_closure.enabled=true"], args.store)
        rows.append(("livingroom1 (211 real frames)", "+ loop closure", m))
    print(f"{'scene':<30} {'setting':<28} {'ATE cm':>7} {'vsRef cm':>8} {'acc cm':>7} {'acc/vox':>7} "
          f"{'compl cm':>8} {'F@5cm':>6} {'lost':>4} {'trk fps':>7} {'tsdf fps':>8} {'both fps':>8}")  # fmt: skip
    for scene, name, m in rows:
        acc = m.get("recon_accuracy_m")
        print(
            f"{scene:<30} {name:<28} {fmt(m.get('ate_rmse_m'), 100):>7} {fmt(m.get('ate_vs_reference_rmse_m'), 100):>8} "
            f"{fmt(acc, 100):>7} {fmt(acc / 0.02 if acc is not None else None):>7} "
            f"{fmt(m.get('recon_completeness_m'), 100):>8} {fmt(m.get('recon_fscore'), 1, 3):>6} "
            f"{m['tracking_lost_frames']:>4} {fmt(None if 'GT poses' in name else m['fps']['tracking'], 1, 1):>7} "
            f"{fmt(m['fps']['tsdf'], 1, 1):>8} {fmt(None if 'GT poses' in name else m['fps'].get('tracking_and_tsdf'), 1, 1):>8}"
        )
    print(f"cpu cores: {os.cpu_count()}; fps are per step on this machine, measured when the step was computed: "
          "trk = the tracker (with the TSDF fused beside it where runner.live_mapping ran), tsdf = the integration, "
          "both = tracking and fusion from the first frame to the mesh")


if __name__ == "__main__":
    main()
