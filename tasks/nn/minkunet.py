"""MinkowskiNet-style sparse UNet (MinkUNet18A / MinkUNet34C layouts) on ``tasks.nn.sparse``.

Layout, module names and channel arithmetic follow MinkowskiEngine's ``examples/minkunet.py``
(``MinkUNetBase``) with ``BasicBlock`` (``MinkowskiEngine/modules/resnet_block.py``: ``conv1``,
``norm1``, ``conv2``, ``norm2``, ``downsample``), so a MinkowskiEngine checkpoint of the same
preset loads after ``tasks.nn.sparse.convert_minkowski_state_dict``:

* stem ``conv0p1s1`` (kernel ``stem_kernel``, 5 in MinkowskiEngine) + ``bn0`` + ReLU, stride 1;
* 4 encoder stages ``i = 1..4``: ``conv{i}p{2^(i-1)}s2`` (kernel 2, stride 2) + ``bn{i}`` + ReLU +
  ``block{i}`` (``layers[i-1]`` BasicBlocks, ``planes[i-1]`` channels), tensor stride ``2^i``;
* 4 decoder stages: ``convtr{4..7}p{16..2}s2`` (transposed, kernel 2) + ``bntr*`` + ReLU,
  concatenation with the encoder output of the level below, ``block{5..8}``;
* ``final``: 1x1 convolution with bias to ``num_classes``.

Encoder levels: level ``l`` in 0..4 is the tensor at stride ``2^l`` (0: the stem output, 1..4:
the outputs of ``block1..block4``). ``forward(x, extra)`` concatenates ``extra[l]`` (a
``SparseTensor`` on that level's coordinates, same ``CoordinateManager``) to the level-``l``
encoder output before it is decoded: levels 0..3 feed the fused tensor to the decoder's skip
concatenation (the first conv of ``block{8-l}`` takes the wider input); level 4 (the
bottleneck) feeds ``convtr4p16s2``. With ``extra_into_encoder`` the fused tensor of levels 0..3
also feeds the next strided encoder convolution. Channels per level are fixed by
``MinkUNetConfig.extra_channels``; a configured level must be given in ``extra``.
``forward(x, extra, head)``: ``head`` (a ``SparseTensor`` on ``x``'s coordinates,
``MinkUNetConfig.head_extra_channels`` channels) is concatenated to the last decoder block's
output, before ``final``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch
from torch import nn

from tasks.nn.sparse import (SparseBatchNorm, SparseConv3d, SparseConvTranspose3d, SparseReLU,
                             SparseTensor, SubMConv3d, sparse_cat)

NUM_LEVELS = 5  # encoder levels 0..4, tensor stride 2**l


NORMS = ("batch", "scene")


@dataclass(frozen=True)
class MinkUNetConfig:
    """``planes``/``layers``: 8 entries, encoder stages 1..4 then decoder stages 5..8, as
    MinkowskiEngine's PLANES/LAYERS. ``extra_channels``: channels concatenated per encoder
    level 0..4 (see module docstring). ``constant_input`` (beyond MinkowskiEngine, off by
    default): a channel of ones is appended to the input features before the stem (which then
    takes ``in_channels + 1``), so the stem's kernel sees the occupancy pattern itself. Without
    it a voxel's occupancy only reaches the network multiplied by its (centred) colour: with
    constant colour the stem's output is 0 everywhere, BatchNorm + ReLU keep it 0, and the
    network cannot learn from geometry at all (``benchmarks/overfit.py``,
    ``tests/nn/test_overfit.py``). ``norm``: ``"batch"`` (BatchNorm: batch statistics in
    training, running averages at test) or ``"scene"`` (every scene normalised by its own voxels'
    statistics, in training and at test: ``sparse_layers.scene_norm``). Trained one scene per
    iteration, BatchNorm normalises each scene by its own statistics in training but by one
    average at test, and the 3D branch alone lost 0.07 val mIoU to that
    (``benchmarks/batchnorm_check.py``). ``height_input`` (beyond MinkowskiEngine, 0: off): the
    voxel size in metres; a channel of each voxel's height above its scene's floor, in metres,
    is appended before the stem (the floor: the 1st percentile of the scene's voxel z, as
    VoteNet's height feature; the world is z up, as the rotation augmentation assumes). Colour
    tells a class only where the rooms colour it alike; height tells a table top from a floor
    and a picture from a skirting without any view."""

    in_channels: int = 3
    num_classes: int = 20
    init_dim: int = 32
    planes: tuple[int, ...] = (32, 64, 128, 256, 256, 128, 96, 96)
    layers: tuple[int, ...] = (2, 3, 4, 6, 2, 2, 2, 2)
    stem_kernel: int = 5
    extra_channels: tuple[int, ...] = (0, 0, 0, 0, 0)
    extra_into_encoder: bool = False
    bn_momentum: float = 0.1
    head_extra_channels: int = 0
    constant_input: bool = False
    norm: str = "batch"
    height_input: float = 0.0

    def __post_init__(self) -> None:
        if self.norm not in NORMS:
            raise ValueError(f"norm must be one of {NORMS}, got {self.norm!r}")
        if len(self.planes) != 8 or len(self.layers) != 8:
            raise ValueError("planes and layers need 8 entries (4 encoder + 4 decoder stages)")
        if len(self.extra_channels) != NUM_LEVELS:
            raise ValueError(f"extra_channels needs {NUM_LEVELS} entries (levels 0..4)")
        if min(self.layers) < 1 or self.stem_kernel % 2 == 0:
            raise ValueError("every stage needs >= 1 block; the stem kernel must be odd")

    def with_extra(self, extra_channels, into_encoder: bool | None = None,
                   head_channels: int | None = None) -> "MinkUNetConfig":
        into = self.extra_into_encoder if into_encoder is None else into_encoder
        head = self.head_extra_channels if head_channels is None else int(head_channels)
        return replace(self, extra_channels=tuple(int(c) for c in extra_channels),
                       extra_into_encoder=into, head_extra_channels=head)


MINKUNET_PRESETS: dict[str, MinkUNetConfig] = {
    # MinkowskiEngine MinkUNet18A / MinkUNet34C (examples/minkunet.py)
    "minkunet18a": MinkUNetConfig(planes=(32, 64, 128, 256, 128, 128, 96, 96),
                                  layers=(2, 2, 2, 2, 2, 2, 2, 2)),
    "minkunet34c": MinkUNetConfig(planes=(32, 64, 128, 256, 256, 128, 96, 96),
                                  layers=(2, 3, 4, 6, 2, 2, 2, 2)),
    # MinkUNet14-like with halved widths: a CPU-trainable middle ground
    "mid": MinkUNetConfig(init_dim=16, planes=(16, 32, 64, 128, 128, 64, 48, 48),
                          layers=(1, 1, 1, 1, 1, 1, 1, 1), stem_kernel=3),
    # for tests and CPU training on a 2-core machine
    "tiny": MinkUNetConfig(init_dim=8, planes=(8, 16, 24, 32, 32, 24, 16, 16),
                           layers=(1, 1, 1, 1, 1, 1, 1, 1), stem_kernel=3),
}


def minkunet_config(name: str, **overrides) -> MinkUNetConfig:
    """A preset by name (``minkunet18a``, ``minkunet34c``, ``mid``, ``tiny``), fields
    overridden by keyword."""
    try:
        cfg = MINKUNET_PRESETS[name.lower()]
    except KeyError:
        raise KeyError(f"unknown MinkUNet preset {name!r}; have {sorted(MINKUNET_PRESETS)}")
    return replace(cfg, **overrides)


def height_above_floor(coords: torch.Tensor, voxel_size: float, floor_quantile: float = 0.01
                       ) -> torch.Tensor:
    """(N,) height in metres of each voxel (``coords`` (N, 4): batch, x, y, z at stride 1) above
    its scene's floor, the ``floor_quantile`` of the scene's voxel z (robust to a few stray voxels
    below the floor)."""
    z = coords[:, 3].to(torch.float64)
    batch = coords[:, 0]
    out = torch.empty_like(z)
    for b in torch.unique(batch).tolist():
        rows = batch == b
        out[rows] = z[rows] - torch.quantile(z[rows], floor_quantile)
    return (out * voxel_size).to(torch.float32)


class BasicBlock(nn.Module):
    """MinkowskiEngine's BasicBlock: two 3x3x3 submanifold convs, residual (1x1 projection
    when the width changes)."""

    expansion = 1

    def __init__(self, inplanes: int, planes: int, downsample: nn.Module | None = None,
                 bn_momentum: float = 0.1) -> None:
        super().__init__()
        self.conv1 = SubMConv3d(inplanes, planes, 3)
        self.norm1 = SparseBatchNorm(planes, momentum=bn_momentum, inplace=True)
        self.conv2 = SubMConv3d(planes, planes, 3)
        self.norm2 = SparseBatchNorm(planes, momentum=bn_momentum, inplace=True)
        self.relu = SparseReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x: SparseTensor) -> SparseTensor:
        out = self.relu(self.norm1(self.conv1(x)))
        out = self.norm2(self.conv2(out))
        residual = x if self.downsample is None else self.downsample(x)
        # in place into the norm's fresh output (autograd allows it: BatchNorm keeps its input)
        return self.relu(out.replace(out.feats.add_(residual.feats)))


def make_layer(inplanes: int, planes: int, blocks: int, bn_momentum: float = 0.1) -> nn.Sequential:
    """``blocks`` BasicBlocks, the first projecting ``inplanes`` -> ``planes`` (ResNetBase's
    ``_make_layer`` with stride 1)."""
    downsample = None
    if inplanes != planes:
        downsample = nn.Sequential(SubMConv3d(inplanes, planes, 1),
                                   SparseBatchNorm(planes, momentum=bn_momentum, inplace=True))
    mods = [BasicBlock(inplanes, planes, downsample, bn_momentum)]
    mods += [BasicBlock(planes, planes, None, bn_momentum) for _ in range(1, blocks)]
    return nn.Sequential(*mods)


class MinkUNet(nn.Module):
    """Sparse UNet; ``forward(x, extra=None) -> SparseTensor`` of ``num_classes`` logits on
    ``x``'s coordinates (``x`` at tensor stride 1)."""

    def __init__(self, config: MinkUNetConfig | str = "minkunet34c") -> None:
        super().__init__()
        cfg = minkunet_config(config) if isinstance(config, str) else config
        self.config = cfg
        p, n, e, m = cfg.planes, cfg.layers, cfg.extra_channels, cfg.bn_momentum
        into = cfg.extra_into_encoder
        # in place: every norm and ReLU here reads a fresh convolution output, norm output or sum
        self.relu = SparseReLU(inplace=True)
        self.conv0p1s1 = SubMConv3d(cfg.in_channels + int(cfg.constant_input)
                                    + int(cfg.height_input > 0), cfg.init_dim, cfg.stem_kernel)
        self.bn0 = SparseBatchNorm(cfg.init_dim, momentum=m, inplace=True)
        # width of each encoder level's output as the decoder (skip) sees it
        enc = [cfg.init_dim, p[0], p[1], p[2], p[3]]
        skip = [c + x for c, x in zip(enc, e)]
        down_in = skip if into else enc  # what the next strided conv of the encoder sees
        for i in range(1, 5):
            s = 2 ** (i - 1)
            setattr(self, f"conv{i}p{s}s2", SparseConv3d(down_in[i - 1], down_in[i - 1], 2, 2))
            setattr(self, f"bn{i}", SparseBatchNorm(down_in[i - 1], momentum=m, inplace=True))
            setattr(self, f"block{i}", make_layer(down_in[i - 1], p[i - 1], n[i - 1], m))
        up_in = skip[4]
        for j, i in enumerate(range(4, 8)):  # decoder stages 5..8, from stride 16 down to 1
            s = 2 ** (4 - j)
            setattr(self, f"convtr{i}p{s}s2", SparseConvTranspose3d(up_in, p[i], 2, 2))
            setattr(self, f"bntr{i}", SparseBatchNorm(p[i], momentum=m, inplace=True))
            setattr(self, f"block{i + 1}", make_layer(p[i] + skip[3 - j], p[i], n[i], m))
            up_in = p[i]
        self.final = SubMConv3d(p[7] + cfg.head_extra_channels, cfg.num_classes, 1, bias=True)
        for m in self.modules():
            if isinstance(m, SparseBatchNorm):
                m.per_scene = cfg.norm == "scene"

    @property
    def level_channels(self) -> tuple[int, ...]:
        """Encoder output channels per level 0..4 (before any extra)."""
        c = self.config
        return (c.init_dim, *c.planes[:4])

    def _fuse(self, level, out: SparseTensor, extra) -> SparseTensor:
        """``out`` with ``extra[level]`` concatenated (``level`` 0..4, or "head")."""
        c = self.config
        want = c.head_extra_channels if level == "head" else c.extra_channels[level]
        if want == 0:
            if extra is not None and level in extra:
                raise ValueError(f"extra features given for level {level}, but the network "
                                 "was configured with no extra channels there")
            return out
        if extra is None or level not in extra:
            raise ValueError(f"level {level} expects {want} extra channels; none given")
        t = extra[level]
        if t.num_channels != want:
            raise ValueError(f"level {level}: extra has {t.num_channels} channels, "
                             f"configured {want}")
        if t.stride != out.stride or not out.same_coords(t):
            raise ValueError(f"level {level}: extra tensor is not on the encoder's coordinates "
                             f"at stride {out.stride}")
        return sparse_cat(out, t)

    def encode(self, x: SparseTensor, extra: dict | None = None) -> list[SparseTensor]:
        """Encoder outputs of levels 0..4 with ``extra`` concatenated (what the decoder sees)."""
        if x.stride != 1:
            raise ValueError(f"MinkUNet input must be at tensor stride 1, got {x.stride}")
        if self.config.constant_input:
            x = x.replace(torch.cat([x.feats, x.feats.new_ones((len(x), 1))], dim=1))
        if self.config.height_input > 0:
            x = x.replace(torch.cat([x.feats, height_above_floor(x.coords, self.config.height_input)
                                     .to(x.feats.dtype)[:, None]], dim=1))
        out = self.relu(self.bn0(self.conv0p1s1(x)))
        levels = [self._fuse(0, out, extra)]
        for i in range(1, 5):
            if self.config.extra_into_encoder:
                out = levels[-1]
            out = getattr(self, f"conv{i}p{2 ** (i - 1)}s2")(out)
            out = self.relu(getattr(self, f"bn{i}")(out))
            out = getattr(self, f"block{i}")(out)
            levels.append(self._fuse(i, out, extra))
        return levels

    def decode(self, levels: list[SparseTensor], head: SparseTensor | None = None
               ) -> SparseTensor:
        out = levels[4]
        for j, i in enumerate(range(4, 8)):
            out = getattr(self, f"convtr{i}p{2 ** (4 - j)}s2")(out)
            out = self.relu(getattr(self, f"bntr{i}")(out))
            out = getattr(self, f"block{i + 1}")(sparse_cat(out, levels[3 - j]))
        out = self._fuse("head", out, None if head is None else {"head": head})
        return self.final(out)

    def forward(self, x: SparseTensor, extra: dict[int, SparseTensor] | None = None,
                head: SparseTensor | None = None) -> SparseTensor:
        return self.decode(self.encode(x, extra), head)


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


__all__ = ["NUM_LEVELS", "MINKUNET_PRESETS", "BasicBlock", "MinkUNet", "MinkUNetConfig",
           "count_parameters", "make_layer", "minkunet_config"]
