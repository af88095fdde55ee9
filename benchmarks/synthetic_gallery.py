"""Thumbnail gallery and class statistics of generated synthetic rooms (tasks.synthetic).

    .venv/bin/python benchmarks/synthetic_gallery.py --seeds 10 --out outputs/synthetic_gallery.png

One row per seed: a top-down layout (footprint, objects in the NYU40 palette, camera path with
its views) and, for two frames, colour / NYU40 labels / depth. Prints, for the batch of seeds, the
rooms and instances of every NYU40 class (the 20 ScanNet benchmark classes first), the scene
generation time and the render time per frame at the gallery size and at 640x480 (wall clock on
this machine; it is shared, so repeat it before quoting).
"""

from __future__ import annotations

import argparse
import collections
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tasks.segmentation.labels import NYU40_NAMES, NYU40_PALETTE, SCANNET20_IDS, colorize  # noqa: E402
from tasks.synthetic import SyntheticConfig, camera_path, generate_scene, open_synthetic_sequence  # noqa: E402


def _depth_rgb(depth: np.ndarray, max_m: float = 5.0) -> np.ndarray:
    import matplotlib

    rgb = (matplotlib.colormaps["turbo"](np.clip(depth / max_m, 0, 1))[..., :3] * 255).astype(np.uint8)
    rgb[depth <= 0] = 0
    return rgb


def _top_down(ax, scene, path) -> None:
    from matplotlib.patches import Polygon

    ax.add_patch(Polygon(scene.footprint, closed=True, fill=False, lw=1.5, color="k"))
    objs = sorted(scene.furniture(), key=lambda o: max(b.zrange()[1] for b in o.solids()))
    for o in objs:
        for b in o.solids():
            c = b.corners()
            hull = c[[0, 2, 6, 4], :2] if np.allclose(b.R[2, :2], 0, atol=1e-6) else c[:, :2]
            if len(hull) == 4:
                ax.add_patch(Polygon(hull, closed=True, color=NYU40_PALETTE[o.label] / 255.0, alpha=0.8, lw=0))
    p = path.poses[:, :3, 3]
    ax.plot(p[:, 0], p[:, 1], "k-", lw=1)
    ax.plot(p[0, 0], p[0, 1], "ko", ms=3)
    for pos, tgt in path.views:
        ax.plot([pos[0], tgt[0]], [pos[1], tgt[1]], "r:", lw=0.6)
    ax.set_aspect("equal")
    ax.autoscale_view()
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(f"room{scene.seed:04d} {scene.room_type}", fontsize=7)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=8, help="number of consecutive seeds")
    ap.add_argument("--start", type=int, default=0, help="first seed")
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--frames", type=int, default=120, help="frames per sequence")
    ap.add_argument("--footprint", default="random", help="random | rect | L | oblique")
    ap.add_argument("--out", default="outputs/synthetic_gallery.png")
    args = ap.parse_args(argv)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    seeds = list(range(args.start, args.start + args.seeds))
    fig, axes = plt.subplots(len(seeds), 7, figsize=(14, 1.6 * len(seeds)), squeeze=False)
    rooms, instances = collections.Counter(), collections.Counter()
    t_gen, t_path, t_first, t_frame, n_obj = [], [], [], [], []
    for row, seed in enumerate(seeds):
        cfg = SyntheticConfig(seed=seed, num_frames=args.frames, width=args.width, height=args.height, footprint=args.footprint)
        t0 = time.perf_counter()
        scene = generate_scene(cfg)
        t_gen.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        path = camera_path(scene, cfg)
        t_path.append(time.perf_counter() - t0)
        seq = open_synthetic_sequence(cfg, scene=scene, path=path)
        n_obj.append(len(scene.furniture()))
        rooms.update({o.label for o in scene.objects})
        instances.update(o.label for o in scene.objects)
        _top_down(axes[row, 0], scene, path)
        for k, i in enumerate((0, len(seq) // 2)):
            t0 = time.perf_counter()
            f = seq[i]
            (t_first if k == 0 else t_frame).append(time.perf_counter() - t0)
            for j, img in enumerate((f.color, colorize(f.labels), _depth_rgb(f.depth))):
                ax = axes[row, 1 + 3 * k + j]
                ax.imshow(img)
                ax.set_xticks([])
                ax.set_yticks([])
                if row == 0:
                    ax.set_title(f"frame {i}: " + ("colour", "NYU40 labels", "depth")[j], fontsize=7)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    print(f"wrote {out}")

    print(f"\nclass statistics over seeds {seeds[0]}..{seeds[-1]} ({len(seeds)} rooms, {np.mean(n_obj):.1f} objects per room, {min(n_obj)}-{max(n_obj)}):")
    print(f"  {'class':>16s} {'rooms':>5s} {'instances':>9s}")
    for lid in SCANNET20_IDS:
        print(f"  {NYU40_NAMES[lid]:>16s} {rooms[lid]:5d} {instances[lid]:9d}")
    print(f"  benchmark classes present: {sum(rooms[k] > 0 for k in SCANNET20_IDS)} / 20")
    others = sorted((k for k in rooms if k not in SCANNET20_IDS), key=lambda k: -instances[k])
    print("  other labels: " + ", ".join(f"{NYU40_NAMES[k]} {instances[k]}" for k in others))

    cfg = SyntheticConfig(seed=seeds[0], num_frames=args.frames)
    seq = open_synthetic_sequence(cfg)
    seq[0]
    ts = []
    for i in range(1, min(11, len(seq))):
        t0 = time.perf_counter()
        seq[i]
        ts.append(time.perf_counter() - t0)
    clean = open_synthetic_sequence(SyntheticConfig(seed=seeds[0], num_frames=args.frames, noise=False))
    clean[0]
    tc = []
    for i in range(1, min(11, len(clean))):
        t0 = time.perf_counter()
        clean[i]
        tc.append(time.perf_counter() - t0)
    print("\ntimings (wall clock, this machine):")
    print(f"  scene generation (layout + dense GT mesh): mean {1e3 * np.mean(t_gen):.0f} ms, max {1e3 * np.max(t_gen):.0f} ms")
    print(f"  camera path: mean {1e3 * np.mean(t_path):.0f} ms")
    print(f"  first frame (GT mesh colours + BVH + render) at {args.width}x{args.height}: mean {1e3 * np.mean(t_first):.0f} ms")
    print(f"  frame at {args.width}x{args.height}: mean {1e3 * np.mean(t_frame):.1f} ms")
    print(f"  frame at 640x480 with noise: median {1e3 * np.median(ts):.1f} ms, min {1e3 * np.min(ts):.1f} ms")
    print(f"  frame at 640x480 without noise: median {1e3 * np.median(tc):.1f} ms, min {1e3 * np.min(tc):.1f} ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
