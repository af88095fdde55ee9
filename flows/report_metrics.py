"""The metrics table of a run's report: ``metrics.json``'s scalars in groups (geometry, trajectory,
masks, semantics, timing, run), each with its value in a readable unit and a one-line meaning.

A key is described by the first pattern below that matches it (``*`` matches any run of
characters). A key no pattern knows still appears, under "other", with its bare value: a new
metric shows up before anyone writes its line here.
"""

from __future__ import annotations

import fnmatch
import html
import math
from typing import Any, Mapping

# (group, pattern, unit, meaning). Units: m (shown as mm / cm / m), share (shown in %), deg, s, fps,
# count, "" (as it is). Order inside a group is the order of the rows.
METRICS: tuple[tuple[str, str, str, str], ...] = (
    ("trajectory", "ate_rmse_m", "m", "camera position error, RMS over frames, after the rigid alignment of the estimate to the ground truth"),
    ("trajectory", "ate_mean_m", "m", "camera position error, mean (same alignment)"),
    ("trajectory", "ate_median_m", "m", "camera position error, median (same alignment)"),
    ("trajectory", "ate_max_m", "m", "camera position error, largest frame"),
    ("trajectory", "rpe_trans_rmse_m", "m", "drift: translation error of the relative motion between frames, RMS"),
    ("trajectory", "rpe_rot_rmse_deg", "deg", "drift: rotation error of the relative motion between frames, RMS"),
    ("trajectory", "ate_vs_reference_rmse_m", "m", "ATE against scoring.reference_trajectory instead of the ground truth"),
    ("trajectory", "rpe_vs_reference_trans_rmse_m", "m", "RPE translation against the reference trajectory"),
    ("trajectory", "reference_pairs", "count", "frames associated with the reference trajectory"),
    ("trajectory", "trajectory_pairs", "count", "frames with both an estimated and a ground-truth pose"),
    ("trajectory", "tracked_frames", "count", "frames the tracker gave a pose"),
    ("trajectory", "tracking_lost_frames", "count", "frames where tracking was lost"),
    ("trajectory", "tracking_relocalised_frames", "count", "frames recovered by relocalisation"),
    ("trajectory", "tracking_loop_closures", "count", "loop closures accepted"),
    ("trajectory", "gt_pose_correction_max", "", "largest correction of a ground-truth pose to the nearest rotation (reader)"),
    ("trajectory", "invalid_gt_poses", "count", "frames whose ground-truth pose was unusable"),
    ("geometry", "recon_accuracy_m", "m", "mean distance from the reconstruction to the ground-truth surface (lower is better)"),
    ("geometry", "recon_completeness_m", "m", "mean distance from the observed ground truth to the reconstruction (lower is better)"),
    ("geometry", "recon_precision", "share", "reconstructed surface within the threshold of the ground truth"),
    ("geometry", "recon_recall", "share", "observed ground truth within the threshold of the reconstruction"),
    ("geometry", "recon_fscore", "share", "harmonic mean of precision and recall"),
    ("geometry", "recon_threshold_m", "m", "distance threshold of precision and recall"),
    ("geometry", "recon_note", "", "why the reconstruction was not scored"),
    ("geometry", "gt_observed_share", "share", "share of the ground-truth surface the frames saw (what completeness counts)"),
    ("geometry", "mesh_vertices", "count", "vertices of the TSDF mesh (mesh.ply)"),
    ("geometry", "tsdf_integrated_frames", "count", "frames fused into the TSDF volume"),
    ("masks", "mask_agreement_vertices", "count", "mesh vertices seen by 2+ keyframes, over which masks are compared"),
    ("masks", "mask_agreement_coverage_*", "share", "share of (vertex, keyframe) sightings that carry a label"),
    ("masks", "mask_agreement_switches_*", "", "mean label changes per vertex across the keyframes that see it"),
    ("masks", "mask_agreement_pairs_*", "count", "(vertex, keyframe pair) comparisons counted"),
    ("masks", "mask_agreement_*", "share", "cross-view agreement of the masks on the mesh, no ground truth needed (raw R_rgb, filtered, consistent)"),
    ("masks", "mask_miou_*", "share", "2D mIoU of the masks against the frames' label images"),
    ("masks", "mask_coverage_*", "share", "share of pixels the masks label"),
    ("masks", "mask_consistency_raw", "share", "instance consistency across keyframes, before propagation"),
    ("masks", "mask_consistency", "share", "instance consistency across keyframes, after propagation"),
    ("masks", "mask_label_switches", "", "mean class changes of an instance across keyframes"),
    ("masks", "mask_keyframes", "count", "keyframes segmented"),
    ("semantics", "miou", "share", "the network's mean IoU on the ground-truth vertices the frames saw (ScanNet 20 classes)"),
    ("semantics", "macc", "share", "the network's mean class accuracy on the observed ground-truth vertices"),
    ("semantics", "miou_all", "share", "the network's mIoU on every ground-truth vertex, unseen ones included"),
    ("semantics", "macc_all", "share", "the network's mAcc on every ground-truth vertex"),
    ("semantics", "miou_reconstructed", "share", "the network's mIoU on the ground-truth vertices near the reconstruction"),
    ("semantics", "macc_reconstructed", "share", "the network's mAcc on the ground-truth vertices near the reconstruction"),
    ("semantics", "labelfusion_miou", "share", "label fusion's mIoU on the observed ground-truth vertices (the baseline)"),
    ("semantics", "labelfusion_macc", "share", "label fusion's mAcc on the observed ground-truth vertices"),
    ("semantics", "labelfusion_miou_*", "share", "label fusion's mIoU on another vertex set (all / reconstructed)"),
    ("semantics", "labelfusion_macc_*", "share", "label fusion's mAcc on another vertex set (all / reconstructed)"),
    ("semantics", "labelfusion_ap*", "share", "label fusion's instance average precision (ScanNet AP at IoU 0.5, 0.25, mean)"),
    ("semantics", "network", "", "the network checkpoint's name"),
    ("semantics", "network_labelled_vertex_share", "share", "mesh vertices the network labelled"),
    ("semantics", "labelled_vertex_share", "share", "mesh vertices label fusion labelled"),
    ("semantics", "gt_vertices_reconstructed_share", "share", "ground-truth vertices with a reconstructed vertex near them"),
    ("semantics", "gt_vertices_observed_share", "share", "ground-truth vertices the frames saw"),
    ("timing", "wall_seconds", "s", "the run's steps and outputs, end to end"),
    ("timing", "tracking_compile_seconds", "s", "the tracker's numba kernels compiled or loaded, before the timed frames"),
    ("run", "dataset", "", "dataset reader"),
    ("run", "scene", "", "scene"),
    ("run", "num_frames", "count", "frames in the sequence"),
    ("run", "num_keyframes", "count", "keyframes selected"),
    ("run", "skipped_frames", "count", "frames skipped as unreadable (dataset.on_bad_frame=skip)"),
)
GROUPS = ("geometry", "trajectory", "masks", "semantics", "timing", "run", "other")


