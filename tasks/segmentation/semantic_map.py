"""The sparse semantic object map and label propagation (paper section IV-B): consistent masks.

The map holds 3D objects O_i: occupied voxels (world frame, ``voxel_size_m`` cubes), an NYU40
class, a probability p_i and a weight w_i. Each keyframe brings its filtered segmentation R*
(``tasks.segmentation.segmenters.filter_segmentation``), optionally the unfiltered R_rgb it came from (same
detection ids), its depth, camera-to-world pose and camera. :meth:`SemanticObjectMap.update`:

1. o_i^rp, every object re-projected into the keyframe with a depth test, computed from the
   keyframe side: a pixel with valid depth belongs to o_i^rp when its back-projected point falls
   in a voxel of O_i (the visible part of O_i, without the holes of a point splat);
2. IoU(o_i^rp, o_j) for every segment o_j of R* (valid-depth pixels). ``iou_domain="known"``
   counts in the union only the part of o_j the map has seen (any object), so a view that
   reveals a new side of an object still matches it (when >= ``min_known_share`` of o_j is
   known). Candidates of o_j: objects with IoU > ``t_iou`` (0.4);
3. each segment's probability p_j is first discounted by how partial the view is:
   p~_j = p_j (1 - ``view_discount`` q_j), q_j from ``tasks.segmentation.view_quality`` on the detector's own
   mask (R_rgb when given) and the depth -- "predictions from partial views are not as reliable
   as full ones'" (paper, section I). ``view_discount = 0`` is the paper's p_j. Structure
   (``stuff_classes``: wall, floor, ceiling) is never seen whole and is not discounted;
4. a confident segment (p~_j > ``t_p1``, 0.9) lowers the weight of every candidate of another
   class by ``weight_down``; objects whose weight falls below ``t_p2`` (0.7) are removed at the
   end of the keyframe (with w0 = 1 and steps of 0.1: at the 4th net conflict);
5. the decision, by ``rule``:
   * ``paper``: no candidate -> a new object if p~_j > t_p1 (its voxels, p = p~_j, w = w0), else
     the segment is output unchanged (id 0). Authority a = the candidate with the highest
     p_i w_i. class(a) = c_j: matched, voxels extended, and if p~_j > t_p1 reconfirmed
     (p_a += ``prob_gain`` (1 - p_a), w_a += ``weight_up`` up to ``max_weight``).
     class(a) != c_j and p~_j < p_a: partial-view correction, the segment takes a's class.
     Otherwise it matches a same-class candidate if any, else is a new object when p~_j > t_p1;
   * ``evidence`` (default): the segment is fused into its best-IoU candidate (several over
     t_iou are one object: merged), whose class is a naive-Bayes posterior over
     ``num_classes`` classes: a view of class c with reliability r = p~ adds log(r (C - 1) /
     (1 - r)) to c's log-odds; the object's class and probability are the posterior's mode.
     The segment then takes the object's class when the object is surer than the view
     (p_a > p~_j), keeps its own otherwise. Without a candidate a segment with p~_j >
     ``t_create`` starts an object. Confident same-class views reconfirm (weight up).
   A detection R* dropped (fewer than ``min_segment_px`` valid-depth pixels left) is, with
   ``unsupported="detection"`` (default), associated and fused through its R_rgb pixels with
   valid depth instead; ``"drop"`` (the paper) leaves it out of the map with its own class;
6. output on the detection's pixels: R* only (``support="filtered"``, the paper's masks) or the
   whole R_rgb mask of each detection (``"detection"``: R_d decides which pixels are trusted for
   the map, not which pixels get a label); detections R* dropped keep their own class
   unless ``unsupported="detection"`` brought them to the map.
   ``fill_from_map`` also labels unlabelled pixels inside a confident object's o_i^rp.

:meth:`relabel` (``propagate(..., final_pass=True)``) runs the association again against the
final map, without changing it, so every keyframe gets the class the whole sequence supports
(offline use: the masks feed the 3D network after the scan). Objects seen in fewer than
``min_observations`` keyframes are ignored there; a segment without an IoU candidate may
take the class of an object that contains more than ``t_contain`` of it.

The map never reads ground truth: only the instance maps, classes, scores, probability maps,
depth, pose and camera (``SegmentationResult.source_ids`` is never touched).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Iterator, Optional

import numpy as np

from tasks.geometry.camera import PinholeCamera, check_pose
from tasks.segmentation.segmenter_interface import SegmentationResult
from tasks.segmentation.semantic_objects import (ConsistentMasks, MapObject, PropagationParams, evidence_log_odds,
                                                 pixel_voxel_keys, update_posterior)
from tasks.segmentation.view_quality import partial_view_scores

VERSION = "3"  # 3: fill_from_map on by default


@dataclass
class _View:
    """A keyframe associated with the map's current objects."""

    inst: np.ndarray  # R* ids (H, W)
    classes: np.ndarray  # (n,) int64
    scores: np.ndarray  # (n,) raw p_j
    eff: np.ndarray  # (n,) discounted p~_j
    keys: np.ndarray  # (H, W) voxel keys
    ids: list  # object ids, rows of inter / iou / hit
    hit: np.ndarray  # (n_obj, U) object voxel among the keyframe's unique voxels
    pix_u: np.ndarray  # (H, W) unique-voxel index, -1 = invalid depth
    seg_area: np.ndarray  # (n,) valid-depth pixels of each segment
    seg_total: np.ndarray  # (n,) pixels of each segment
    inter: np.ndarray  # (n_obj, n)
    iou: np.ndarray  # (n_obj, n)
    paint: np.ndarray  # ids of the output support
    pmap: np.ndarray  # per-pixel probability of the output support
    segments: Optional[np.ndarray] = None  # R_d's geometric segment ids (H, W), 0 = none: what fill may paint


