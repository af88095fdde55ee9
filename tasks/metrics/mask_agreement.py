"""Consistency of 2D masks without ground truth: do the keyframes that see the same surface give it
the same label?

Real RGB-D sequences carry no 2D labels, so the ground-truth consistency of ``mask_metrics`` cannot
be computed there. This measure needs only the reconstruction: each mesh vertex is projected into
every keyframe with the visibility test of label fusion (``label_fusion.visible_pixels``: in
front, inside the image, depth within tolerance), and the label the masks give it there is read.

* ``agreement``: over the vertices seen by two or more keyframes, the keyframe pairs that both see
  the vertex with at least one of the two labelling it; the share of those pairs that give the
  same class. A pair where one view labels the vertex and the other leaves it unlabelled counts as
  a disagreement, so masks cannot score by abstaining; a pair where neither labels it is not
  counted.
* ``coverage``: the share of (vertex, keyframe) sightings that are labelled.
* ``mean_switches``: per 3D object (a group of vertices, e.g. label fusion's instances), the
  majority label of its labelled sightings per keyframe, in keyframe order; the number of times
  that label changes, averaged over the objects seen labelled in two or more keyframes.

Labels are NYU40 ids (0 = unlabelled). Pure numpy: arrays in, numbers out.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Mapping, Optional

import numpy as np

from tasks.geometry.camera import PinholeCamera
from tasks.segmentation.label_fusion import FusionParams, visible_pixels

VERSION = "1"
NUM_IDS = 41  # NYU40 ids 0..40


@dataclass(frozen=True)
class AgreementScore:
    agreement: Optional[float]  # None: no vertex seen by two keyframes with a label in either
    coverage: Optional[float]  # None: no vertex seen at all
    mean_switches: Optional[float]  # None: no object seen labelled in two keyframes
    pairs: int  # keyframe pairs counted by ``agreement``
    vertices: int  # vertices seen by two or more keyframes
    objects: int  # objects counted by ``mean_switches``

    def metrics(self, suffix: str) -> dict:
        return {f"mask_agreement_{suffix}": self.agreement, f"mask_agreement_coverage_{suffix}": self.coverage,
                f"mask_agreement_switches_{suffix}": self.mean_switches, f"mask_agreement_pairs_{suffix}": self.pairs}  # fmt: skip


class _Source:
    """The sightings of one mask source: which vertex was given which id, and per keyframe the
    majority label of each object."""

    def __init__(self, num_vertices: int, objects: Optional[np.ndarray]):
        self.num_vertices = num_vertices
        self.sightings: list[np.ndarray] = []  # per keyframe: vertex * NUM_IDS + label
        self.objects = objects
        self.majority: list[tuple[np.ndarray, np.ndarray]] = []  # per keyframe: (object ids, their label)

    def add(self, vid: np.ndarray, labels: np.ndarray) -> None:
        lab = np.where((labels > 0) & (labels < NUM_IDS), labels, 0).astype(np.int64)
        self.sightings.append(vid.astype(np.int64) * NUM_IDS + lab)
        if self.objects is None:
            return
        obj = self.objects[vid].astype(np.int64)
        keep = (obj > 0) & (lab > 0)
        if not keep.any():
            self.majority.append((np.zeros(0, np.int64), np.zeros(0, np.int64)))
            return
        key, cnt = np.unique(obj[keep] * NUM_IDS + lab[keep], return_counts=True)
        o, c = key // NUM_IDS, key % NUM_IDS
        order = np.lexsort((-cnt, o))  # per object, the most sightings first (ties: lower id)
        first = np.ones(len(order), bool)
        first[1:] = o[order][1:] != o[order][:-1]
        self.majority.append((o[order][first], c[order][first]))

    def score(self) -> AgreementScore:
        n = self.num_vertices
        keys = np.concatenate(self.sightings) if self.sightings else np.zeros(0, np.int64)
        counts = np.bincount(keys, minlength=n * NUM_IDS).reshape(n, NUM_IDS)
        seen = counts.sum(axis=1)
        unlabelled = counts[:, 0]
        multi = seen >= 2
        c = counts[multi]
        m, z = seen[multi], unlabelled[multi]
        pairs = int((m * (m - 1) // 2 - z * (z - 1) // 2).sum())
        agree = int((c[:, 1:] * (c[:, 1:] - 1) // 2).sum())
        total = int(seen.sum())
        return AgreementScore(
            agreement=agree / pairs if pairs else None,
            coverage=float((total - unlabelled.sum()) / total) if total else None,
            mean_switches=self._switches(),
            pairs=pairs,
            vertices=int(multi.sum()),
            objects=self._objects_seen_twice(),
        )

    def _sequences(self) -> dict[int, list[int]]:
        seqs: dict[int, list[int]] = {}
        for objs, labels in self.majority:
            for o, lab in zip(objs.tolist(), labels.tolist()):
                seqs.setdefault(o, []).append(lab)
        return {o: s for o, s in seqs.items() if len(s) >= 2}

    def _objects_seen_twice(self) -> int:
        return len(self._sequences()) if self.objects is not None else 0

    def _switches(self) -> Optional[float]:
        if self.objects is None:
            return None
        seqs = self._sequences()
        if not seqs:
            return None
        return float(np.mean([np.count_nonzero(np.diff(np.asarray(s))) for s in seqs.values()]))


def vertex_sample(num_vertices: int, max_vertices: int) -> np.ndarray:
    """Every n-th vertex, so that at most ``max_vertices`` are projected (memory: 41 counts each)."""
    step = max(1, -(-num_vertices // max(1, max_vertices)))
    return np.arange(0, num_vertices, step)


def agreement_scores(
    vertices: np.ndarray,
    keyframes: Iterable[tuple[np.ndarray, np.ndarray, Mapping[str, np.ndarray]]],
    camera: PinholeCamera,
    params: FusionParams = FusionParams(),
    objects: Optional[np.ndarray] = None,
    max_vertices: int = 300_000,
) -> dict[str, AgreementScore]:
    """The agreement of each mask source over the keyframes.

    ``vertices`` (V, 3) in the frame of the poses; ``keyframes`` yields (depth (H, W) metres,
    camera-to-world pose 4x4, {source name: label map (H, W) NYU40}) in sequence order, the same
    names in each; ``objects`` (V,) int, 0 = none: the 3D objects of ``mean_switches``. At most
    ``max_vertices`` vertices are used (every n-th)."""
    pick = vertex_sample(len(vertices), max_vertices)
    V = np.asarray(vertices, np.float64)[pick]
    obj = None if objects is None else np.asarray(objects)[pick]
    sources: dict[str, _Source] = {}
    for depth, pose, maps in keyframes:
        pose = np.asarray(pose, np.float64)
        if not np.all(np.isfinite(pose)):
            continue  # an untracked keyframe sees nothing
        vid, r, c = visible_pixels(V, np.asarray(depth), pose, camera, params)
        for name, labels in maps.items():
            camera.check_image(labels, f"mask agreement ({name})")
            sources.setdefault(name, _Source(len(V), obj)).add(vid, np.asarray(labels)[r, c])
    return {name: s.score() for name, s in sources.items()}
