"""The ICP tracker's keyframes (``tasks.tracking.icp_tracker``): what each keeps for relocalisation
and loop closure, the bound on that memory, and relocalisation of a lost frame against them."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np

from tasks.geometry.camera import PinholeCamera
from tasks.tracking import relocalisation as reloc
from tasks.tracking.icp_frames import FramePyramid
from tasks.tracking.icp_params import ICPParams
from tasks.tracking.icp_registration import Registration, rigid_inverse
from tasks.tracking.poses import rotation_deg
from tasks.tracking.relocalisation import Features


@dataclass
class Keyframe:
    """A keyframe of the tracker: the frame it is, its pose (camera-to-world), the keyframe its
    pose was measured against (``parent``; -1 when anchored on a lost frame's prediction) and
    whether its pose traces back to the first frame through verified registrations only. The
    pyramid and features are kept only when loop closure or relocalisation needs them: with loop
    closure on, every keyframe's full pyramid (its ICP verification and information matrices use
    them, after the last frame); with relocalisation only, the full pyramid of the current keyframe
    and of the ``relocalisation.full_keyframes`` most recently made or used ones, and for older
    verified keyframes their features (or, until a relocalisation needs them, the grey image and depth
    to make them from: ``relocalisation.lazy_features``) and a compact pyramid (``compact_pyramid``: the finest level
    dropped), at most ``relocalisation.max_keyframes`` of them when that is > 0. Unverified
    keyframes (anchored on a lost frame) are never relocalisation targets and keep nothing once
    they are not current."""

    frame: int
    pose: np.ndarray
    parent: int
    verified: bool
    pyramid: Optional[FramePyramid] = None
    features: Optional[Features] = None
    image: Optional[reloc.KeyframeImage] = None  # its features, not made yet (relocalisation.lazy_features)
    last_used: int = -1  # frame index of its creation or last relocalisation (LRU of full pyramids)

    @property
    def target(self) -> bool:
        """Whether relocalisation may try it: it has features, or the image to make them from."""
        return self.features is not None or self.image is not None


def compact_pyramid(pyr: FramePyramid) -> FramePyramid:
    """The pyramid without its finest level (``levels[0]`` None, no finest depth): what an old
    keyframe keeps for relocalisation's ICP check (``ICPTracker.register`` then stops at level 1)."""
    if pyr.levels[0] is None or len(pyr.levels) < 2:
        return pyr
    return FramePyramid([None] + pyr.levels[1:], pyr.valid_share, None, pyr.edge_rel_diff, None)



