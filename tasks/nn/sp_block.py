"""The SP-Block (semantic projection block) and the fused 2D-3D network ``SemanticReconNet``.

For V views (``Views``: encoded semantic images, label maps R*_k, camera-to-world poses,
intrinsics K at the image resolution, optional depth) the SP-Block

(a) runs ``ResNet18Pyramid`` on the images: levels L1..L4 (image strides 32, 16, 8, 4);
(b) projects level L_i into the voxels of MinkUNet encoder level ``l = 5 - i`` (tensor stride
    ``s = 2**l`` = 16, 8, 4, 2), at that level's own coordinates, so the work per level is its
    voxel count. A voxel with coordinate ``c`` (a multiple of ``s``, finest-voxel units) covers
    finest voxels ``[c, c + s)`` per axis; its centre is ``origin + (c + s/2) * voxel_size``
    (the inverse of ``voxelize``'s ``floor``). The centre goes world -> camera with
    ``inverse(pose)`` and is projected with K at the image resolution (``u = fx x/z + cx``,
    pixel centres at integers, pixel ``round(u)``). It is in view k's B_k when it is
    - in front: ``z > min_depth``;
    - inside the image: ``0 <= round(u) < W``, ``0 <= round(v) < H``;
    - on a segmented pixel: ``labels_k[round(v), round(u)] > 0`` (R*_k, the paper's AND);
    - passing the depth test (when depth is given): ``D_k > 0`` there and
      ``|z - D_k| <= depth_tolerance * s * voxel_size`` (occluded voxels, behind another
      surface, fail; invalid depth fails; no depth given: no depth test).
    Features of B_k voxels are sampled from the level's map at ``u' = fx' x/z + cx'`` with K
    scaled to the map (``SPBlockConfig.alignment``; default ``cx' = (cx + 0.5) s - 0.5``,
    ``s = map width / image width``), bilinearly (default; clamped to the map, exact at pixel
    centres) or at the nearest pixel.
(c) The per-view volumes of a level, the paper's N x C x V, are kept sparse: the B_k voxels of
    all views stacked as batch items of one sparse tensor (batch index = view index), so DoT's
    four SubMConv3d + BN + ReLU layers run on each view's visible voxels, without mixing views.
    A sparse max-pool over views (``segment_max`` by voxel row) then gives each voxel the
    channel-wise max over the views whose B_k holds it; voxels that no view sees get 0 (DoT ends
    with a ReLU, so this equals a max that counts unseeing views as 0).

Relation to the paper's ``F^V = sum_v sum_l DoT(F^{v,l})``: views are aggregated with the max
(the text: "a sparse max-pooling layer ... to aggregate feature volumes from different views"),
not a sum, which also keeps the scale independent of V; levels are not summed but kept
separate, each concatenated to its matching encoder level (the text: "corresponding levels of
encoders' features F_3D ... and F^V ... fused by a concatenation"), since the levels live on
different voxel grids.

(c') The finest-level route (``SPBlockConfig.fine_route``, beyond the paper, off in the ``paper``
    preset): the views' encoded semantic images (the pyramid's input, C channels) are projected
    into the stride-1 voxels with the same B_k rule (at stride 1: depth tolerance
    ``depth_tolerance * voxel_size``); a voxel in B_k takes the row of the pixel ``round(u),
    round(v)`` its centre projects to (the pixel the label test read). Over the views seeing a
    voxel, the mean and the max of those rows and the count of seeing views give ``2 C + 1``
    features; voxels no view sees get 0. With ``fine_sampling="points"`` the voxel's surface
    points (``SurfacePoints``: the mesh vertices it was made from) are projected instead of its
    centre, and mean / max run over the (point, view) pairs. No learned weights: the route
    hands the classifier (``"head"``) or the last decoder block (``"skip"``) what a pixel
    lookup would read. It is level ``FINE_LEVEL`` (0) in the stages' dicts.

(d) ``SemanticReconNet(config)``: MinkUNet + SP-Block; ``forward(x, views)`` -> per-voxel
logits (a ``SparseTensor`` on ``x``'s coordinates). ``config.use_2d=False`` builds the 3D
branch alone (no SP-Block parameters).

(e) Stages, so the flow can cache each (``flows/network_steps.py``); ``forward`` is exactly their
composition (``tests/nn/test_sp_block_stages.py``): ``SPBlock.feature_pyramid(views)`` (maps
L1..L4 per view) -> ``SPBlock.project(x, views, fmaps, origin)`` (per encoder level: B_k rows,
view index, sampled features) -> ``SPBlock.fuse(x, volumes)`` (per level: DoT + max over views,
one row per voxel) -> ``SPBlock.extras`` + ``SemanticReconNet.decode(x, extra)`` (MinkUNet ->
logits). Each stage needs only ``x``'s coordinates and the previous stage's tensors; the coarse
coordinate sets are rebuilt identically in a fresh ``CoordinateManager``. ``origin`` (m) is that
of ``x``'s voxel coordinates when they were not made from ``config.origin``.
"""

