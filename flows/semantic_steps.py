"""The cached 2D semantic steps: ``segment`` (R_rgb, R_p per keyframe) and ``masks`` (R_d, R* and
propagation through the sparse semantic object map), plus ``mask_score`` (2D scores against the
dataset's labels, where it has them), ``labels`` (label fusion onto the TSDF mesh) and
``mask_agreement`` (the masks' cross-view consistency, which needs no ground truth). The ``oracle``
and ``simulated`` segmenters are built from the frames' 2D labels; the ``model`` one needs none.

Per-keyframe detection tables (K_i + 1 classes and scores) are stored flat with offsets, so the
artifact stays a handful of Zarr arrays (``flows.artifacts.read_segmentation`` reads one back).
Which of these steps run, and why not, is declared in ``flows.pipeline``.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np
import zarr
from omegaconf import OmegaConf

from flows.artifacts import read_camera, read_segmentation
from flows.steps import SceneContext
from flows.store import ArtifactWriter
from tasks.segmentation import geometric_segmentation as geoseg
from tasks.segmentation import label_fusion, segmenters, semantic_map
from tasks.metrics import mask_agreement, masks as mask_metrics
from tasks.segmentation.semantic_objects import PropagationParams
from tasks.geometry.sequence import Frame


def _keyframe(fr: zarr.Group, i: int) -> Frame:
    """Keyframe ``i`` as the segmenter sees it: colour and depth, and the 2D labels only where the
    dataset has them (real RGB-D sequences do not; the ``model`` segmenter needs none)."""
    labels = fr["labels"][i] if "labels" in fr else None
    instances = fr["instances"][i] if "instances" in fr else None
    return Frame(int(i), float(fr["timestamps"][i]), fr["color"][i], fr["depth"][i], None, labels, instances)


def compute_segment(ctx: SceneContext, inputs: Mapping[str, zarr.Group], w: ArtifactWriter) -> None:
    fr, po = inputs["frames"], inputs["poses"]
    if ctx.cfg.segmenter.backend in segmenters.NEEDS_GROUND_TRUTH and not fr.attrs["has_labels"]:
        raise ValueError(f"segmenter={ctx.cfg.segmenter.backend}: {ctx.dataset}/{ctx.scene} has no 2D labels to build it from")
    params = OmegaConf.to_container(ctx.cfg.segmenter, resolve=True)
    seg = segmenters.make_segmenter(params.pop("backend"), **params)
    keys = po["keyframes"][:]
    cam = read_camera(fr)
    w.create("instance_map", (len(keys), cam.height, cam.width), np.int32)
    w.create("probability_map", (len(keys), cam.height, cam.width), np.float32)
    classes, scores, offsets = [], [], [0]
    with ctx.bar(len(keys), "segment") as bar:
        for k, i in enumerate(keys):
            r = seg(_keyframe(fr, i))
            w.append("instance_map", k, r.instance_map)
            w.append("probability_map", k, r.probability_map)
            classes.append(r.classes), scores.append(r.scores), offsets.append(offsets[-1] + len(r.classes))
            bar.update(1)
    w.put("keyframes", keys)
    w.put("classes", np.concatenate(classes).astype(np.uint16) if classes else np.zeros(0, np.uint16))
    w.put("scores", np.concatenate(scores).astype(np.float32) if scores else np.zeros(0, np.float32))
    w.put("offsets", np.asarray(offsets, np.int64))


def compute_masks(ctx: SceneContext, inputs: Mapping[str, zarr.Group], w: ArtifactWriter) -> None:
    fr, po, sg = inputs["frames"], inputs["poses"], inputs["segment"]
    m = OmegaConf.to_container(ctx.cfg.masks, resolve=True)
    geo = geoseg.GeometricSegParams(**m.pop("geometric"))
    filt = segmenters.FilterParams(**m.pop("filter"))
    final_pass = bool(m.pop("final_pass"))
    params = PropagationParams(**m)
    cam = read_camera(fr)
    keys, poses = sg["keyframes"][:], po["poses"][:]
    shape = (len(keys), cam.height, cam.width)
    for name, dtype in (("filtered_labels", np.uint16), ("labels", np.uint16), ("instances", np.int32), ("probability", np.float32)):
        w.create(name, shape, dtype)

    def keyframes():
        with ctx.bar(len(keys), "masks") as bar:
            for k, i in enumerate(keys):
                raw = read_segmentation(sg, k)
                depth = fr["depth"][i]
                segments = geoseg.segment_depth(depth, cam, geo)
                filtered = segmenters.filter_segmentation(raw, segments, filt)
                w.append("filtered_labels", k, filtered.label_map())
                bar.update(1)
                yield filtered, depth, poses[i], raw, segments

    # The propagation reads segmentations, depth and poses only: never the frames' labels.
    for k, out in enumerate(semantic_map.propagate(keyframes(), cam, params, final_pass=final_pass)):
        w.append("labels", k, out.labels)
        w.append("instances", k, out.instances)
        w.append("probability", k, out.probability)
    w.put("keyframes", keys)


def compute_mask_score(ctx: SceneContext, inputs: Mapping[str, zarr.Group], w: ArtifactWriter) -> None:
    fr, sg, ms = inputs["frames"], inputs["segment"], inputs["masks"]
    scorers = {name: mask_metrics.MaskScorer() for name in ("raw", "filtered", "consistent")}
    trackers = {name: mask_metrics.ConsistencyTracker() for name in ("raw", "consistent")}
    for k, i in enumerate(sg["keyframes"][:]):
        gt, gi = fr["labels"][i], fr["instances"][i]
        preds = {"raw": read_segmentation(sg, k).label_map(), "filtered": ms["filtered_labels"][k], "consistent": ms["labels"][k]}
        for name, pred in preds.items():
            scorers[name].add(gt, pred)
            if name in trackers:
                trackers[name].add(gt, gi, pred)
    out = {}
    for name, s in scorers.items():
        sc = s.scores()
        out[f"mask_miou_{name}"], out[f"mask_coverage_{name}"] = _number(sc["miou"]), _number(sc["coverage"])
    cons = trackers["consistent"].result()
    out.update(
        mask_consistency=_number(cons.consistency),  # None: no instance observed in 2+ keyframes
        mask_label_switches=_number(cons.mean_switches),
        mask_consistency_raw=_number(trackers["raw"].result().consistency),
        mask_keyframes=int(sg["keyframes"].shape[0]),
    )
    w.attrs["metrics"] = out


def compute_mask_agreement(ctx: SceneContext, inputs: Mapping[str, zarr.Group], w: ArtifactWriter) -> None:
    """The masks' consistency without ground truth (``tasks.metrics.mask_agreement``): raw R_rgb, R* and
    the consistent masks read at the TSDF mesh's vertices in every keyframe, with label fusion's
    visibility test; label switches per 3D object use label fusion's instances."""
    fr, po, ts, sg, ms, lb = (inputs[k] for k in ("frames", "poses", "tsdf", "segment", "masks", "labels"))
    poses = po["poses"][:]
    f = OmegaConf.to_container(ctx.cfg.fusion, resolve=True)
    f.pop("transfer_distance_m")

    def keyframes():
        for k, i in enumerate(sg["keyframes"][:]):
            maps = {"raw": read_segmentation(sg, k).label_map(), "filtered": ms["filtered_labels"][k], "consistent": ms["labels"][k]}
            yield fr["depth"][i], poses[i], maps

    scores = mask_agreement.agreement_scores(ts["vertices"][:], keyframes(), read_camera(fr), label_fusion.FusionParams(**f),
                                             objects=lb["vertex_instances"][:])  # fmt: skip
    metrics: dict = {}
    for name, sc in scores.items():
        metrics.update(sc.metrics(name))
    metrics["mask_agreement_vertices"] = scores["consistent"].vertices if scores else 0
    w.attrs["metrics"] = metrics