class KeyframeStore:
    """The keyframes of one tracking run, in the order they were made; ``anchor`` is the current
    one (the index the last frame's pose is relative to)."""

    def __init__(self, camera: PinholeCamera, params: ICPParams):
        self.camera = camera
        self.params = params
        self.keyframes: list[Keyframe] = []
        self.anchor = -1
        self._keep = params.loop_closure.enabled or params.relocalisation.enabled

    def add(
        self, frame_index: int, frame: FramePyramid, color: Optional[np.ndarray], depth: np.ndarray, pose: np.ndarray,
        parent: int,
    ) -> Keyframe:
        """Frame ``frame_index`` as the new current keyframe; ``parent``: the keyframe its pose was
        measured against (-1: unverified, a lost frame)."""
        verified = parent < 0 and not self.keyframes or parent >= 0 and self.keyframes[parent].verified
        kf = Keyframe(frame_index, pose, parent, verified, last_used=frame_index)
        if self._keep:
            kf.pyramid = frame.with_finest_normals() if self.params.loop_closure.enabled else frame
            rp = self.params.relocalisation
            if rp.enabled and color is not None and verified:
                kf.image = reloc.KeyframeImage.of(color, depth)
                if not rp.lazy_features:
                    self.features(kf)
        self.keyframes.append(kf)
        self.anchor = len(self.keyframes) - 1
        self._trim()
        return kf

    def _trim(self) -> None:
        """Bound the keyframe memory (see ``Keyframe``); nothing is dropped with loop closure on."""
        rp = self.params.relocalisation
        if self.params.loop_closure.enabled:
            return
        old = [k for k in range(len(self.keyframes)) if k != self.anchor and self.keyframes[k].pyramid is not None]
        for k in old:
            if not self.keyframes[k].target:  # never a relocalisation target
                self.keyframes[k].pyramid = None
        old = [k for k in old if self.keyframes[k].target]
        old.sort(key=lambda k: -self.keyframes[k].last_used)
        for k in old[max(rp.full_keyframes, 0):]:
            self.keyframes[k].pyramid = compact_pyramid(self.keyframes[k].pyramid)
        if rp.max_keyframes > 0:
            kept = [k for k, kf in enumerate(self.keyframes) if kf.target]
            while len(kept) > rp.max_keyframes:
                drop = self._most_redundant([k for k in kept if k != self.anchor], kept)
                self.keyframes[drop].features = self.keyframes[drop].pyramid = self.keyframes[drop].image = None
                kept.remove(drop)

    def _most_redundant(self, candidates: list[int], kept: list[int]) -> int:
        """Of ``candidates``, the keyframe nearest to another kept one (distance: translation
        over ``keyframe_translation_m`` plus rotation over ``keyframe_rotation_deg``); the older
        of the two goes."""
        p = self.params
        best, drop = float("inf"), candidates[0]
        for a in candidates:
            for b in kept:
                if b == a:
                    continue
                d = rigid_inverse(self.keyframes[a].pose) @ self.keyframes[b].pose
                dist = np.linalg.norm(d[:3, 3]) / p.keyframe_translation_m + rotation_deg(d) / p.keyframe_rotation_deg
                older = a if self.keyframes[a].last_used <= self.keyframes[b].last_used or b not in candidates else b
                if dist < best:
                    best, drop = dist, older
        return drop

    def features(self, kf: Keyframe) -> Features:
        """The keyframe's ORB features, made from its kept image on first need."""
        if kf.features is None:
            kf.features = kf.image.features(self.camera, self.params.relocalisation, self.params.depth_min_m,
                                            self.params.depth_max_m)
            kf.image = None
        return kf.features

    def relocalise(
        self, frame: FramePyramid, color: Optional[np.ndarray], frame_index: int, register: Callable, check: Callable,
    ) -> Optional[tuple[np.ndarray, int, str, Registration]]:
        """(pose, keyframe index, note, the ICP registration) of a lost frame by ORB + PnP against
        the verified keyframes, refined by ICP against the best one (``register(src, ref, T_init)``,
        its result judged by ``check(reg, base_pose, predicted)``: the tracker's own); None when no
        keyframe gives a pose that PnP and ICP agree on and ICP's checks pass."""
        rp = self.params.relocalisation
        if color is None:
            return None
        cands = [(k, kf) for k, kf in enumerate(self.keyframes) if kf.target and kf.pyramid is not None]
        if not cands:
            return None
        query = reloc.frame_features(color, rp)
        ranked = reloc.rank_keyframes(query, [self.features(kf) for _, kf in cands], rp)
        for c, matches in ranked:
            k, kf = cands[c]
            T_q_k, inliers, _ = reloc.absolute_pose(query, kf.features, matches, self.camera, rp)
            if T_q_k is None:
                continue
            T_init = rigid_inverse(T_q_k)  # query -> keyframe: source -> reference
            reg = register(frame, kf.pyramid, T_init)
            _, why = check(reg, kf.pose, kf.pose @ reg.T)  # no motion prior after a jump
            d = rigid_inverse(T_init) @ reg.T
            if why or np.linalg.norm(d[:3, 3]) > rp.max_icp_disagreement_m or rotation_deg(d) > rp.max_icp_disagreement_deg:
                continue
            kf.last_used = frame_index
            level = " (its coarse levels)" if kf.pyramid.levels[0] is None else ""
            note = f"{inliers} PnP inliers of {len(matches)} matches, keyframe of frame {kf.frame}{level}"
            return kf.pose @ reg.T, k, note, reg
        return None