class SemanticObjectMap:
    """The sparse semantic object map; feed keyframes in order with :meth:`update`."""

    def __init__(self, params: PropagationParams = PropagationParams()):
        self.params = params
        self.objects: dict[int, MapObject] = {}
        self._next_id = 1
        self.keyframes_seen = 0

    def _view(self, seg: SegmentationResult, depth, pose, camera: PinholeCamera, raw, segments=None) -> _View:
        P = self.params
        pose = check_pose(pose, "semantic_map")
        inst = np.asarray(seg.instance_map)
        camera.check_image(inst, "semantic_map (instance map)")
        classes = np.asarray(seg.classes).astype(np.int64)
        n = len(classes)
        scores = np.asarray(seg.scores, np.float64)
        eff = scores.copy()
        if P.view_discount > 0:
            q = partial_view_scores(inst if raw is None else raw.instance_map, depth, P.view)["q"]
            qq = np.zeros(n)
            qq[: min(len(q), n)] = q[:n]
            qq[np.isin(classes, P.stuff_classes)] = 0.0
            eff = scores * (1.0 - P.view_discount * qq)
        keys = pixel_voxel_keys(depth, pose, camera, P)
        valid = keys >= 0
        if P.unsupported == "detection" and raw is not None:
            inst = self._with_unsupported(inst, np.asarray(raw.instance_map), valid, n)
        uniq, inv = np.unique(keys[valid], return_inverse=True)
        pix_u = np.full(keys.shape, -1, np.int64)
        pix_u[valid] = inv
        ids = list(self.objects)
        hit = np.zeros((len(ids), uniq.size), bool)
        for r, oid in enumerate(ids):  # o_i^rp over the keyframe's unique voxels
            ok = self.objects[oid].keys
            if ok.size and uniq.size:
                hit[r] = ok[np.minimum(np.searchsorted(ok, uniq), ok.size - 1)] == uniq
        seg_valid = np.where(valid, inst, 0).ravel()
        seg_area = np.bincount(seg_valid, minlength=n)[:n]
        seg_total = np.bincount(inst.ravel(), minlength=n)[:n]
        pu = pix_u.ravel()
        vidx = np.flatnonzero(pu >= 0)
        inter = np.zeros((len(ids), n), np.int64)
        rp_area = np.zeros(len(ids), np.int64)
        for r in range(len(ids)):
            pix = vidx[hit[r][pu[vidx]]]
            rp_area[r] = pix.size
            if pix.size:
                inter[r] = np.bincount(seg_valid[pix], minlength=n)[:n]
        ref = seg_area
        if P.iou_domain == "known" and ids:
            known = np.zeros(pu.shape, bool)
            known[vidx] = hit.any(axis=0)[pu[vidx]]
            seg_known = np.bincount(seg_valid[known], minlength=n)[:n]
            ref = np.where(seg_known >= P.min_known_share * seg_area, seg_known, seg_area)
        with np.errstate(invalid="ignore", divide="ignore"):
            iou = np.nan_to_num(inter / (rp_area[:, None] + ref[None, :] - inter))
        paint, pmap = np.asarray(seg.instance_map), np.asarray(seg.probability_map, np.float32)
        if P.support == "detection" and raw is not None:
            paint, pmap = np.asarray(raw.instance_map), np.asarray(raw.probability_map, np.float32)
        return _View(inst, classes, scores, eff, keys, ids, hit, pix_u, seg_area, seg_total, inter, iou, paint, pmap,
                     None if segments is None else np.asarray(segments))

    def _with_unsupported(self, inst, raw_inst, valid, n):
        """R* plus, for each detection of which R* kept fewer than ``min_segment_px`` valid-depth
        pixels, that detection's R_rgb pixels with valid depth (``unsupported="detection"``)."""
        P = self.params
        area = np.bincount(np.where(valid, inst, 0).ravel(), minlength=n)[:n]
        raw_area = np.bincount(np.where(valid, raw_inst, 0).ravel(), minlength=n)[:n]
        weak = np.flatnonzero((area < P.min_segment_px) & (raw_area >= P.min_segment_px))
        weak = weak[weak > 0]
        if not weak.size:
            return inst
        take = np.isin(raw_inst, weak) & valid
        out = np.where(np.isin(inst, weak), 0, inst)
        out[take] = raw_inst[take]
        return out.astype(inst.dtype)

    def _render(self, v: _View, out_cls, out_id, out_p, stats) -> ConsistentMasks:
        labels = out_cls[v.paint].astype(np.uint16)
        instances = out_id[v.paint].astype(np.int32)
        with np.errstate(invalid="ignore", divide="ignore"):
            shape = np.where(v.scores[v.paint] > 0, v.pmap / v.scores[v.paint], 0.0)
        probability = (out_p[v.paint] * np.clip(shape, 0.0, 1.0)).astype(np.float32)
        probability[v.paint == 0] = 0.0
        if self.params.fill_from_map and v.ids:
            stats["filled_px"] = self._fill(v, labels, instances, probability)
        return ConsistentMasks(labels, instances, probability, stats)

    def _outputs(self, v: _View):
        out_cls, out_p = v.classes.copy(), v.scores.copy()
        out_cls[0] = out_p[0] = 0
        return out_cls, np.zeros(len(v.classes), np.int64), out_p

    # ------------------------------------------------------------------ online update
    def update(self, seg: SegmentationResult, depth: np.ndarray, pose: np.ndarray, camera: PinholeCamera,
               raw: Optional[SegmentationResult] = None, segments: Optional[np.ndarray] = None) -> ConsistentMasks:
        """Fuse keyframe R* ``seg`` (depth float32 m, camera-to-world ``pose``, ``camera``; ``raw``
        = the R_rgb it was filtered from; ``segments`` = R_d's segment ids, for ``fill_from_map``)
        into the map; return its consistent masks."""
        P = self.params
        v = self._view(seg, depth, pose, camera, raw, segments)
        out_cls, out_id, out_p = self._outputs(v)
        stats = dict(segments=0, matched=0, corrected=0, created=0, conflicts=0, merged=0, removed=0, filled_px=0)
        new: list[MapObject] = []
        row = {oid: r for r, oid in enumerate(v.ids)}
        for j in np.flatnonzero(v.seg_total[1:] > 0) + 1:
            if v.seg_area[j] < P.min_segment_px:
                continue
            stats["segments"] += 1
            c, p, mask = int(v.classes[j]), float(v.eff[j]), v.inst == j
            cand = [oid for oid in v.ids if v.iou[row[oid], j] > P.t_iou and oid in self.objects]
            cand.sort(key=lambda oid: -v.iou[row[oid], j])
            if P.rule == "evidence" and P.merge_duplicates:
                for oid in cand[1:]:
                    self._merge(self.objects[cand[0]], self.objects.pop(oid))
                    stats["merged"] += 1
                cand = cand[:1]
            if p > P.t_p1:  # a conflicting confident class lowers the weight
                for oid in cand:
                    o = self.objects[oid]
                    if o.label != c:
                        o.weight -= P.weight_down
                        o.conflicts += 1
                        stats["conflicts"] += 1
            for oid in cand:
                self.objects[oid].observations += 1
            decide = self._decide_evidence if P.rule == "evidence" else self._decide_paper
            cls, oid, prob, what = decide(c, p, [self.objects[o] for o in cand], v.keys, mask)
            if what == "created":
                new.append(self._new_object(c, p, v.keys, mask))
                oid = new[-1].id
            if what:
                stats[what] += 1
            out_cls[j], out_id[j], out_p[j] = cls, oid, prob
        masks = self._render(v, out_cls, out_id, out_p, stats)  # before removals
        for o in new:
            self.objects[o.id] = o
        for oid in [oid for oid, o in self.objects.items() if o.weight < P.t_p2 - 1e-9]:
            del self.objects[oid]
            stats["removed"] += 1
        self.keyframes_seen += 1
        return masks

    def _decide_paper(self, c, p, cand, keys, mask):
        """(class, object id, probability, what happened) of one segment under the paper's rules."""
        P = self.params
        if not cand:
            return (c, 0, p, "created") if p > P.t_p1 else (c, 0, p, "")
        oa = max(cand, key=lambda o: o.probability * o.weight)  # ties: the higher IoU (cand order)
        if oa.label == c:
            self._extend(oa, keys, mask)
            self._reconfirm(oa, p)
            return c, oa.id, max(p, oa.probability), "matched"
        if p < oa.probability and oa.confirmations >= P.min_confirmations:
            if P.extend_on_correction:
                self._extend(oa, keys, mask)
            return oa.label, oa.id, oa.probability, "corrected"
        same = [o for o in cand if o.label == c]
        if same:
            self._extend(same[0], keys, mask)
            self._reconfirm(same[0], p)
            return c, same[0].id, max(p, same[0].probability), "matched"
        return (c, 0, p, "created") if p > P.t_p1 else (c, 0, p, "")

    def _decide_evidence(self, c, p, cand, keys, mask):
        """Fuse the segment into its object's class posterior, then read the posterior."""
        P = self.params
        if not cand:
            return (c, 0, p, "created") if p > P.t_create else (c, 0, p, "")
        o = cand[0]
        if o.label == c:
            self._reconfirm(o, p)
        o.evidence[c] = o.evidence.get(c, 0.0) + evidence_log_odds(p, self.params.num_classes)
        update_posterior(o, self.params.num_classes)
        self._extend(o, keys, mask)
        if o.label == c:
            return c, o.id, max(p, o.probability), "matched"
        if o.probability > p and o.confirmations >= P.min_confirmations:
            return o.label, o.id, o.probability, "corrected"
        return c, o.id, p, ""

    # ------------------------------------------------------------------ final pass
    def relabel(self, seg: SegmentationResult, depth: np.ndarray, pose: np.ndarray, camera: PinholeCamera,
                raw: Optional[SegmentationResult] = None, segments: Optional[np.ndarray] = None) -> ConsistentMasks:
        """A keyframe's consistent masks from the map as it is (not changed): each segment takes
        the class of its best-IoU object (else of an object containing > t_contain of it) among
        objects seen in >= ``min_observations`` keyframes, when that object is surer than it."""
        P = self.params
        v = self._view(seg, depth, pose, camera, raw, segments)
        out_cls, out_id, out_p = self._outputs(v)
        stats = dict(segments=0, matched=0, corrected=0, created=0, conflicts=0, merged=0, removed=0, filled_px=0)
        ok = np.array([self.objects[oid].observations >= P.min_observations for oid in v.ids], bool)
        for j in np.flatnonzero(v.seg_total[1:] > 0) + 1:
            if v.seg_area[j] < P.min_segment_px or not ok.any():
                continue
            stats["segments"] += 1
            iou = np.where(ok, v.iou[:, j], 0.0)
            contain = np.where(ok, v.inter[:, j] / max(v.seg_area[j], 1), 0.0)
            if iou.max() > P.t_iou:
                r = int(iou.argmax())
            elif contain.max() > P.t_contain:
                r = int(contain.argmax())
            else:
                continue
            o, c, p = self.objects[v.ids[r]], int(v.classes[j]), float(v.eff[j])
            out_id[j] = o.id
            if o.label == c:
                out_p[j] = max(p, o.probability)
                stats["matched"] += 1
            elif o.probability > p:
                out_cls[j], out_p[j] = o.label, o.probability
                stats["corrected"] += 1
        return self._render(v, out_cls, out_id, out_p, stats)

    # ------------------------------------------------------------------ helpers
    def _segment_keys(self, keys: np.ndarray, mask: np.ndarray) -> np.ndarray:
        k = keys[mask]
        return np.unique(k[k >= 0])

    def _new_object(self, c: int, p: float, keys: np.ndarray, mask: np.ndarray) -> MapObject:
        o = MapObject(self._next_id, c, p, self.params.initial_weight, self._segment_keys(keys, mask),
                      self.keyframes_seen)
        if self.params.rule == "evidence":
            o.evidence[c] = evidence_log_odds(p, self.params.num_classes)
            update_posterior(o, self.params.num_classes)
        self._next_id += 1
        return o

    def _extend(self, o: MapObject, keys: np.ndarray, mask: np.ndarray) -> None:
        o.keys = np.union1d(o.keys, self._segment_keys(keys, mask))

    def _reconfirm(self, o: MapObject, p: float) -> None:
        P = self.params
        if p > P.t_p1:
            if P.rule == "paper":
                o.probability += P.prob_gain * (1.0 - o.probability)
            o.weight = min(P.max_weight, o.weight + P.weight_up)
            o.confirmations += 1

    def _merge(self, keep: MapObject, other: MapObject) -> None:
        keep.keys = np.union1d(keep.keys, other.keys)
        for k, e in other.evidence.items():
            keep.evidence[k] = keep.evidence.get(k, 0.0) + e
        keep.weight = max(keep.weight, other.weight)
        keep.observations += other.observations
        keep.confirmations += other.confirmations
        keep.conflicts += other.conflicts
        if keep.evidence:
            update_posterior(keep, self.params.num_classes)

    def _fill(self, v: _View, labels, instances, probability) -> int:
        """Unlabelled pixels in a confident object's re-projection o_i^rp take its class (the most
        probable object where several overlap): an object the detector missed in this view. With
        R_d's segments given, only inside the geometric segments that o_i^rp covers for more than
        ``fill_segment_share`` of their pixels (0: anywhere in o_i^rp): a 5 cm object voxel also holds the floor or wall
        it stands against, and those segments are mostly outside the object."""
        free = (labels == 0) & (v.pix_u >= 0)
        best = np.zeros(labels.shape, np.float64)
        seg = v.segments if self.params.fill_segment_share > 0 else None  # 0: the whole o_i^rp
        n_seg = int(seg.max()) + 1 if seg is not None and seg.size else 0
        seg_px = np.bincount(seg.ravel(), minlength=n_seg) if n_seg else None
        for r, oid in enumerate(v.ids):
            o = self.objects.get(oid)
            if o is None or o.probability <= self.params.t_p1:
                continue
            rp = v.hit[r][np.maximum(v.pix_u, 0)] & (v.pix_u >= 0)
            if seg_px is not None:
                share = np.bincount(seg[rp], minlength=n_seg) / np.maximum(seg_px, 1)
                covered = share > self.params.fill_segment_share
                covered[0] = False  # R_d's edges and invalid depth
                rp &= covered[seg]
            m = free & rp & (o.probability > best)
            labels[m], instances[m], probability[m], best[m] = o.label, o.id, o.probability, o.probability
        return int(np.count_nonzero(best > 0))