def score_vertex_labels(labels: np.ndarray, inputs: Mapping[str, zarr.Group], transfer_m: float):
    """Per-TSDF-vertex ``labels`` scored on the dataset's labelled ground-truth mesh (None without
    one): the headline confusion over the GT vertices the score step found observed."""
    fr, po, ts, sc = inputs["frames"], inputs["poses"], inputs["tsdf"], inputs["score"]
    if "gt_vertex_labels" not in fr:
        return None
    observed = sc["gt_vertex_observed"][:] if "gt_vertex_observed" in sc else None
    return label_fusion.score_on_ground_truth(ts["vertices"][:], labels, po["poses"][:], fr["gt_poses"][:], fr["gt_vertices"][:],
                                              fr["gt_vertex_labels"][:], transfer_m, observed)  # fmt: skip


def _number(x) -> float | None:
    return None if x is None or not np.isfinite(x) else float(x)


def compute_labels(ctx: SceneContext, inputs: Mapping[str, zarr.Group], w: ArtifactWriter) -> None:
    """Label fusion (the SemanticFusion-style baseline): consistent masks voted onto the TSDF mesh's
    vertices with a depth test, then scored on the ground-truth mesh's vertices (ScanNet rules)."""
    fr, po, ts, ms = inputs["frames"], inputs["poses"], inputs["tsdf"], inputs["masks"]
    f = OmegaConf.to_container(ctx.cfg.fusion, resolve=True)
    transfer_m = float(f.pop("transfer_distance_m"))
    poses, keys, vertices = po["poses"][:], ms["keyframes"][:], ts["vertices"][:]
    keyframes = ((ms["labels"][k], ms["probability"][k], ms["instances"][k], fr["depth"][i], poses[i]) for k, i in enumerate(keys))
    fused = label_fusion.fuse_labels(vertices, keyframes, read_camera(fr), label_fusion.FusionParams(**f))
    w.put("vertex_labels", fused.labels)
    w.put("vertex_instances", fused.instances)
    w.put("confidence", fused.confidence)
    w.attrs["instances"] = label_fusion.instance_records(fused)
    metrics: dict = {"labelled_vertex_share": float((fused.labels > 0).mean()) if len(fused.labels) else 0.0}
    # The mesh lives in the tracker's frame: score_on_ground_truth aligns it as the score step does;
    # a short sequence reconstructs part of the room, hence the *_reconstructed variants too.
    scored = score_vertex_labels(fused.labels, inputs, transfer_m)
    if scored is not None:
        metrics.update(scored.metrics("labelfusion_"), gt_vertices_reconstructed_share=scored.reconstructed_share,
                       gt_vertices_observed_share=scored.observed_share)
        w.put("gt_confusion", scored.confusion)
        w.put("gt_confusion_all", scored.confusion_all)
        if "gt_vertex_instances" in fr:  # ScanNet instance-benchmark AP of the fused instances on the GT vertices
            preds = mask_metrics.transferred_instances(scored.nearest, fused.instances, fused.instance_table)
            ap = mask_metrics.instance_ap([(fr["gt_vertex_labels"][:], fr["gt_vertex_instances"][:], preds)])
            metrics.update(mask_metrics.ap_metrics(ap, "labelfusion_"))
    w.attrs["metrics"] = metrics
