"""Configuration of the 2D-3D semantic segmentation network (``SemanticReconNet``) and presets.

``network_config(name, **overrides)`` returns a ``NetworkConfig``:

* ``paper``: the paper's implementation details (section V): semantic images 240x320, ResNet-18
  pyramid channels 512/256/128/96 (L1..L4, coarse to fine), DoT channels 256/128/128/96, 5 cm
  voxels, MinkUNet34C 3D branch, 20 ScanNet classes;
* ``mid``: a CPU-sized middle (ResNet-18 at half width, MinkUNet14-like at half width);
* ``tiny``: for tests and CPU training on a 2-core machine (48x64 images, 10 cm voxels);
* ``small``: tiny's widths at 5 cm voxels and 120x160 images;
* ``small-fine``: ``small`` with the finest-level route of the views on (``SPBlockConfig.fine_route``,
  beyond the paper); ``small-fine-pts`` reads the views at the mesh vertices there;
* ``small-const``, ``small-fine-pts-const``: the same with ``MinkUNetConfig.constant_input`` (a
  channel of ones beside the colour, so the 3D branch can learn from geometry);
  ``small-fine-pts-h``: ``small-fine-pts`` with ``MinkUNetConfig.height_input`` (each voxel's
  height above the floor beside its colour); ``small-fine-pts-wide``: ``small-fine-pts`` with
  ``mid``'s wider 3D branch;
* a ``-3d`` suffix (``paper-3d``, ...) gives the same network's 3D branch alone (MinkUNet, no
  SP-Block), the ablation baseline.

Level indexing, used throughout: the paper's pyramid levels L1..L4 run coarse to fine (image
strides 32, 16, 8, 4); L_i is fused into the MinkUNet encoder level ``l = 5 - i`` (tensor
stride 2**l = 16, 8, 4, 2 voxels). Tuples of per-level values are in L1..L4 order.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from tasks.nn.minkunet import MinkUNetConfig, minkunet_config
from tasks.nn.resnet18_pyramid import PyramidConfig, semantic_channels

PAPER_LEVELS = (1, 2, 3, 4)
FINE_ROUTES = ("none", "head", "skip")
FINE_SAMPLINGS = ("centre", "points")
FINE_LEVEL = 0  # the key of the finest-level route's features among the SP-Block's levels


def encoder_level(paper_level: int) -> int:
    """MinkUNet encoder level (tensor stride 2**l) that pyramid level L_i is fused into."""
    if paper_level not in PAPER_LEVELS:
        raise ValueError(f"pyramid levels are 1..4, got {paper_level}")
    return 5 - paper_level


@dataclass(frozen=True)
class SPBlockConfig:
    """The SP-Block (``tasks.nn.sp_block``).

    ``voxel_size`` (m) and ``origin`` (m, 3) must be those the voxel coordinates were made with
    (``voxelize``: coordinate ``floor((p - origin) / voxel_size)``, origin 0 there).
    ``depth_tolerance``: a voxel passes view k's depth test when ``|z - D_k(u, v)| <=
    depth_tolerance * stride * voxel_size`` (stride = the level's tensor stride).
    ``min_depth`` (m): voxels nearer than this (or behind the camera) are not in front.
    ``sampling``: ``"bilinear"`` (default) or ``"nearest"`` feature sampling.
    ``alignment``: how K is scaled to a feature map: ``"resize"`` (default; the map is taken as
    the image resampled to its size: ``s = h_l / H``, ``cx' = (cx + 0.5) s - 0.5``) or
    ``"stride"`` (the receptive-field centre of pixel i of a stride-S map of zero-padded odd
    convolutions is image pixel S i: ``s = 1 / S``, ``cx' = cx s``).
    ``fine_route`` (beyond the paper, ``"none"`` in the ``paper`` preset): the views' encoded
    semantic input (the pyramid's input image, C channels) also reaches the stride-1 voxels.
    Each voxel in view k's B_k (the rule above at stride 1) takes the encoding of the pixel its
    centre projects to; over the views that see it, the mean and the max of those rows and the
    count of seeing views make ``2 C + 1`` features (0 where no view sees it), with no learned
    weights. ``"head"``: concatenated to the decoder's last features, before the 1x1
    classifier; ``"skip"``: concatenated to MinkUNet encoder level 0 (the stem output), so the
    last decoder block's 3x3x3 convolutions see it. ``fine_init`` (``"head"`` with the one-hot
    encoding only; 0: off): the classifier's weights on the route start as the NYU40 ->
    ScanNet-20 map times ``fine_init`` on the mean channels (the route's other weights 0), so
    a fresh network starts from the pixel lookup instead of learning it from the few voxels of
    each rare class. ``fine_sampling``: where the route reads the views: ``"centre"`` (the
    voxel centre, as above) or ``"points"`` (the surface points a voxel was made from, e.g. the
    TSDF mesh vertices, ``sp_block.SurfacePoints``; each point in B_k reads its own pixel, the
    mean and max run over the (point, view) pairs, the count is that of distinct seeing views).
    A voxel centre lies up to half a voxel diagonal off the surface, so near object borders it
    reads the pixel of the surface behind or beside it; on the held-out synthetic rooms the
    vertex lookup pooled per voxel scored 0.239 mIoU against 0.209 for the centre lookup
    (``benchmarks/fine_lookup.py``).
    """

    pyramid: PyramidConfig = field(default_factory=PyramidConfig)
    dot_channels: tuple[int, ...] = (256, 128, 128, 96)
    dot_layers: int = 4
    dot_kernel: int = 3
    voxel_size: float = 0.05
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    depth_tolerance: float = 1.0
    min_depth: float = 0.05
    sampling: str = "bilinear"
    alignment: str = "resize"
    bn_momentum: float = 0.1
    fine_route: str = "none"
    fine_init: float = 0.0
    fine_sampling: str = "centre"

    def __post_init__(self) -> None:
        if self.fine_sampling not in FINE_SAMPLINGS:
            raise ValueError(f"fine_sampling must be one of {FINE_SAMPLINGS}, got {self.fine_sampling!r}")
        if self.fine_route not in FINE_ROUTES:
            raise ValueError(f"fine_route must be one of {FINE_ROUTES}, got {self.fine_route!r}")
        if len(self.dot_channels) != 4:
            raise ValueError("dot_channels needs 4 entries (L1..L4)")
        if self.sampling not in ("bilinear", "nearest"):
            raise ValueError(f"sampling must be bilinear or nearest, got {self.sampling!r}")
        if self.alignment not in ("resize", "stride"):
            raise ValueError(f"alignment must be resize or stride, got {self.alignment!r}")
        if self.fine_init and self.fine_route != "head":
            raise ValueError("fine_init needs fine_route='head'")
        if self.voxel_size <= 0 or self.dot_layers < 1:
            raise ValueError("voxel_size must be > 0 and dot_layers >= 1")


@dataclass(frozen=True)
class NetworkConfig:
    """``minkunet``: the 3D branch without extra channels (``SemanticReconNet`` adds the
    SP-Block's per level). ``use_2d=False``: the 3D branch alone. ``semantic_encoding`` /
    ``num_semantic_classes``: how ``Views.from_semantic`` encodes label maps (fixes the
    pyramid's input channels)."""

    name: str = "paper"
    minkunet: MinkUNetConfig = field(default_factory=lambda: minkunet_config("minkunet34c"))
    sp_block: SPBlockConfig = field(default_factory=SPBlockConfig)
    use_2d: bool = True
    semantic_encoding: str = "onehot"
    num_semantic_classes: int = 41

    def __post_init__(self) -> None:
        want = semantic_channels(self.semantic_encoding, self.num_semantic_classes)
        if self.sp_block.pyramid.in_channels != want:
            raise ValueError(f"pyramid in_channels {self.sp_block.pyramid.in_channels} != "
                             f"{want} of the {self.semantic_encoding!r} encoding")

    @property
    def image_size(self) -> tuple[int, int]:
        return self.sp_block.pyramid.image_size

    @property
    def fine_route(self) -> str:
        """The finest-level route of the views (``"none"`` for the 3D branch alone)."""
        return self.sp_block.fine_route if self.use_2d else "none"

    @property
    def fine_channels(self) -> int:
        """Features of the finest-level route: mean and max of the C-channel encoding + count."""
        return 0 if self.fine_route == "none" else 2 * self.sp_block.pyramid.in_channels + 1

    @property
    def extra_channels(self) -> tuple[int, ...]:
        """Channels the SP-Block adds per encoder level 0..4."""
        out = [0] * 5
        if self.use_2d:
            for i, c in zip(PAPER_LEVELS, self.sp_block.dot_channels):
                out[encoder_level(i)] = c
        if self.fine_route == "skip":
            out[FINE_LEVEL] = self.fine_channels
        return tuple(out)

    @property
    def head_channels(self) -> int:
        """Channels the SP-Block adds before the classifier."""
        return self.fine_channels if self.fine_route == "head" else 0


def _preset(name: str, unet: str, width: int, pyr: tuple, dot: tuple, voxel: float,
            image: tuple, in_channels: int = 3, num_classes: int = 20,
            fine_route: str = "none", fine_init: float = 0.0, fine_sampling: str = "centre",
            constant_input: bool = False, height_input: float = 0.0) -> NetworkConfig:
    return NetworkConfig(
        name=name,
        minkunet=minkunet_config(unet, in_channels=in_channels, num_classes=num_classes,
                                 constant_input=constant_input, height_input=height_input),
        sp_block=SPBlockConfig(pyramid=PyramidConfig(in_channels=semantic_channels("onehot"),
                                                     base_width=width, channels=pyr,
                                                     image_size=image),
                               dot_channels=dot, voxel_size=voxel, fine_route=fine_route,
                               fine_init=fine_init, fine_sampling=fine_sampling))


def _small_fine(name: str, route: str, init: float, sampling: str = "centre",
                constant_input: bool = False, height_input: float = 0.0) -> NetworkConfig:
    return _preset(name, "tiny", 8, (32, 24, 16, 16), (24, 16, 16, 12), 0.05, (120, 160),
                   fine_route=route, fine_init=init, fine_sampling=sampling,
                   constant_input=constant_input, height_input=height_input)


NETWORK_PRESETS: dict[str, NetworkConfig] = {
    "paper": _preset("paper", "minkunet34c", 64, (512, 256, 128, 96), (256, 128, 128, 96),
                     0.05, (240, 320)),
    "mid": _preset("mid", "mid", 32, (128, 64, 48, 32), (64, 48, 48, 32), 0.05, (240, 320)),
    "tiny": _preset("tiny", "tiny", 8, (32, 24, 16, 16), (24, 16, 16, 12), 0.1, (48, 64)),
    # the shipped CPU checkpoint: tiny's widths at the paper's 5 cm voxels and 120x160 images
    # (the demo's 640x480 over 4 per side; tiny's 48x64 is over 10)
    "small": _preset("small", "tiny", 8, (32, 24, 16, 16), (24, 16, 16, 12), 0.05, (120, 160)),
    # small + the views' encoding at the finest voxels (beyond the paper): before the classifier,
    # its weights there started at the NYU40 -> ScanNet-20 map (small-fine); the same from random
    # weights (small-fine-rand); into the last decoder block (small-fine-skip)
    "small-fine": _small_fine("small-fine", "head", 4.0),
    "small-fine-rand": _small_fine("small-fine-rand", "head", 0.0),
    "small-fine-skip": _small_fine("small-fine-skip", "skip", 0.0),
    # small-fine with the route reading the views at the surface points (mesh vertices)
    "small-fine-pts": _small_fine("small-fine-pts", "head", 4.0, "points"),
    # the same with a channel of ones beside the colour (MinkUNetConfig.constant_input), so the
    # 3D branch sees occupancy itself, not only occupancy times centred colour
    "small-const": _preset("small-const", "tiny", 8, (32, 24, 16, 16), (24, 16, 16, 12), 0.05,
                           (120, 160), constant_input=True),
    "small-fine-pts-const": _small_fine("small-fine-pts-const", "head", 4.0, "points", True),
    # small-fine-pts with each voxel's height above the floor beside its colour
    # (MinkUNetConfig.height_input, the 5 cm voxel size)
    "small-fine-pts-h": _small_fine("small-fine-pts-h", "head", 4.0, "points", height_input=0.05),
    # small-fine-pts with mid's 3D branch (MinkUNet widths 16-128 instead of 8-32)
    "small-fine-pts-wide": _preset("small-fine-pts-wide", "mid", 8, (32, 24, 16, 16),
                                   (24, 16, 16, 12), 0.05, (120, 160), fine_route="head",
                                   fine_init=4.0, fine_sampling="points"),
}


def network_config(name: str, **overrides) -> NetworkConfig:
    """A preset by name (``paper``, ``mid``, ``tiny``, ``small``, ``small-fine``, ...; ``-3d``
    suffix: 3D branch only; then ``-sn``: the 3D branch's norms per scene, ``MinkUNetConfig.norm
    = "scene"``, e.g. ``small-fine-3d-sn``), fields overridden by keyword (e.g.
    ``minkunet=minkunet_config("minkunet18a")``)."""
    key = name.lower()
    scene_norm = key.endswith("-sn")
    base = key[:-3] if scene_norm else key
    three_d = base.endswith("-3d")
    base = base[:-3] if three_d else base
    if base not in NETWORK_PRESETS:
        raise KeyError(f"unknown network preset {name!r}; have "
                       f"{sorted(NETWORK_PRESETS)} (and their -3d, -sn and -3d-sn variants)")
    cfg = replace(NETWORK_PRESETS[base], name=key)
    if three_d:
        cfg = replace(cfg, use_2d=False)
    if scene_norm:
        cfg = replace(cfg, minkunet=replace(cfg.minkunet, norm="scene"))
    return replace(cfg, **overrides)


__all__ = ["FINE_LEVEL", "FINE_ROUTES", "FINE_SAMPLINGS", "NETWORK_PRESETS", "PAPER_LEVELS", "NetworkConfig", "SPBlockConfig", "encoder_level",
           "network_config"]