from __future__ import annotations

import torch
from torch import nn

from tasks.segmentation.labels import SCANNET20_IDS
from tasks.nn.minkunet import MinkUNet
from tasks.nn.network_config import (FINE_LEVEL, PAPER_LEVELS, NetworkConfig, SPBlockConfig,
                                     encoder_level, network_config)
from tasks.nn.resnet18_pyramid import ResNet18Pyramid
from tasks.nn.sparse import (SparseBatchNorm, SparseReLU, SparseTensor, SubMConv3d,
                             segment_max)
from tasks.nn.views import (SurfacePoints, Views, project_to_view, sample_features,  # noqa: F401
                            scale_intrinsics, voxel_centres)  # re-exported: callers import them here


class SPBlock(nn.Module):
    """``forward(x, views) -> {encoder level l: SparseTensor (N_l, dot_channels) on x's
    coordinates at stride 2**l}`` for l = 4, 3, 2, 1 (pyramid L1..L4) and, with the finest-level
    route, l = 0 (stride 1, ``2 C + 1`` channels, see (c') of the module docstring), in ``x``'s
    ``CoordinateManager`` (the coarse coordinate sets are made there, once, exactly as the
    MinkUNet encoder's strided convolutions make them).

    A level whose B_k hold no (voxel, view) pair, or only one in training mode (BatchNorm needs
    two), contributes zeros. Memory per level: the level's voxels times V for the masks (one
    view at a time) and the (voxel, view) pairs in B_k times the channels for DoT.
    """

    def __init__(self, config: SPBlockConfig | None = None) -> None:
        super().__init__()
        cfg = config or SPBlockConfig()
        self.config = cfg
        self.pyramid = ResNet18Pyramid(cfg.pyramid)
        self.dot = nn.ModuleList()
        for c_in, c_out in zip(cfg.pyramid.channels, cfg.dot_channels):
            mods = []
            for j in range(cfg.dot_layers):
                mods += [SubMConv3d(c_in if j == 0 else c_out, c_out, cfg.dot_kernel),
                         SparseBatchNorm(c_out, momentum=cfg.bn_momentum, inplace=True),
                         SparseReLU(inplace=True)]  # in place: each reads a fresh output
            self.dot.append(nn.Sequential(*mods))

    def feature_intrinsics(self, K: torch.Tensor, image_hw, feature_hw, stride: int
                           ) -> torch.Tensor:
        """K (V, 3, 3) at the image resolution -> at a ``stride`` feature map's resolution."""
        if self.config.alignment == "stride":
            return scale_intrinsics(K, 1.0 / stride, 1.0 / stride, "stride")
        return scale_intrinsics(K, feature_hw[1] / image_hw[1], feature_hw[0] / image_hw[0])

    def volume(self, coords: torch.Tensor, stride: int, fmaps: torch.Tensor, views: Views,
               image_stride: int, origin=None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The level's per-view volume (the paper's N x C x V, sparse): ``rows`` (M,) voxel row
        in ``coords``, ``view`` (M,) view index, ``feats`` (M, C) sampled features, one entry
        per (voxel, view) pair in B_k. ``fmaps`` (V, C, h, w) are the level's maps; ``origin``
        (m) that of the voxel coordinates (None: the config's)."""
        cfg = self.config
        centres = voxel_centres(coords, stride, cfg.voxel_size,
                                cfg.origin if origin is None else origin)
        Kf = self.feature_intrinsics(views.intrinsics.double(), views.image_size,
                                     fmaps.shape[-2:], image_stride)
        tol = cfg.depth_tolerance * stride * cfg.voxel_size
        rows, view, feats = [], [], []
        for k in range(len(views)):
            sel = (coords[:, 0] == views.batch[k]).nonzero(as_tuple=True)[0]
            with torch.no_grad():
                depth = None if views.depth is None else views.depth[k]
                idx, cam = project_to_view(centres[sel], views.poses[k], views.intrinsics[k],
                                           views.labels[k], depth, tol, cfg.min_depth)
            u = Kf[k, 0, 0] * cam[:, 0] / cam[:, 2] + Kf[k, 0, 2]
            v = Kf[k, 1, 1] * cam[:, 1] / cam[:, 2] + Kf[k, 1, 2]
            rows.append(sel[idx])
            view.append(torch.full_like(idx, k))
            feats.append(sample_features(fmaps[k], u, v, cfg.sampling))
        if not rows:
            empty = torch.zeros(0, dtype=torch.long, device=coords.device)
            return empty, empty, fmaps.new_zeros((0, fmaps.shape[1]))
        return torch.cat(rows), torch.cat(view), torch.cat(feats)

    def fine_volume(self, coords: torch.Tensor, views: Views, origin=None,
                    surface: "SurfacePoints | None" = None
                    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The finest-level route's per-view volume: (rows, view, feats) as ``volume``, for the
        stride-1 voxels ``coords``, ``feats`` (M, C) the encoded image's pixel at ``round(u),
        round(v)`` (the pixel B_k's label test read). The positions projected are the voxel
        centres, or with ``fine_sampling="points"`` and a ``surface`` its points (a voxel may
        then appear several times per view, once per point in B_k)."""
        cfg = self.config
        if cfg.fine_sampling == "points" and surface is not None:
            positions, owner = surface.points.double(), surface.rows
        else:
            positions = voxel_centres(coords, 1, cfg.voxel_size, cfg.origin if origin is None else origin)
            owner = torch.arange(len(coords), device=coords.device)
        batch_of = coords[owner, 0]
        K = views.intrinsics.double()
        rows, view, feats = [], [], []
        for k in range(len(views)):
            sel = (batch_of == views.batch[k]).nonzero(as_tuple=True)[0]
            depth = None if views.depth is None else views.depth[k]
            idx, cam = project_to_view(positions[sel], views.poses[k], K[k], views.labels[k], depth,
                                       cfg.depth_tolerance * cfg.voxel_size, cfg.min_depth)
            u = torch.floor(K[k, 0, 0] * cam[:, 0] / cam[:, 2] + K[k, 0, 2] + 0.5).long()
            v = torch.floor(K[k, 1, 1] * cam[:, 1] / cam[:, 2] + K[k, 1, 2] + 0.5).long()
            rows.append(owner[sel[idx]])
            view.append(torch.full_like(idx, k))
            feats.append(views.images[k][:, v, u].t())
        if not rows:
            empty = torch.zeros(0, dtype=torch.long, device=coords.device)
            return empty, empty, views.images.new_zeros((0, views.images.shape[1]))
        return torch.cat(rows), torch.cat(view), torch.cat(feats)

    @staticmethod
    def fine_pool(rows: torch.Tensor, view: torch.Tensor, feats: torch.Tensor, n: int) -> torch.Tensor:
        """(n, 2 C + 1): per voxel the mean and the max of its (point, view) rows and the count
        of distinct seeing views; 0 for voxels no view sees."""
        total = feats.new_zeros((n, feats.shape[1])).index_add_(0, rows, feats)
        pairs = feats.new_zeros(n).index_add_(0, rows, feats.new_ones(len(rows)))
        mean = total / pairs.clamp(min=1).unsqueeze(1)
        num_views = int(view.max()) + 1 if len(view) else 1
        seeing = torch.unique(rows * num_views + view)  # distinct (voxel, view) pairs
        count = feats.new_zeros(n).index_add_(0, seeing // num_views, feats.new_ones(len(seeing)))
        return torch.cat([mean, segment_max(feats, rows, n), count.unsqueeze(1)], dim=1)

    # The forward pass in stages, each cacheable on its own (flows/network_steps.py); forward()
    # is their composition. Levels are keyed by encoder level l = 4, 3, 2, 1 (pyramid L1..L4).
    def level_strides(self, x: SparseTensor) -> dict[int, int]:
        """Tensor stride of encoder levels 1..4, their coordinate sets made in ``x``'s manager
        exactly as the MinkUNet encoder's strided convolutions make them."""
        if x.stride != 1:
            raise ValueError("the SP-Block needs the voxel tensor at stride 1")
        strides, s = {}, 1
        for lvl in range(1, 5):
            s = x.manager.downsample(s, 2)
            strides[lvl] = s
        return strides

    def feature_pyramid(self, views: Views, dtype=torch.float32) -> list[torch.Tensor] | None:
        """Stage 1: maps L1..L4, each (V, C_i, h_i, w_i); None without views."""
        if views is None or len(views) == 0:
            return None
        return self.pyramid(views.images.to(dtype))

    @property
    def levels(self) -> tuple[int, ...]:
        """The keys of the stages' dicts: encoder levels 4, 3, 2, 1 (pyramid L1..L4), then
        ``FINE_LEVEL`` (0) when the finest-level route is on."""
        fine = (FINE_LEVEL,) if self.config.fine_route != "none" else ()
        return (*(encoder_level(i) for i in PAPER_LEVELS), *fine)

    def project(self, x: SparseTensor, views: Views, fmaps: list[torch.Tensor], origin=None,
                surface: "SurfacePoints | None" = None
                ) -> dict[int, tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
        """Stage 2: per encoder level, ``volume``'s (rows into the level's coordinates, view
        index, sampled features) of the (voxel, view) pairs in B_k; level 0 (the finest-level
        route, when on): ``fine_volume``'s (reading ``surface`` with ``fine_sampling="points"``)."""
        strides = self.level_strides(x)
        out = {}
        for i, img_stride in zip(PAPER_LEVELS, self.pyramid.strides):
            lvl = encoder_level(i)
            s = strides[lvl]
            out[lvl] = self.volume(x.manager.coords(s), s, fmaps[i - 1], views, img_stride, origin)
        if FINE_LEVEL in self.levels:
            out[FINE_LEVEL] = self.fine_volume(x.coords, views, origin, surface)
        return out

    def fuse(self, x: SparseTensor, volumes: dict | None) -> dict[int, torch.Tensor]:
        """Stage 3 (DoT + max over views): per encoder level, features (N_l, dot_channels) of
        every voxel of the level; zeros where no view sees it (or ``volumes`` is None); level 0
        (the finest-level route, when on): ``fine_pool`` of its volume, (N, 2 C + 1)."""
        strides = self.level_strides(x)
        out = {}
        for i, dot, c_out in zip(PAPER_LEVELS, self.dot, self.config.dot_channels):
            lvl = encoder_level(i)
            s = strides[lvl]
            coords = x.manager.coords(s)
            n = coords.shape[0]
            pooled = x.feats.new_zeros((n, c_out))
            if volumes is not None:
                rows, view, feats = volumes[lvl]
                if rows.numel() >= 2 or (rows.numel() == 1 and not self.training):
                    stacked = torch.cat([view.unsqueeze(1), coords[rows, 1:]], dim=1)
                    y = dot(SparseTensor(feats.to(x.feats.dtype), stacked, stride=s))
                    pooled = segment_max(y.feats, rows, n)
            out[lvl] = pooled
        if FINE_LEVEL in self.levels:
            n, c = x.coords.shape[0], 2 * self.config.pyramid.in_channels + 1
            if volumes is None:
                out[FINE_LEVEL] = x.feats.new_zeros((n, c))
            else:
                rows, view, feats = volumes[FINE_LEVEL]
                out[FINE_LEVEL] = self.fine_pool(rows, view, feats.to(x.feats.dtype), n)
        return out

    def extras(self, x: SparseTensor, pooled: dict[int, torch.Tensor]) -> dict[int, SparseTensor]:
        """The fused features as ``SparseTensor``s on ``x``'s coordinate sets (MinkUNet's
        ``extra``)."""
        strides = {**self.level_strides(x), FINE_LEVEL: 1}
        return {lvl: SparseTensor(f, stride=strides[lvl], manager=x.manager)
                for lvl, f in pooled.items()}

    def forward(self, x: SparseTensor, views: Views | None, origin=None,
                surface: "SurfacePoints | None" = None) -> dict[int, SparseTensor]:
        fmaps = self.feature_pyramid(views, x.feats.dtype)
        volumes = None if fmaps is None else self.project(x, views, fmaps, origin, surface)
        return self.extras(x, self.fuse(x, volumes))


class SemanticReconNet(nn.Module):
    """MinkUNet (``unet``) + SP-Block (``sp_block``, None for the 3D branch alone).

    ``forward(x, views=None)``: ``x`` voxels at stride 1 with colour (and optional normal)
    features (``config.minkunet.in_channels``), coordinates made with
    ``config.sp_block.voxel_size`` / ``origin``; returns logits (N, num_classes) as a
    ``SparseTensor`` on ``x``'s coordinates. Without views (or none seeing a voxel) the
    SP-Block contributes zeros.
    """

    def __init__(self, config: NetworkConfig | str = "paper") -> None:
        super().__init__()
        cfg = network_config(config) if isinstance(config, str) else config
        self.config = cfg
        self.unet = MinkUNet(cfg.minkunet.with_extra(cfg.extra_channels,
                                                     head_channels=cfg.head_channels))
        self.sp_block = SPBlock(cfg.sp_block) if cfg.use_2d else None
        if cfg.head_channels and cfg.sp_block.fine_init:
            self._init_fine_head(cfg.sp_block.fine_init)

    def _init_fine_head(self, scale: float) -> None:
        """The classifier's weights on the finest-level route: ``scale`` from the mean channel
        of each NYU40 id to its ScanNet-20 train id, 0 elsewhere (``SPBlockConfig.fine_init``)."""
        cfg = self.config
        if cfg.semantic_encoding != "onehot":
            raise ValueError("fine_init needs the onehot semantic encoding")
        base = cfg.minkunet.planes[7]
        with torch.no_grad():
            kernel = self.unet.final.kernel  # (1, C_in, num_classes)
            kernel[:, base:] = 0
            for train_id, nyu40 in enumerate(SCANNET20_IDS[:cfg.minkunet.num_classes]):
                if nyu40 < cfg.num_semantic_classes:
                    kernel[0, base + nyu40, train_id] = scale

    def forward(self, x: SparseTensor, views: Views | None = None, origin=None,
                surface: "SurfacePoints | None" = None) -> SparseTensor:
        """``origin``: of ``x``'s voxel coordinates (None: ``config.sp_block.origin``);
        ``surface``: the points ``x``'s voxels were made from (read by the finest-level route
        with ``fine_sampling="points"``; None: the voxel centres are read)."""
        extra = None
        if self.sp_block is not None:
            extra = self.sp_block(x, views, origin, surface)
        return self.decode(x, extra)

    def decode(self, x: SparseTensor, extra: dict[int, SparseTensor] | None) -> SparseTensor:
        """Stage 4: MinkUNet on ``x`` with the SP-Block's fused features (None: 3D alone); with
        ``fine_route="head"`` level 0 goes before the classifier, with ``"skip"`` to encoder
        level 0."""
        head = None
        if extra is not None and self.config.fine_route == "head":
            extra = dict(extra)
            head = extra.pop(FINE_LEVEL)
        return self.unet(x, extra, head)


__all__ = ["SPBlock", "SemanticReconNet", "SurfacePoints", "Views", "project_to_view", "sample_features",
           "scale_intrinsics", "voxel_centres"]
