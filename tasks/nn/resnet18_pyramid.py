"""ResNet-18 feature pyramid over semantic images (the SP-Block's 2D branch), pure torch.

``ResNet18`` re-implements torchvision's ``resnet18`` with its parameter names (``conv1``,
``bn1``, ``layer1..layer4`` of two ``BasicBlock``s each with ``conv1``/``bn1``/``conv2``/``bn2``
and, in the first block of layers 2..4, ``downsample.0`` (1x1 conv, stride 2) / ``downsample.1``
(BN)); the classifier ``fc`` exists only with ``with_fc=True``. With ``base_width=64`` and
``in_channels=3`` its state-dict keys and shapes are torchvision's, so an ImageNet file loads
with ``ResNet18Pyramid.load_torchvision`` (strict on every backbone key; ``fc.*`` dropped;
``conv1`` adapted when the input is not RGB). torchvision itself is not needed.

``ResNet18Pyramid`` adds FPN-style lateral 1x1 convs, top-down 1x1 convs + bilinear upsampling
and a 3x3 conv + BN + ReLU per level, returning four maps in the paper's level order L1..L4,
coarse to fine: strides 32, 16, 8, 4 of the image (8x10, 15x20, 30x40, 60x80 for the paper's
240x320 input) with ``channels`` (512, 256, 128, 96) by default.

Semantic image encoding (``encode_semantic_image``), the network's 2D input:

* ``"onehot"``: ``num_classes`` one-hot channels of the label map R*_k (channel 0 =
  unlabelled; ids outside [0, num_classes) count as 0) followed by the probability map R_p:
  ``num_classes + 1`` channels (42 for NYU40). A learned embedding of the class map is the same
  thing as the first (linear) convolution applied to the one-hot channels, so no separate
  embedding layer is used.
* ``"palette"``: the ScanNet NYU40 palette colour of each label (``tasks.segmentation.labels``) in [0, 1]
  and R_p: 4 channels (a compact encoding that keeps an RGB-like input for ImageNet weights).

R_p is taken as given (one probability per pixel, 0 where nothing was detected is natural).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from tasks.segmentation.labels import NYU40_PALETTE

PYRAMID_STRIDES = (32, 16, 8, 4)  # image stride of the paper's levels L1..L4


def semantic_channels(mode: str = "onehot", num_classes: int = 41) -> int:
    """Channels of ``encode_semantic_image``'s output."""
    if mode == "onehot":
        return num_classes + 1
    if mode == "palette":
        return 4
    raise ValueError(f"unknown semantic encoding {mode!r} (onehot or palette)")


def encode_semantic_image(labels: torch.Tensor, probs: torch.Tensor | None = None,
                          num_classes: int = 41, mode: str = "onehot") -> torch.Tensor:
    """Encode a label map (..., H, W) int and a probability map (..., H, W) float (None: 1 on
    labelled pixels) as (..., C, H, W) float32 (see module docstring for ``mode``)."""
    labels = torch.as_tensor(labels).long()
    if probs is None:
        probs = (labels > 0).float()
    probs = torch.as_tensor(probs, device=labels.device).float()
    if probs.shape != labels.shape:
        raise ValueError(f"probs {tuple(probs.shape)} != labels {tuple(labels.shape)}")
    safe = torch.where((labels >= 0) & (labels < num_classes), labels, torch.zeros_like(labels))
    if mode == "onehot":
        enc = F.one_hot(safe, num_classes).float()
    elif mode == "palette":
        pal = torch.as_tensor(NYU40_PALETTE, dtype=torch.float32, device=labels.device) / 255.0
        if num_classes > len(pal):
            raise ValueError(f"palette has {len(pal)} colours, num_classes={num_classes}")
        enc = pal[safe]
    else:
        raise ValueError(f"unknown semantic encoding {mode!r} (onehot or palette)")
    enc = torch.cat([enc, probs.unsqueeze(-1)], dim=-1)
    return enc.movedim(-1, -3).contiguous()


def conv3x3(cin: int, cout: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, 3, stride, 1, bias=False)


