"""How partial a view of each object is, from an instance map and the frame's depth only.

Detectors fail on partial views: objects cut by the image border, heavily occluded, far away or
small. ``partial_view_scores`` measures these per instance of an instance map (ids 1..K) with
the frame's depth (float metres, 0 = invalid); it reads nothing else, so the simulated segmenter
(on the oracle's masks) and the semantic map (on a detector's masks) can both use it:

* cut: share of the mask's contour on the image border; q_cut = clip((cut - 0.1) / 0.5, 0, 1)
  (an object cut in half by a straight border has cut ~ 2 / (pi + 2) = 0.39, q_cut = 0.58);
* occlusion: share of the remaining contour where the surface ``occlusion_px`` (3 px per 320 px
  of width) outside is another instance nearer by more than 5 cm + 2 % of the depth (depth holes
  filled from the nearest valid pixel); q_occ = clip((occ - 0.1) / 0.6, 0, 1);
* far / small: q_far = clip((z_median - 2.5 m) / 1.5 m, 0, 1), q_small = clip(1 - area /
  (0.5 % of the image), 0, 1);
* q = max(q_cut, q_occ, q_far, q_small) in [0, 1] (0 = a full, near, unoccluded view).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

VERSION = "1"


@dataclass(frozen=True)
class ViewQualityParams:
    """Ranges of the partial-view measures (see the module docstring)."""

    cut_range: tuple = (0.1, 0.5)  # q_cut = clip((cut - a) / b, 0, 1)
    occlusion_range: tuple = (0.1, 0.6)  # q_occ = clip((occ - a) / b, 0, 1)
    occlusion_px: float = 3.0  # per 320 px of image width
    occlusion_margin_m: float = 0.05
    occlusion_rel: float = 0.02
    far_m: tuple = (2.5, 4.0)
    small_share: float = 0.005


def partial_view_scores(instance_map: np.ndarray, depth: np.ndarray,
                        params: ViewQualityParams = ViewQualityParams()) -> dict:
    """Per-detection partial-view measures, arrays (K + 1,) (entry 0 unused): ``cut``,
    ``occlusion``, ``far``, ``small`` (each in [0, 1], 1 = worst) and the combined ``q``."""
    inst = np.asarray(instance_map).astype(np.int64)
    H, W = inst.shape
    k = int(inst.max()) + 1 if inst.size else 1
    pad = np.pad(inst, 1, constant_values=-1)
    contour = np.zeros((H, W), bool)
    for dv, du in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        contour |= pad[1 + dv : 1 + dv + H, 1 + du : 1 + du + W] != inst
    contour &= inst > 0
    on_border = np.zeros((H, W), bool)
    on_border[[0, -1], :] = True
    on_border[:, [0, -1]] = True
    n_contour = np.bincount(inst[contour], minlength=k).astype(np.float64)
    n_border = np.bincount(inst[contour & on_border], minlength=k).astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        cut = np.where(n_contour > 0, n_border / n_contour, 0.0)

    z = np.asarray(depth, np.float32)
    valid = np.isfinite(z) & (z > 0)
    if valid.any() and not valid.all():
        _, (iv, iu) = ndimage.distance_transform_edt(~valid, return_indices=True)
        zf = z[iv, iu]
    else:
        zf = np.where(valid, z, 0.0)
    inner = contour & ~on_border
    r = max(1, int(round(params.occlusion_px * W / 320.0)))
    occluded = np.zeros((H, W), bool)
    zpad = np.pad(zf, r, constant_values=np.inf)
    ipad = np.pad(inst, r, constant_values=-1)
    tol = params.occlusion_margin_m + params.occlusion_rel * zf
    for dv in (-r, 0, r):
        for du in (-r, 0, r):
            if dv == 0 and du == 0:
                continue
            zn = zpad[r + dv : r + dv + H, r + du : r + du + W]
            other = ipad[r + dv : r + dv + H, r + du : r + du + W] != inst
            occluded |= other & (zn < zf - tol)
    n_inner = np.bincount(inst[inner], minlength=k).astype(np.float64)
    n_occ = np.bincount(inst[inner & occluded], minlength=k).astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        occ = np.where(n_inner > 0, n_occ / n_inner, 0.0)

    area = np.bincount(inst.ravel(), minlength=k).astype(np.float64)
    zmed = np.zeros(k)
    if k > 1:
        zmed[1:] = ndimage.median(zf, inst, np.arange(1, k))
    zmed = np.nan_to_num(zmed)
    far = np.clip((zmed - params.far_m[0]) / (params.far_m[1] - params.far_m[0]), 0.0, 1.0)
    small = np.clip(1.0 - area / (params.small_share * H * W), 0.0, 1.0)
    q_cut = np.clip((cut - params.cut_range[0]) / params.cut_range[1], 0.0, 1.0)
    q_occ = np.clip((occ - params.occlusion_range[0]) / params.occlusion_range[1], 0.0, 1.0)
    q = np.maximum(np.maximum(q_cut, q_occ), np.maximum(far, small))
    out = {"cut": cut, "occlusion": occ, "far": far, "small": small, "q": q}
    for v in out.values():
        v[0] = 0.0
    return out
