"""Data types of the semantic object map (``tasks.segmentation.semantic_map``): parameters, objects, masks,
voxel keys. Split from the map so each file stays readable; import them from either module."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from tasks.geometry.camera import PinholeCamera
from tasks.segmentation.view_quality import ViewQualityParams

VERSION = "2"

_OFF = 1 << 20  # voxel keys pack (ix, iy, iz) + 2^20 in 21 bits each (+-52 km at 5 cm)


@dataclass(frozen=True)
class PropagationParams:
    """Thresholds and steps of the semantic object map (see the module docstring).

    The paper's t_iou / t_p1 / t_p2 = 0.4 / 0.9 / 0.7. Weights: ``initial_weight`` 1.0, steps
    0.1, capped at 1.5. ``prob_gain`` 0.5 (paper rule): a reconfirmation halves 1 - p.
    ``min_segment_px`` (20): smaller segments (valid-depth pixels in R*) never touch the map.
    The defaults of ``rule`` ("evidence"), ``view_discount`` (1), ``iou_domain`` ("known"),
    ``support`` ("detection"), ``unsupported`` ("detection"), ``stuff_classes`` and
    ``t_create`` (0.2), ``fill_from_map`` and ``fill_segment_share`` (0.5) are the tuning on the
    synthetic benchmark (``benchmarks/masks.py``,
    seeds 100-104, simulated segmenter v1 at its default strength; see its printout).
    ``unsupported="detection"``: a detection that R* keeps fewer than ``min_segment_px``
    valid-depth pixels of (no geometric support: glass panes, thin chair legs, noisy depth)
    reaches the map through its R_rgb pixels with valid depth instead of being left out with
    its own class ("drop", the paper); with it, ``t_create`` 0.3 -> 0.2 lets objects seen only
    in partial views (a window the camera never sees whole) start from their best view.
    ``fill_from_map`` / ``fill_segment_share`` were chosen on seeds 100-104 with the simulated
    detector restricted to a COCO-80 label space (``benchmarks/masks.py --coco``, which labels ~23 %
    of the pixels, as a COCO model does on real rooms): final-pass 2D mIoU 31.8 (no fill) / 32.5
    (the whole o_i^rp) / 34.5 (share 0.25) / 34.6 (0.5), 3D 28.6 / 27.4 / 28.5 / 28.6; filling the
    whole o_i^rp paints the surface around objects and costs 3D mIoU and AP50 (35.2 -> 26.3). With
    the full label space: 59.7 / 60.9 / - / 60.5.
    ``PropagationParams.paper()`` gives the paper's rules as written (fixed classes, raw
    probabilities, plain IoU, masks on R*, unsupported detections dropped).
    """

    voxel_size_m: float = 0.05
    t_iou: float = 0.4
    t_p1: float = 0.9
    t_p2: float = 0.7
    initial_weight: float = 1.0
    weight_up: float = 0.1
    weight_down: float = 0.1
    max_weight: float = 1.5
    prob_gain: float = 0.5
    min_segment_px: int = 20
    rule: str = "evidence"  # "paper" | "evidence"
    t_create: float = 0.2  # rule "evidence": p~ needed to start an object
    num_classes: int = 20  # rule "evidence": C of the likelihood
    merge_duplicates: bool = True
    view_discount: float = 1.0
    view: ViewQualityParams = ViewQualityParams()
    stuff_classes: tuple = (1, 2, 22)  # wall, floor, ceiling: never "seen whole", not discounted
    iou_domain: str = "known"  # "all" (paper) | "known"
    min_known_share: float = 0.25
    support: str = "detection"  # "filtered" (paper) | "detection"
    fill_from_map: bool = True  # unlabelled pixels inside a confident object's o_i^rp take its class
    fill_segment_share: float = 0.5  # ... only in R_d segments o_i^rp covers more of than this (0: anywhere)
    min_confirmations: int = 0  # corrections only by objects reconfirmed this often
    extend_on_correction: bool = False  # rule "paper"
    min_observations: int = 2  # final pass
    t_contain: float = 0.6  # final pass
    unsupported: str = "detection"  # "drop" (paper) | "detection"
    min_depth_m: float = 0.1
    max_depth_m: float = 0.0  # 0 = no upper limit

    def __post_init__(self) -> None:
        if self.voxel_size_m <= 0:
            raise ValueError(f"voxel_size_m must be positive, got {self.voxel_size_m}")
        if not 0 <= self.fill_segment_share < 1:
            raise ValueError(f"fill_segment_share must be in [0, 1), got {self.fill_segment_share}")
        if not (0 <= self.t_iou < 1 and 0 <= self.t_p2 and 0 <= self.t_p1 <= 1):
            raise ValueError("need 0 <= t_iou < 1, t_p2 >= 0 and 0 <= t_p1 <= 1")
        if not 0 < self.prob_gain <= 1 or self.weight_up < 0 or self.weight_down < 0:
            raise ValueError("need 0 < prob_gain <= 1 and non-negative weight steps")
        for name, allowed in (("rule", ("paper", "evidence")), ("iou_domain", ("all", "known")),
                              ("support", ("filtered", "detection")), ("unsupported", ("drop", "detection"))):
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name} must be one of {allowed}, got {getattr(self, name)!r}")

    @classmethod
    def paper(cls, **overrides) -> "PropagationParams":
        """The paper's rules as written: fixed classes, raw probabilities, plain IoU, R* output."""
        kw = dict(rule="paper", view_discount=0.0, iou_domain="all", support="filtered", t_create=0.9,
                  unsupported="drop", fill_from_map=False)
        kw.update(overrides)
        return cls(**kw)


