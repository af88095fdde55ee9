"""A/B of the sparse convolutions' CPU paths in one process: the library as it is against the
plain torch ops it replaced, forwards interleaved so that both see the same machine.

"torch ops" swaps back, for the length of its forwards, what the library now does differently:
``index_select`` / ``index_add_`` instead of ``tasks.nn.row_kernels``' compiled loops, a fresh
gather / product buffer per convolution instead of the per-thread workspace, and out-of-place
norms, ReLUs and residual sums. Both give the same logits bit for bit (checked here too). On this
virtual machine a forward's time moves by 10-20 % between runs of the same code (memory is
reclaimed behind the process: ``kdamond``), so the A/B takes the median of ``--rounds``
alternating pairs, and also counts minor page faults, which do not depend on the machine's speed.

    .venv/bin/python benchmarks/forward_ab.py                      # paper, 3.5 cm, 5 views
    .venv/bin/python benchmarks/forward_ab.py --config paper-3d --rounds 6
"""

from __future__ import annotations

import argparse
import resource
import statistics
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
for p in (ROOT, ROOT / "benchmarks"):
    if str(p) not in sys.path:
        sys.path.insert(0, str(p))

from gemm_floor import floor_seconds, record_convs  # noqa: E402
from network_forward import build_case  # noqa: E402
from tasks.nn import minkunet, row_kernels, sparse_layers  # noqa: E402


def _old_block_forward(self, x):
    out = self.relu(self.norm1(self.conv1(x)))
    out = self.norm2(self.conv2(out))
    residual = x if self.downsample is None else self.downsample(x)
    return self.relu(out + residual)


@contextmanager
def torch_ops(net):
    """The convolutions, norms, ReLUs and sums as before the compiled / in-place paths."""
    saved = (sparse_layers.gather_rows, sparse_layers.scatter_add_rows, sparse_layers.workspace,
             minkunet.BasicBlock.forward)
    layers = [m for m in net.modules()
              if isinstance(m, (sparse_layers.SparseBatchNorm, sparse_layers.SparseReLU))]
    flags = [m.inplace for m in layers]
    sparse_layers.gather_rows = lambda s, i, out=None: torch.index_select(s, 0, i, out=out)
    sparse_layers.scatter_add_rows = lambda o, i, s: o.index_add_(0, i, s)
    sparse_layers.workspace = lambda like, n, ci, co: (like.new_empty((n, ci)),
                                                        like.new_empty((n, co)))
    minkunet.BasicBlock.forward = _old_block_forward
    for m in layers:
        m.inplace = False
    try:
        yield
    finally:
        (sparse_layers.gather_rows, sparse_layers.scatter_add_rows, sparse_layers.workspace,
         minkunet.BasicBlock.forward) = saved
        for m, f in zip(layers, flags):
            m.inplace = f


@contextmanager
def as_is(net):
    yield


def timed(forward):
    f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    c0 = time.process_time()
    out = forward()
    return time.process_time() - c0, resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="paper", help="a preset; -3d: the 3D branch alone")
    ap.add_argument("--voxel", type=float, default=0.035)
    ap.add_argument("--views", type=int, default=5)
    ap.add_argument("--rounds", type=int, default=8)
    args = ap.parse_args()
    torch.set_num_threads(1)
    three_d = args.config.endswith("-3d")
    base = args.config[:-3] if three_d else args.config
    forward, scene = build_case(base, args.voxel, args.views, three_d, grad=False)
    net = forward.net
    with record_convs() as records:
        reference = forward()
    variants = {"torch ops": torch_ops, "as is": as_is}
    rows = {name: [] for name in variants}
    for _ in range(args.rounds):
        floor = floor_seconds(records)
        for name, ctx in variants.items():
            with ctx(net):
                cpu, faults, out = timed(forward)
            assert torch.equal(out, reference), "the variants must give the same logits"
            rows[name].append((cpu, faults, cpu / floor))
    print(f"{args.config}, voxel {args.voxel} m, {len(scene.voxels)} voxels, "
          f"{0 if three_d else args.views} views, 1 thread, {args.rounds} alternating rounds")
    held = sum(b.numel() * b.element_size() for b in row_kernels._WORKSPACE.buffers.values())
    print(f"the workspace this thread holds after the forwards: {held / 2 ** 20:.1f} MiB")
    print("\n| variant | forward CPU (s), median | min-max | minor page faults / forward | "
          "forward / floor, median |\n|---|---|---|---|---|")
    for name, r in rows.items():
        cpu = [x[0] for x in r]
        print(f"| {name} | {statistics.median(cpu):.2f} | {min(cpu):.2f}-{max(cpu):.2f} | "
              f"{statistics.median(x[1] for x in r):.0f} | "
              f"{statistics.median(x[2] for x in r):.2f} |")


if __name__ == "__main__":
    main()
