"""Speed of the pure-PyTorch sparse convolution (tasks.nn.sparse) against dense conv3d.

Input: a surface-like point set, a 5.5 x 4.5 x 2.8 m room (floor, ceiling, four walls, a table, a
cabinet and a bed-sized box) sampled on its surfaces and voxelised, at 5 cm (~50k voxels) and
2.5 cm (~200k voxels). Layers: SubMConv3d 32->32 (kernel 3), SparseConv3d 32->32 (kernel 2,
stride 2 and kernel 3, stride 2). Peer: torch.nn.functional.conv3d with the same weights on the
dense bounding grid (batch 1), where its input fits under --max-dense-gb. Each cell is the median
wall time of --repeats runs after one warm-up, with torch.set_num_threads(1) and (2); "map" is
the one-off kernel-map build (cached afterwards), fwd / fwd+bwd reuse the cached map.

Run from the repository root:
    .venv/bin/python benchmarks/sparse_conv.py                 # both sizes, 1 and 2 threads
    .venv/bin/python benchmarks/sparse_conv.py --voxel 0.05 --threads 1 --repeats 3
Add --device cuda on a GPU machine (dense peer included where it fits).
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
import torch.nn.functional as F

from tasks.nn.sparse import (SparseConv3d, SparseTensor, SubMConv3d, kernel_to_conv3d_weight,
                             voxelize)


def box_surface(lo, hi, spacing, gen):
    """Points on the six faces of the axis-aligned box [lo, hi] (metres), ~1 per spacing^2."""
    lo, hi = torch.tensor(lo, dtype=torch.float64), torch.tensor(hi, dtype=torch.float64)
    pts = []
    for axis in range(3):
        u, v = [a for a in range(3) if a != axis]
        nu = max(int((hi[u] - lo[u]) / spacing), 1)
        nv = max(int((hi[v] - lo[v]) / spacing), 1)
        gu, gv = torch.meshgrid(torch.arange(nu + 1) * spacing, torch.arange(nv + 1) * spacing,
                                indexing="ij")
        for side in (lo[axis], hi[axis]):
            p = torch.zeros(gu.numel(), 3, dtype=torch.float64)
            p[:, u] = lo[u] + gu.reshape(-1).clamp(max=float(hi[u] - lo[u]))
            p[:, v] = lo[v] + gv.reshape(-1).clamp(max=float(hi[v] - lo[v]))
            p[:, axis] = side
            pts.append(p)
    p = torch.cat(pts)
    return p + (torch.rand(p.shape, generator=gen, dtype=torch.float64) - 0.5) * 0.3 * spacing


def room_points(spacing: float, seed: int = 0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    boxes = [((-2.75, -2.25, 0.0), (2.75, 2.25, 2.8)),  # the room shell
             ((-1.0, -0.6, 0.0), (0.6, 0.4, 0.75)),     # table
             ((1.95, -2.15, 0.0), (2.65, -0.75, 2.0)),  # cabinet
             ((-2.65, 0.3, 0.0), (-0.75, 2.15, 0.6))]   # bed
    # shifted off the voxel boundaries so that a flat face fills one voxel layer
    shift = torch.tensor([0.013, 0.007, 0.011], dtype=torch.float64)
    return (torch.cat([box_surface(lo, hi, spacing, gen) for lo, hi in boxes]) + shift).float()


def timed(fn, repeats: int, sync) -> float:
    fn()
    sync()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        sync()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts) * 1e3


def fwd_bwd(module_fn, leaves):
    def run():
        out = module_fn()
        torch.autograd.grad(out.sum(), leaves)
    return run


def bench(voxel: float, threads: int, repeats: int, max_dense_gb: float, device: str, rows):
    torch.set_num_threads(threads)
    sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)
    vox = voxelize(room_points(voxel / 2).to(device), voxel)
    coords = vox.tensor.coords
    n = len(coords)
    torch.manual_seed(0)
    feats = torch.randn(n, 32, device=device, requires_grad=True)
    lo = coords[:, 1:].min(0).values
    shape = (coords[:, 1:].max(0).values - lo + 1).tolist()
    cells = shape[0] * shape[1] * shape[2]
    dense_gb = cells * 32 * 4 / 1e9
    for name, make in [("subm k3", lambda: SubMConv3d(32, 32, 3)),
                       ("down k2 s2", lambda: SparseConv3d(32, 32, 2, 2)),
                       ("down k3 s2", lambda: SparseConv3d(32, 32, 3, 2))]:
        conv = make().to(device)
        x = SparseTensor(feats, coords)  # fresh manager: the first call builds the map
        t0 = time.perf_counter()
        km_args = ((1, 1, 3, 1) if name == "subm k3" else (1, 2, conv.kernel_size, 1))
        x.manager.kernel_map(*km_args)
        sync()
        t_map = (time.perf_counter() - t0) * 1e3
        t_f = timed(lambda: conv(x), repeats, sync)
        t_fb = timed(fwd_bwd(lambda: conv(x).feats, [feats, conv.kernel]), repeats, sync)
        d_f = d_fb = float("nan")
        if dense_gb <= max_dense_gb:
            grid = x.dense(lo.tolist(), shape, batch_size=1).detach().requires_grad_()
            w = kernel_to_conv3d_weight(conv.kernel.detach()).contiguous().requires_grad_()
            if name == "subm k3":
                dconv = lambda: F.conv3d(grid, w, padding=1)  # noqa: E731
            else:
                pad = 1 if conv.kernel_size == 3 else 0
                dconv = lambda: F.conv3d(grid, w, stride=2, padding=pad)  # noqa: E731
            d_rep = max(1, repeats if dense_gb < 0.2 else 1)
            with torch.no_grad():
                d_f = timed(dconv, d_rep, sync)
            d_fb = timed(fwd_bwd(dconv, [grid, w]), d_rep, sync)
            del grid
        rows.append((n, f"{shape[0]}x{shape[1]}x{shape[2]}", name, threads, t_map, t_f, t_fb,
                     d_f, d_fb))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--voxel", type=float, nargs="+", default=[0.05, 0.025])
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--max-dense-gb", type=float, default=1.0,
                    help="skip dense conv3d when its 32-channel input grid exceeds this")
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()
    rows: list = []
    for voxel in args.voxel:
        for t in args.threads:
            bench(voxel, t, args.repeats, args.max_dense_gb, args.device, rows)
    print(f"device={args.device} torch={torch.__version__} (times in ms; median of "
          f"{args.repeats}; dense/sparse = dense time / sparse time)")
    hdr = ("voxels", "dense grid", "layer", "thr", "map", "fwd", "fwd+bwd", "dense fwd",
           "dense f+b", "ratio fwd", "ratio f+b")
    print("| " + " | ".join(hdr) + " |")
    print("|" + "---|" * len(hdr))
    for n, grid, name, t, tm, tf, tfb, df, dfb in rows:
        print(f"| {n} | {grid} | {name} | {t} | {tm:.1f} | {tf:.1f} | {tfb:.1f} | {df:.1f} | "
              f"{dfb:.1f} | {df / tf:.1f} | {dfb / tfb:.1f} |")


if __name__ == "__main__":
    main()