def propagate(keyframes: Iterable[tuple], camera: PinholeCamera, params: PropagationParams = PropagationParams(),
              semantic_map: Optional[SemanticObjectMap] = None, final_pass: bool = False) -> Iterator[ConsistentMasks]:
    """Consistent masks of ``keyframes`` = iterable of (R*, depth (H, W) float32 m, camera-to-world
    pose 4x4[, R_rgb[, R_d segment ids]]) in order. Online (``final_pass=False``): each keyframe's masks as the map
    stood after it. ``final_pass=True``: all keyframes are fused first (kept in memory), then
    each is relabelled with the final map. ``semantic_map`` (default: a fresh one) is updated
    in place so the caller can inspect it."""
    m = SemanticObjectMap(params) if semantic_map is None else semantic_map
    kept = []
    for kf in keyframes:
        raw = kf[3] if len(kf) > 3 else None
        segments = kf[4] if len(kf) > 4 else None
        masks = m.update(kf[0], kf[1], kf[2], camera, raw=raw, segments=segments)
        if final_pass:
            kept.append((kf[0], kf[1], kf[2], raw, segments))
        else:
            yield masks
    for seg, depth, pose, raw, segments in kept:
        yield m.relabel(seg, depth, pose, camera, raw=raw, segments=segments)