@dataclass
class MapObject:
    """One 3D object: sorted unique voxel keys (int64), NYU40 class, probability, weight."""

    id: int
    label: int
    probability: float
    weight: float
    keys: np.ndarray
    created_at: int
    observations: int = 1
    confirmations: int = 0
    conflicts: int = 0
    evidence: dict = field(default_factory=dict)  # rule "evidence": class -> log-odds

    def voxel_centres(self, voxel_size_m: float) -> np.ndarray:
        """(N, 3) world coordinates (metres) of the object's voxel centres."""
        return (unpack_keys(self.keys).astype(np.float64) + 0.5) * voxel_size_m


def evidence_log_odds(p: float, num_classes: int) -> float:
    """The log-odds a view of class c with reliability ``p`` adds to c (rule "evidence"). Naive
    Bayes: such a view says c with probability r and each of the other C - 1 classes with
    (1 - r) / (C - 1); against an unseen class only c moves."""
    C = num_classes
    r = float(np.clip(p, 0.05, 0.99))
    return float(np.log(r * (C - 1) / (1.0 - r)))


def update_posterior(o: MapObject, num_classes: int) -> None:
    """``o``'s class and probability from its evidence (the classes never seen at log-odds 0)."""
    top = max(o.evidence.values())
    unseen = max(num_classes - len(o.evidence), 0)
    z = sum(np.exp(e - top) for e in o.evidence.values()) + unseen * np.exp(-top)
    o.label = int(max(o.evidence, key=lambda k: (o.evidence[k], -k)))
    o.probability = float(1.0 / z)


@dataclass
class ConsistentMasks:
    """One keyframe's consistent segmentation: ``labels`` (H, W) uint16 NYU40 (0 = unlabelled),
    ``instances`` (H, W) int32 map object ids (0 = none), ``probability`` (H, W) float32 and
    ``stats`` counts (segments, matched, corrected, created, conflicts, merged, removed, filled_px)."""

    labels: np.ndarray
    instances: np.ndarray
    probability: np.ndarray
    stats: dict = field(default_factory=dict)


def pack_keys(ijk: np.ndarray) -> np.ndarray:
    """int64 keys of integer voxel coordinates (N, 3)."""
    a = np.asarray(ijk, np.int64) + _OFF
    if a.size and (a.min() < 0 or a.max() >= 2 * _OFF):
        raise ValueError("voxel coordinates out of the packable range (+-2^20 voxels)")
    return (a[:, 0] << 42) | (a[:, 1] << 21) | a[:, 2]


def unpack_keys(keys: np.ndarray) -> np.ndarray:
    k = np.asarray(keys, np.int64)
    m = (1 << 21) - 1
    return np.stack([(k >> 42) & m, (k >> 21) & m, k & m], axis=1) - _OFF


def pixel_voxel_keys(depth: np.ndarray, pose: np.ndarray, camera: PinholeCamera,
                     params: PropagationParams = PropagationParams()) -> np.ndarray:
    """(H, W) int64 voxel key of every pixel's back-projected world point, -1 where depth is invalid."""
    camera.check_image(depth, "semantic_map")
    z = np.asarray(depth, np.float64)
    valid = np.isfinite(z) & (z >= params.min_depth_m)
    if params.max_depth_m > 0:
        valid &= z <= params.max_depth_m
    keys = np.full(z.shape, -1, np.int64)
    v, u = np.nonzero(valid)
    if v.size:
        zz = z[v, u]
        pc = np.stack([(u - camera.cx) / camera.fx * zz, (v - camera.cy) / camera.fy * zz, zz], axis=1)
        keys[v, u] = pack_keys(np.floor((pc @ pose[:3, :3].T + pose[:3, 3]) / params.voxel_size_m))
    return keys
