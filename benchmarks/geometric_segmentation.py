"""Speed of the geometric depth segmentation R_d (tasks.segmentation.geometric_segmentation) on real frames.

Input: the 640x480 depth frames of augmented ICL-NUIM living room 1 (clean, uint16 mm;
fx = fy = 525, cx = 319.5, cy = 239.5). One thread (numba kernels are serial; OpenCV and Open3D
are set to one thread). Prints, per configuration, the median and mean milliseconds per frame of
``segment_depth``, segments per frame and the share of pixels in R_d; the first call (numba JIT
or cache load) is timed apart. Normals: ``normals_from_depth`` against a peer measured in the
same run, Open3D's ``PointCloud.estimate_normals`` (8 nearest neighbours, on the back-projected
frame; the usual way to get normals without this module), on --peer-frames frames.
It also writes one PNG per configuration with a frame's depth, normals ((1 - n) / 2 as RGB) and
segments (random colours, id 0 black) side by side.

Run from the repository root:
    .venv/bin/python benchmarks/geometric_segmentation.py --depth-dir PATH/depth            # PNGs into /tmp
    .venv/bin/python benchmarks/geometric_segmentation.py /tmp/out --depth-dir PATH/depth --frames 50
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("NUMBA_NUM_THREADS", "1")  # before numba / Open3D are imported
os.environ.setdefault("OMP_NUM_THREADS", "1")

import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from tasks.geometry.camera import PinholeCamera  # noqa: E402
from tasks.segmentation.geometric_segmentation import (GeometricSegParams, geometric_mask,  # noqa: E402
                                          normals_from_depth, segment_depth)

CAMERA = PinholeCamera(640, 480, 525.0, 525.0, 319.5, 239.5)
CONFIGS = {
    "full-res": GeometricSegParams(normal_smoothing_px=0),
    # the same metric baselines at half resolution
    "downsample-2": GeometricSegParams(downsample=2, neighbour_px=1, normal_step_px=1, normal_smoothing_px=0),
}


def segments_image(depth: np.ndarray, normals: np.ndarray, seg: np.ndarray) -> np.ndarray:
    """Depth (grey), normals (RGB = (1 - n) / 2) and segments (random colours) side by side."""
    valid = depth > 0
    grey = np.zeros(depth.shape, np.uint8)
    if valid.any():
        lo, hi = np.percentile(depth[valid], (1, 99))
        grey[valid] = np.clip((depth[valid] - lo) / max(hi - lo, 1e-6) * 255, 0, 255).astype(np.uint8)
    nrm = np.nan_to_num((1.0 - normals) * 127.5).astype(np.uint8)[..., ::-1]
    palette = np.random.default_rng(0).integers(40, 256, (int(seg.max()) + 1, 3), dtype=np.uint8)
    palette[0] = 0
    return np.concatenate([cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR), nrm, palette[seg]], axis=1)


def timed(fn, *args) -> tuple[float, object]:
    t0 = time.perf_counter()
    out = fn(*args)
    return time.perf_counter() - t0, out


def open3d_normals(depth: np.ndarray) -> np.ndarray:
    import open3d as o3d

    img = o3d.t.geometry.Image(o3d.core.Tensor(np.ascontiguousarray(depth)))
    pcd = o3d.t.geometry.PointCloud.create_from_depth_image(
        img, o3d.core.Tensor(CAMERA.K), depth_scale=1.0, depth_max=100.0)
    pcd.estimate_normals(max_nn=8)
    return pcd.point.normals.numpy()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("out_dir", nargs="?", default="/tmp", help="where the PNGs go (default /tmp)")
    ap.add_argument("--depth-dir", type=Path, required=True,
                    help="the depth/ folder of an ICL-NUIM living room sequence (uint16 mm PNGs), e.g. "
                         "augmented_icl_livingroom1/clean_211frames/depth")
    ap.add_argument("--frames", type=int, default=211, help="how many frames to time (default all)")
    ap.add_argument("--png-frame", type=int, default=100, help="frame index shown in the PNGs")
    ap.add_argument("--peer-frames", type=int, default=3, help="frames for the Open3D peer (0 = skip)")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    files = sorted(args.depth_dir.glob("*.png"))[: args.frames]
    if not files:
        raise SystemExit(f"no depth frames under {args.depth_dir}")
    depths = [cv2.imread(str(f), cv2.IMREAD_UNCHANGED).astype(np.float32) / 1000.0 for f in files]
    out_dir = Path(args.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    print(f"{len(depths)} frames {CAMERA.width}x{CAMERA.height} from {args.depth_dir}, 1 thread")

    first, _ = timed(normals_from_depth, depths[0], CAMERA)
    ours = statistics.median(timed(normals_from_depth, d, CAMERA)[0] for d in depths[:50])
    print(f"normals: normals_from_depth {ours * 1e3:.1f} ms/frame (first call {first:.2f} s)", end="")
    if args.peer_frames > 0:
        peer = statistics.median(timed(open3d_normals, d)[0] for d in depths[: args.peer_frames])
        print(f", Open3D estimate_normals(max_nn=8) {peer * 1e3:.0f} ms/frame: {peer / ours:.0f}x slower")
    else:
        print()

    print(f"{'segment_depth':<14}{'first call s':>13}{'median ms':>11}{'mean ms':>9}{'max ms':>8}"
          f"{'segments':>10}{'R_d share':>11}")
    for name, params in CONFIGS.items():
        first, _ = timed(segment_depth, depths[0], CAMERA, params)
        times, counts, shares = [], [], []
        for d in depths:
            t, seg = timed(segment_depth, d, CAMERA, params)
            times.append(t)
            counts.append(int(seg.max()))
            shares.append(float(geometric_mask(seg).mean()))
        print(f"{name:<14}{first:>13.2f}{statistics.median(times) * 1e3:>11.1f}"
              f"{statistics.mean(times) * 1e3:>9.1f}{max(times) * 1e3:>8.1f}"
              f"{statistics.mean(counts):>10.1f}{statistics.mean(shares):>11.2f}")
        k = min(args.png_frame, len(depths) - 1)
        seg = segment_depth(depths[k], CAMERA, params)
        png = out_dir / f"geometric_segmentation_{name}_frame{k:05d}.png"
        cv2.imwrite(str(png), segments_image(depths[k], normals_from_depth(depths[k], CAMERA, params), seg))
        print(f"{'':<14}frame {k}: {int(seg.max())} segments -> {png}")


if __name__ == "__main__":
    main()