class BasicBlock(nn.Module):
    """torchvision's ``BasicBlock`` (same attribute names)."""

    expansion = 1

    def __init__(self, inplanes: int, planes: int, stride: int = 1,
                 downsample: nn.Module | None = None) -> None:
        super().__init__()
        self.conv1 = conv3x3(inplanes, planes, stride)
        self.bn1 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = conv3x3(planes, planes)
        self.bn2 = nn.BatchNorm2d(planes)
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class ResNet18(nn.Module):
    """torchvision ``resnet18`` trunk; ``forward`` returns the outputs of layer1..layer4
    (strides 4, 8, 16, 32; widths w, 2w, 4w, 8w with ``w = base_width``)."""

    def __init__(self, in_channels: int = 3, base_width: int = 64, with_fc: bool = False,
                 num_fc_classes: int = 1000) -> None:
        super().__init__()
        w = base_width
        self.conv1 = nn.Conv2d(in_channels, w, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(w)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        widths = (w, 2 * w, 4 * w, 8 * w)
        inplanes = w
        for i, planes in enumerate(widths, start=1):
            stride = 1 if i == 1 else 2
            down = None
            if stride != 1 or inplanes != planes:
                down = nn.Sequential(nn.Conv2d(inplanes, planes, 1, stride, bias=False),
                                     nn.BatchNorm2d(planes))
            setattr(self, f"layer{i}", nn.Sequential(BasicBlock(inplanes, planes, stride, down),
                                                     BasicBlock(planes, planes)))
            inplanes = planes
        self.widths = widths
        if with_fc:
            self.avgpool = nn.AdaptiveAvgPool2d((1, 1))
            self.fc = nn.Linear(8 * w, num_fc_classes)
        for m in self.modules():  # torchvision's initialisation
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def stem_conv(self, x: torch.Tensor) -> torch.Tensor:
        """``conv1(x)`` over the input channels that are not zero everywhere in ``x``: a one-hot
        semantic image holds the few classes its views show, and a channel that is all zero adds
        exactly nothing to the convolution (nor to the weight gradient), so it is left out. On
        the paper's 5 x 42 x 240 x 320 views it took the pyramid from 0.94 to 0.61 s of the
        forward (``benchmarks/network_profile.py``, one thread). Equal to ``conv1(x)`` up to float summation order; an
        input that needs its own gradient (never the views, which are data) takes ``conv1``."""
        if x.requires_grad:
            return self.conv1(x)
        used = torch.nonzero(x.abs().amax(dim=(0, 2, 3)) > 0).flatten()
        if len(used) == 0 or 2 * len(used) > x.shape[1]:  # dense input (palette, RGB): as it is
            return self.conv1(x)
        c = self.conv1
        return F.conv2d(x.index_select(1, used), c.weight.index_select(1, used), c.bias, c.stride,
                        c.padding, c.dilation, c.groups)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = self.maxpool(self.relu(self.bn1(self.stem_conv(x))))
        feats = []
        for i in range(1, 5):
            x = getattr(self, f"layer{i}")(x)
            feats.append(x)
        return feats


@dataclass(frozen=True)
class PyramidConfig:
    """``channels``: output channels of levels L1..L4 (coarse to fine, image strides 32..4)."""

    in_channels: int = 42
    base_width: int = 64
    channels: tuple[int, ...] = (512, 256, 128, 96)
    image_size: tuple[int, int] = (240, 320)  # (H, W) the network is meant for

    def __post_init__(self) -> None:
        if len(self.channels) != 4:
            raise ValueError("a pyramid has 4 levels")


class ResNet18Pyramid(nn.Module):
    """(V, C_in, H, W) semantic images -> [L1, L2, L3, L4] feature maps, coarse to fine."""

    def __init__(self, config: PyramidConfig | None = None) -> None:
        super().__init__()
        cfg = config or PyramidConfig()
        self.config = cfg
        self.backbone = ResNet18(cfg.in_channels, cfg.base_width)
        c_in = self.backbone.widths[::-1]  # layer4 .. layer1, matching L1 .. L4
        ch = cfg.channels
        self.lateral = nn.ModuleList(nn.Conv2d(c, p, 1) for c, p in zip(c_in, ch))
        self.top_down = nn.ModuleList(nn.Conv2d(ch[i - 1], ch[i], 1) for i in range(1, 4))
        self.smooth = nn.ModuleList(
            nn.Sequential(nn.Conv2d(p, p, 3, 1, 1, bias=False), nn.BatchNorm2d(p),
                          nn.ReLU(inplace=True)) for p in ch)

    @property
    def strides(self) -> tuple[int, ...]:
        return PYRAMID_STRIDES

    def forward(self, images: torch.Tensor) -> list[torch.Tensor]:
        c = self.backbone(images)[::-1]  # layer4 first
        out, prev = [], None
        for i in range(4):
            p = self.lateral[i](c[i])
            if prev is not None:
                td = self.top_down[i - 1](prev)
                p = p + F.interpolate(td, size=p.shape[-2:], mode="bilinear",
                                      align_corners=False)
            prev = p
            out.append(self.smooth[i](p))
        return out

    def load_torchvision(self, state: dict | str | Path, conv1: str = "adapt") -> None:
        """Load a torchvision ``resnet18`` state dict (or a file of one) into ``backbone``,
        strictly on every backbone key; ``fc.*`` ignored. ``conv1``: what to do when
        ``in_channels != 3``: ``"adapt"`` (the RGB filters' mean, repeated over the input
        channels and scaled by 3 / in_channels) or ``"skip"`` (keep the random init)."""
        if not isinstance(state, dict):
            state = torch.load(state, map_location="cpu", weights_only=True)
        state = {k: v for k, v in state.items() if not k.startswith("fc.")}
        own = self.backbone.state_dict()
        w = state.get("conv1.weight")
        if w is not None and w.shape != own["conv1.weight"].shape:
            if w.shape[0] != own["conv1.weight"].shape[0] or w.shape[2:] != (7, 7):
                raise ValueError(f"conv1.weight {tuple(w.shape)} does not fit "
                                 f"{tuple(own['conv1.weight'].shape)}")
            cin = own["conv1.weight"].shape[1]
            if conv1 == "adapt":
                state["conv1.weight"] = w.mean(1, keepdim=True).repeat(1, cin, 1, 1) * (3 / cin)
            elif conv1 == "skip":
                state["conv1.weight"] = own["conv1.weight"]
            else:
                raise ValueError(f"conv1 must be adapt or skip, got {conv1!r}")
        self.backbone.load_state_dict(state, strict=True)


__all__ = ["PYRAMID_STRIDES", "BasicBlock", "PyramidConfig", "ResNet18", "ResNet18Pyramid",
           "encode_semantic_image", "semantic_channels"]
