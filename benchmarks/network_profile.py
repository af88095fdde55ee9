"""Where one forward pass of SemanticReconNet spends its time, by phase, with torch.profiler.

The case is ``network_forward.py``'s (toy room, preset, voxel size, views; eval, no_grad, one
thread by default). Phases are ``record_function`` ranges put around the model's own methods for
the run (nothing in ``tasks`` changes): ``SPBlock.feature_pyramid`` (2D pyramid, ResNet-18),
``SPBlock.project`` (projection: B_k masks and feature sampling), ``SPBlock.fuse`` (DoT + max over
views), ``CoordinateManager.kernel_map`` / ``downsample`` (kernel maps and coarse coordinate sets)
and ``sparse_layers.sparse_conv`` (every 3D convolution with a kernel map), and ``gather_rows`` /
``scatter_add_rows`` (``tasks.nn.row_kernels``: their compiled loops are no torch op, so their
ranges' own time is counted as gather and scatter). Each op's self time
goes to its innermost range; inside a convolution ``aten::index_select`` is the gather, the
matmuls (``aten::mm``, ``addmm``, ``matmul``) the GEMM, ``aten::index_add_`` (with the
``scatter_add_`` it calls), the CSR ``addmm_`` that replaces it on CPU and the output buffer's
zero fill the scatter, each with the ops it calls; anything else is conv "other" (dtype casts, slicing, the autograd Function's Python). Op time outside every range is
"other" (BatchNorm, ReLU, concatenation, the 1x1 convolutions, voxel tensors). The DoT column is
the part of a row spent inside ``SPBlock.fuse`` (its convolutions included). "untracked" is the
profiled forward's wall time minus the ops' self times (Python between ops, profiler overhead).

Each of --repeats profiled forwards gives a table; cells are medians over them. The floor (the
same forward's sparse-convolution GEMMs as ``torch.matmul``, ``gemm_floor``) is timed after each.

Run from the repository root:
    .venv/bin/python benchmarks/network_profile.py                       # paper, 3.5 cm, 5 views
    .venv/bin/python benchmarks/network_profile.py --config tiny --voxel 0.05 --views 3
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from collections import defaultdict
from contextlib import contextmanager
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
for p in (ROOT, ROOT / "benchmarks"):
    if str(p) not in sys.path:
        sys.path.insert(0, str(p))

from gemm_floor import floor_seconds, record_convs, summary  # noqa: E402
from network_forward import build_case  # noqa: E402

LABEL = "semrecon::"
PHASES = ["kernel map", "gather", "GEMM", "scatter", "conv other", "2D pyramid", "projection",
          "DoT (max over views, rest)", "other", "untracked"]
CONV_OPS = {"aten::index_select": "gather", "aten::mm": "GEMM", "aten::addmm": "GEMM",
            "aten::matmul": "GEMM", "aten::bmm": "GEMM", "aten::index_add_": "scatter",
            "aten::scatter_add_": "scatter", "aten::addmm_": "scatter",
            "aten::zeros": "scatter", "aten::new_zeros": "scatter", "aten::zero_": "scatter",
            "aten::fill_": "scatter"}
RANGES = {"pyramid": "2D pyramid", "projection": "projection", "dot": "DoT (max over views, rest)",
          "kernel_map": "kernel map", "gather": "gather", "scatter": "scatter"}
# ranges whose own (self) time is work: the compiled row loops run outside torch's ops
SELF_TIMED = {"gather", "scatter"}


@contextmanager
def labelled(targets):
    """Wrap (owner, attribute, label) methods/functions in record_function for the block."""
    saved = []
    for owner, name, label in targets:
        real = getattr(owner, name)

        def wrapped(*a, _real=real, _label=label, **k):
            with torch.profiler.record_function(LABEL + _label):
                return _real(*a, **k)

        saved.append((owner, name, real))
        setattr(owner, name, wrapped)
    try:
        yield
    finally:
        for owner, name, real in reversed(saved):
            setattr(owner, name, real)


def profile_targets():
    from tasks.nn import sparse_layers
    from tasks.nn.sp_block import SPBlock
    from tasks.nn.sparse_tensor import CoordinateManager
    return [(SPBlock, "feature_pyramid", "pyramid"), (SPBlock, "project", "projection"),
            (SPBlock, "fuse", "dot"), (CoordinateManager, "kernel_map", "kernel_map"),
            (CoordinateManager, "downsample", "kernel_map"),
            (sparse_layers, "sparse_conv", "sparse_conv"),
            (sparse_layers, "gather_rows", "gather"), (sparse_layers, "scatter_add_rows", "scatter")]


def phase_table(events, wall_us: float) -> dict:
    """{phase: (total s, of which inside SPBlock.fuse s)} from a profiler's events."""
    total, in_dot = defaultdict(float), defaultdict(float)
    for ev in events:
        if ev.name.startswith(LABEL) and ev.name[len(LABEL):] not in SELF_TIMED:
            continue
        scope, dot, parent = None, False, ev.cpu_parent
        if ev.name.startswith(LABEL):  # a compiled loop's own time (its torch ops come below)
            scope = ev.name[len(LABEL):]
        conv_op = CONV_OPS.get(ev.name)  # the outermost gather/GEMM/scatter op above it
        while parent is not None:
            if parent.name.startswith(LABEL):
                name = parent.name[len(LABEL):]
                scope = scope or name
                dot = dot or name == "dot"
            elif scope is None:
                conv_op = CONV_OPS.get(parent.name, conv_op)
            parent = parent.cpu_parent
        if scope == "sparse_conv":
            phase = conv_op or "conv other"
        else:
            phase = RANGES.get(scope, "other")
        total[phase] += ev.self_cpu_time_total / 1e6
        if dot:
            in_dot[phase] += ev.self_cpu_time_total / 1e6
    total["untracked"] = wall_us / 1e6 - sum(total.values())
    return {p: (total[p], in_dot[p]) for p in PHASES}


