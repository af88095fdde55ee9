"""The ``simulated`` segmenter: a seeded corruption of the oracle with a detector's failures.

Everything is a function of (``seed``, frame index, the oracle of that frame, the frame's depth):
the same inputs give the same bytes, whatever order frames are asked in. One knob, ``strength``
s in [0, 1], scales every failure; s = 0 returns the oracle unchanged. The default s = 0.5 is
fixed with ``VERSION``: changing a default below changes the benchmark, so bump it.

Partial-view score of every ground-truth instance in the frame (``tasks.segmentation.view_quality``), from
its oracle mask and the sensor depth of THAT frame (so it changes along the sequence):

* cut: share of the mask's contour on the image border; q_cut = clip((cut - 0.1) / 0.5, 0, 1)
  (an object cut in half by a straight border has cut ~ 2 / (pi + 2) = 0.39, q_cut = 0.58);
* occlusion: share of the remaining contour where the surface ``occlusion_px`` (3) pixels outside
  is another instance nearer by more than 5 cm + 2 % of the depth (depth holes filled from the
  nearest valid pixel); q_occ = clip((occ - 0.1) / 0.6, 0, 1);
* far / small: q_far = clip((z_median - 2.5 m) / 1.5 m, 0, 1), q_small = clip(1 - area /
  (0.5 % of the image), 0, 1);
* q = max(q_cut, q_occ, q_far, q_small) in [0, 1] (0 = a full, near, unoccluded view).

Failures, per detection and frame (u ~ U(0, 1) per detection and frame; rates at s = 0.5):

* class confusion with probability p = min(1, s (0.1 + 1.6 q^2)) x susceptibility(class), the
  susceptibility being the summed weight of the class's row of ``CONFUSIONS`` (1 for furniture,
  0.15 for wall, 0 for floor / ceiling / classes without a row): at s = 0.5, 5 % for a full view,
  25 % at q = 0.5, 85 % at q = 1. The wrong class is drawn ONCE PER OBJECT from its row (seeded
  by (seed, ground-truth instance)): a detector that takes a partial bed for a sofa does so in
  every view where it errs -- the hard case for propagation. Whether it errs in a frame is
  u_t < p_t, u_t a temporally correlated uniform of the object (Gaussian knots every
  ``corr_frames`` = 10 frames, smoothstep blend): confusions come in runs that follow the
  partial-view score of each frame, not as i.i.d. flicker. A confused detection is confidently
  wrong: probability 1 - s (0.05 + 0.35 u), U(0.80, 0.975) at s = 0.5 (43 % above t_p1 = 0.9);
* probability of a correct detection: 1 - s (0.05 + 0.1 u + 0.5 q): U(0.925, 0.975) for a full
  view at s = 0.5, U(0.675, 0.725) at q = 1 (partial views are less sure when right);
* missed detection with probability s (0.1 + 0.6 q_small) (5 % .. 35 % at s = 0.5), temporally
  correlated like the confusions;
* boundary bleeding: each mask dilated by round(u 2 s R) pixels, R = 3 px per 320 px of image
  width (0-3 px at s = 0.5 and 320 wide), painted in decreasing area so small objects bleed over
  the large surfaces behind them;
* spurious detections: Poisson(2 s) per frame (1 per frame at s = 0.5), ellipses with semi-axes
  4-12 % of the width at a uniform position, a uniform class of ``SPURIOUS_CLASSES``, probability
  1 - s (0.1 + u) (U(0.45, 0.95) at s = 0.5), painted on top;
* per-pixel probability (R_p): the detection's probability x (1 - 0.3 s exp(-d / 2 px)), d the
  distance to the mask boundary.

Measured at s = 0.5 on the benchmark's keyframes (``benchmarks/masks.py``: rooms of seeds
100-104, 12 keyframes each at 320x240): 26 % of the detections of confusable classes take the
wrong class (51 % of those with probability above 0.9), 6 % of the ground-truth instances are
missed, 0.93 spurious detections per frame; the raw 2D mIoU is 0.464 (the oracle's is 1).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import cv2
import numpy as np

from tasks.segmentation.labels import NYU40_ID as L
from tasks.segmentation.segmenter_interface import SegmentationResult, frame_ground_truth, from_ground_truth
from tasks.segmentation.view_quality import ViewQualityParams, partial_view_scores

VERSION = "1"
DEFAULT_STRENGTH = 0.5

# Plausible confusions of a 2D detector, as data: NYU40 class -> ((wrong class, weight), ...).
# The weights of a row sum to the class's susceptibility (1 = as confusable as furniture).
# The paper's examples: couch <-> chair, TV <-> oven (no NYU40 oven: otherfurniture here).
CONFUSIONS: dict[int, tuple[tuple[int, float], ...]] = {
    L["wall"]: ((L["door"], 0.15),),
    L["cabinet"]: ((L["bookshelf"], 0.35), (L["counter"], 0.3), (L["dresser"], 0.15), (L["night stand"], 0.1),
                   (L["otherfurniture"], 0.1)),
    L["bed"]: ((L["sofa"], 0.8), (L["otherfurniture"], 0.2)),
    L["chair"]: ((L["sofa"], 0.8), (L["otherfurniture"], 0.2)),
    L["sofa"]: ((L["chair"], 0.7), (L["bed"], 0.3)),
    L["table"]: ((L["desk"], 0.8), (L["counter"], 0.2)),
    L["door"]: ((L["wall"], 0.7), (L["cabinet"], 0.15), (L["refridgerator"], 0.15)),
    L["window"]: ((L["picture"], 0.4), (L["curtain"], 0.4), (L["door"], 0.2)),
    L["bookshelf"]: ((L["cabinet"], 0.7), (L["shelves"], 0.3)),
    L["picture"]: ((L["window"], 0.6), (L["television"], 0.2), (L["whiteboard"], 0.2)),
    L["counter"]: ((L["cabinet"], 0.5), (L["table"], 0.3), (L["desk"], 0.2)),
    L["desk"]: ((L["table"], 0.8), (L["counter"], 0.2)),
    L["shelves"]: ((L["bookshelf"], 0.7), (L["cabinet"], 0.3)),
    L["curtain"]: ((L["window"], 0.6), (L["shower curtain"], 0.4)),
    L["dresser"]: ((L["cabinet"], 0.7), (L["night stand"], 0.3)),
    L["pillow"]: ((L["otherprop"], 0.3), (L["clothes"], 0.3)),
    L["mirror"]: ((L["picture"], 0.5), (L["window"], 0.5)),
    L["refridgerator"]: ((L["cabinet"], 0.6), (L["door"], 0.4)),
    L["television"]: ((L["picture"], 0.5), (L["otherfurniture"], 0.5)),
    L["shower curtain"]: ((L["curtain"], 1.0),),
    L["whiteboard"]: ((L["picture"], 0.5), (L["window"], 0.3), (L["television"], 0.2)),
    L["night stand"]: ((L["cabinet"], 0.5), (L["dresser"], 0.3), (L["table"], 0.2)),
    L["toilet"]: ((L["sink"], 0.5), (L["chair"], 0.5)),
    L["sink"]: ((L["toilet"], 0.4), (L["counter"], 0.3), (L["bathtub"], 0.3)),
    L["lamp"]: ((L["otherprop"], 1.0),),
    L["bathtub"]: ((L["sink"], 0.5), (L["otherfurniture"], 0.5)),
    L["otherfurniture"]: ((L["cabinet"], 0.4), (L["table"], 0.3), (L["chair"], 0.3)),
    L["otherprop"]: ((L["otherfurniture"], 0.5), (L["box"], 0.5)),
}  # fmt: skip

SPURIOUS_CLASSES = tuple(L[n] for n in (
    "cabinet", "bed", "chair", "sofa", "table", "door", "window", "bookshelf", "picture", "counter", "desk",
    "curtain", "refridgerator", "television", "sink", "otherfurniture", "otherprop"))  # fmt: skip

_SALT_CLASS, _SALT_CONF, _SALT_MISS, _SALT_FRAME = 0x5E61, 0x5E62, 0x5E63, 0x5E64


@dataclass(frozen=True)
class SimulatedParams:
    """The simulator's knobs; see the module docstring for what each failure does.

    ``strength`` scales every failure (0 = oracle); the rest shape the model and are fixed with
    ``VERSION``. Pixel sizes are for a 320-pixel-wide image and scale with the width.
    """

    seed: int = 0
    strength: float = DEFAULT_STRENGTH
    corr_frames: float = 10.0  # correlation length (frames) of confusions and misses
    confuse_base: float = 0.1  # p_confuse = min(1, s (base + gain q)) x susceptibility
    confuse_gain: float = 1.6
    wrong_prob: tuple = (0.05, 0.35)  # confused: 1 - s (a + b u)
    correct_prob: tuple = (0.05, 0.1, 0.5)  # correct: 1 - s (a + b u + c q)
    miss_base: float = 0.1  # p_miss = s (base + gain q_small)
    miss_gain: float = 0.6
    bleed_px: float = 3.0  # R: dilation round(u 2 s R) px
    spurious_rate: float = 2.0  # Poisson mean s x rate per frame
    spurious_axes: tuple = (0.04, 0.12)  # semi-axes, share of the width
    spurious_prob: tuple = (0.1, 1.0)  # 1 - s (a + b u)
    edge_prob_drop: float = 0.3  # per-pixel: x (1 - drop s exp(-d / edge_prob_px))
    edge_prob_px: float = 2.0
    view: ViewQualityParams = ViewQualityParams()  # the partial-view score q

    def __post_init__(self) -> None:
        if not 0.0 <= self.strength <= 1.0:
            raise ValueError(f"strength must be in [0, 1], got {self.strength}")
        if self.corr_frames <= 0:
            raise ValueError(f"corr_frames must be positive, got {self.corr_frames}")


# --------------------------------------------------------------------------- randomness
def _knot_normal(seed: int, obj: int, knot: int, salt: int) -> float:
    return float(np.random.default_rng([seed, obj, knot + 2**31, salt]).standard_normal())


def correlated_uniform(seed: int, obj: int, t: float, corr_frames: float, salt: int) -> float:
    """A uniform U(0, 1) value for object ``obj`` at frame ``t``, smooth along t: Gaussian knots
    every ``corr_frames`` frames, blended with smoothstep weights and renormalised to unit
    variance (so the marginal stays exactly uniform)."""
    x = t / corr_frames
    k = math.floor(x)
    w = x - k
    w = w * w * (3.0 - 2.0 * w)
    z0, z1 = _knot_normal(seed, obj, k, salt), _knot_normal(seed, obj, k + 1, salt)
    z = ((1.0 - w) * z0 + w * z1) / math.sqrt((1.0 - w) ** 2 + w * w)
    return 0.5 * (1.0 + math.erf(z / math.sqrt(2.0)))


def wrong_class(seed: int, obj: int, true_class: int) -> int:
    """The one wrong class object ``obj`` gets whenever it is confused (0 = not confusable)."""
    row = CONFUSIONS.get(int(true_class), ())
    if not row:
        return 0
    w = np.array([p for _, p in row], np.float64)
    i = np.random.default_rng([seed, obj, _SALT_CLASS]).choice(len(row), p=w / w.sum())
    return int(row[i][0])


def susceptibility(true_class: int) -> float:
    return float(min(1.0, sum(p for _, p in CONFUSIONS.get(int(true_class), ()))))


# --------------------------------------------------------------------------- the corruption
def corrupt(oracle: SegmentationResult, depth: np.ndarray, frame_index: int,
            params: SimulatedParams = SimulatedParams()) -> SegmentationResult:
    """The simulated segmentation of one frame from its oracle (``from_ground_truth``)."""
    s = float(params.strength)
    if s == 0.0:
        return oracle
    if oracle.source_ids is None:
        raise ValueError("the simulated segmenter needs the oracle's source_ids (object identities)")
    inst = oracle.instance_map
    H, W = inst.shape
    K = oracle.num_instances
    seed, t = int(params.seed), int(frame_index)
    rng = np.random.default_rng([seed, t, _SALT_FRAME])
    pv = partial_view_scores(inst, depth, params.view)
    u_prob = rng.random(K + 1)
    u_bleed = rng.random(K + 1)

    classes = np.zeros(K + 1, np.uint16)
    scores = np.zeros(K + 1, np.float32)
    keep = np.zeros(K + 1, bool)
    for j in range(1, K + 1):
        obj, c, q = int(oracle.source_ids[j]), int(oracle.classes[j]), float(pv["q"][j])
        if obj <= 0:
            continue
        p_miss = s * (params.miss_base + params.miss_gain * pv["small"][j])
        if correlated_uniform(seed, obj, t, params.corr_frames, _SALT_MISS) < p_miss:
            continue
        keep[j] = True
        p_conf = min(1.0, s * (params.confuse_base + params.confuse_gain * q * q)) * susceptibility(c)
        wrong = wrong_class(seed, obj, c)
        if wrong and correlated_uniform(seed, obj, t, params.corr_frames, _SALT_CONF) < p_conf:
            a, b = params.wrong_prob
            classes[j], scores[j] = wrong, 1.0 - s * (a + b * u_prob[j])
        else:
            a, b, g = params.correct_prob
            classes[j], scores[j] = c, 1.0 - s * (a + b * u_prob[j] + g * q)
    scores = np.clip(scores, 0.05, 1.0).astype(np.float32)
    scores[~keep] = 0.0

    # paint: decreasing area (the oracle's order), each mask dilated, then spurious on top
    out = np.zeros((H, W), np.int32)
    r_max = 2.0 * s * params.bleed_px * W / 320.0
    for j in range(1, K + 1):
        if not keep[j]:
            continue
        m = (inst == j).astype(np.uint8)
        r = int(round(u_bleed[j] * r_max))
        if r > 0:
            m = cv2.dilate(m, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1)))
        out[m.astype(bool)] = j
    n_sp = int(rng.poisson(s * params.spurious_rate))
    cls_list, sc_list = list(classes), list(scores)
    for _ in range(n_sp):
        cy, cx = rng.random() * H, rng.random() * W
        ax = (params.spurious_axes[0] + rng.random(2) * (params.spurious_axes[1] - params.spurious_axes[0])) * W
        ang = rng.random() * 180.0
        cls = int(SPURIOUS_CLASSES[rng.integers(len(SPURIOUS_CLASSES))])
        a, b = params.spurious_prob
        p = float(np.clip(1.0 - s * (a + b * rng.random()), 0.05, 1.0))
        m = np.zeros((H, W), np.uint8)
        cv2.ellipse(m, (int(cx), int(cy)), (max(1, int(ax[0])), max(1, int(ax[1]))), ang, 0, 360, 1, -1)
        cls_list.append(cls)
        sc_list.append(p)
        out[m.astype(bool)] = len(cls_list) - 1
    classes = np.asarray(cls_list, np.uint16)
    scores = np.asarray(sc_list, np.float32)
    source = np.zeros(len(classes), np.int32)
    source[: K + 1] = np.where(keep, oracle.source_ids, 0)

    # per-pixel probability, lower at mask boundaries
    pad = np.pad(out, 1, mode="edge")
    edge = np.zeros((H, W), bool)
    for dv, du in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        edge |= pad[1 + dv : 1 + dv + H, 1 + du : 1 + du + W] != out
    dist = cv2.distanceTransform((~edge).astype(np.uint8), cv2.DIST_L2, 3)
    factor = 1.0 - params.edge_prob_drop * s * np.exp(-dist / params.edge_prob_px)
    prob = np.where(out > 0, scores[out] * factor, 0.0).astype(np.float32)
    return SegmentationResult(out, classes, scores, prob, source)


# --------------------------------------------------------------------------- the backend
class SimulatedSegmenter:
    """``simulated`` backend: the oracle corrupted by ``corrupt``.

    ``frame_index`` defaults to ``frame.index``; pass the index in the original sequence when the
    frames come from a renumbered subset, so a frame's corruption does not depend on the subset.
    """

    name = "simulated"

    def __init__(self, params: Optional[SimulatedParams] = None):
        self.params = SimulatedParams() if params is None else params

    def __call__(self, frame, frame_index: Optional[int] = None) -> SegmentationResult:
        oracle = from_ground_truth(*frame_ground_truth(frame))
        return self.corrupt(oracle, frame.depth, frame.index if frame_index is None else frame_index)

    def corrupt(self, oracle: SegmentationResult, depth: np.ndarray, frame_index: int) -> SegmentationResult:
        """The simulated segmentation from an oracle result computed beforehand (no frame needed)."""
        return corrupt(oracle, depth, int(frame_index), self.params)