def describe(key: str) -> tuple[str, str, str]:
    """(group, unit, meaning) of a metric key; ("other", "", "") when no pattern knows it."""
    for group, pattern, unit, meaning in METRICS:
        if fnmatch.fnmatchcase(key, pattern):
            return group, unit, meaning
    return "other", "", ""


def format_value(value: Any, unit: str) -> str:
    """The value in a readable unit: metres as mm below 1 cm, cm below 1 m; shares in percent."""
    if value is None:
        return "n/a"
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return html.escape(str(value))
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if unit == "m":
        a = abs(value)
        return f"{value * 1000:.2f} mm" if a < 0.01 else f"{value * 100:.2f} cm" if a < 1 else f"{value:.3f} m"
    if unit == "share":
        return f"{100 * value:.1f} %"
    if unit == "deg":
        return f"{value:.3f}°"
    if unit == "s":
        return f"{value:.1f} s"
    if unit == "fps":
        return f"{value:.1f} frames/s"
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def grouped_rows(metrics: Mapping[str, Any]) -> dict[str, list[dict[str, str]]]:
    """{group: [{"metric", "value", "meaning"}]} of the run's scalar metrics plus per-step times
    and rates (timing), groups in ``GROUPS`` order, rows in ``METRICS`` order."""
    rank = {p: i for i, (_, p, _, _) in enumerate(METRICS)}
    out: dict[str, list[tuple[int, dict[str, str]]]] = {g: [] for g in GROUPS}
    for key, value in metrics.items():
        if not (value is None or isinstance(value, (int, float, str, bool))):
            continue
        group, unit, meaning = describe(key)
        pattern = next((p for _, p, _, _ in METRICS if fnmatch.fnmatchcase(key, p)), None)
        out[group].append((rank.get(pattern, len(rank)), {"metric": key, "value": format_value(value, unit), "meaning": meaning}))
    for step, seconds in metrics.get("timings_s", {}).items():
        out["timing"].append((len(rank), {"metric": f"timings_s.{step}", "value": format_value(seconds, "s"),
                                          "meaning": f"the {step} step in this run ({'cached' if metrics.get('steps', {}).get(step, {}).get('cached') else 'computed'})"}))  # fmt: skip
    for what, fps in metrics.get("fps", {}).items():
        if fps:
            out["timing"].append((len(rank) + 1, {"metric": f"fps.{what}", "value": format_value(fps, "fps"),
                                                  "meaning": f"frames per second of {what.replace('_', ' ')}"}))  # fmt: skip
    return {g: [r for _, r in sorted(rows, key=lambda x: x[0])] for g, rows in out.items() if rows}


def metrics_html(metrics: Mapping[str, Any]) -> str:
    """One small table per group, side by side where the page is wide enough."""
    parts = []
    for group, rows in grouped_rows(metrics).items():
        body = "".join(f"<tr><td class='l'><code>{html.escape(r['metric'])}</code></td><td>{r['value']}</td>"
                       f"<td class='l m'>{html.escape(r['meaning'])}</td></tr>" for r in rows)  # fmt: skip
        parts.append(f"<div class='group'><h3>{html.escape(group)}</h3><table><tr><th>metric</th><th>value</th><th>meaning</th></tr>{body}</table></div>")
    return "".join(parts)