def profiled_forward(forward) -> tuple[dict, float]:
    with labelled(profile_targets()):
        with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
            t0 = time.perf_counter()
            forward()
            wall = time.perf_counter() - t0
    return phase_table(prof.events(), wall * 1e6), wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="paper")
    ap.add_argument("--voxel", type=float, default=0.035)
    ap.add_argument("--views", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    three_d = args.views == 0
    forward, scene = build_case(args.config, args.voxel, args.views, three_d, grad=False)
    with record_convs() as records:  # warm-up; logs the GEMMs' shapes
        forward()
    tables, walls, cpus, floors = [], [], [], []
    for _ in range(args.repeats):
        c0 = time.process_time()
        t0 = time.perf_counter()
        forward()
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
        floors.append(floor_seconds(records))
        tables.append(profiled_forward(forward)[0])
    s = summary(records)
    print(f"{args.config}{'-3d' if three_d else ''}, voxel {args.voxel} m, {len(scene.voxels)} "
          f"voxels, {args.views} views, {args.threads} thread(s), torch {torch.__version__}; "
          f"{s['convs']} convolutions, {s['gemms']} GEMMs, {s['pairs']} pairs, "
          f"{s['gflop']:.1f} GFLOP; load average {os.getloadavg()[0]:.1f} at the end")
    ratio = statistics.median(c / f for c, f in zip(cpus, floors))
    print(f"forward (unprofiled): wall {statistics.median(walls):.2f} s, cpu "
          f"{statistics.median(cpus):.2f} s; floor {statistics.median(floors):.2f} s cpu; "
          f"forward / floor {ratio:.2f} (median of {args.repeats} back-to-back pairs)")
    med = {p: (statistics.median(t[p][0] for t in tables),
               statistics.median(t[p][1] for t in tables)) for p in PHASES}
    whole = sum(v[0] for v in med.values())
    print("\n| phase | s (profiled, wall) | share | of which in DoT (s) |\n|---|---|---|---|")
    for p in PHASES:
        print(f"| {p} | {med[p][0]:.3f} | {100 * med[p][0] / whole:.1f} % | {med[p][1]:.3f} |")
    print(f"| total | {whole:.3f} | 100 % | {sum(v[1] for v in med.values()):.3f} |")


if __name__ == "__main__":
    main()
