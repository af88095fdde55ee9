"""A run's output folder: ``mesh.ply``, ``trajectory.txt`` (TUM), ``metrics.json``.

Files are written under a temporary name and renamed, so a killed run never leaves a half-written
output that looks finished.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import time
from importlib import metadata
from typing import Any, Mapping

import numpy as np
from omegaconf import OmegaConf

from flows.steps import SceneContext, StepOutcome
from flows.store import ArtifactRef
from tasks.io.trajectory import write_tum_trajectory

_PACKAGES = ("numpy", "open3d-cpu", "torch", "prefect", "hydra-core", "zarr", "pycolmap", "opencv-python-headless", "pandas")
_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _atomic_write(path: str, write) -> None:
    """``write(tmp)`` then rename to ``path``; the extension stays last (Open3D picks formats by it)."""
    stem, ext = os.path.splitext(path)
    tmp = f"{stem}.partial-{os.getpid()}{ext}"
    write(tmp)
    os.replace(tmp, path)


def write_mesh_ply(path: str, vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None = None) -> None:
    """Binary PLY (float xyz, uchar rgb, int vertex_indices), readable by Open3D, MeshLab, ScanNet tools."""
    import open3d as o3d

    mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.asarray(vertices, np.float64)), o3d.utility.Vector3iVector(np.asarray(faces, np.int32))
    )
    if colors is not None and len(colors):
        mesh.vertex_colors = o3d.utility.Vector3dVector(np.asarray(colors, np.float64) / 255.0)

    def write(tmp: str) -> None:
        if not o3d.io.write_triangle_mesh(tmp, mesh, write_ascii=False, compressed=False, write_vertex_normals=False):
            raise OSError(f"could not write mesh {tmp}")

    _atomic_write(path, write)


def git_revision() -> str:
    try:
        rev = subprocess.run(["git", "-C", _ROOT, "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10)
        dirty = subprocess.run(["git", "-C", _ROOT, "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True, timeout=10)
        if rev.returncode:
            return "unknown"
        return rev.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def provenance(cfg) -> dict[str, Any]:
    versions = {}
    for p in _PACKAGES:
        try:
            versions[p] = metadata.version(p)
        except metadata.PackageNotFoundError:
            versions[p] = None
    return {
        "git_revision": git_revision(),
        "python": platform.python_version(),
        "packages": versions,
        "seeds": {"dataset": cfg.dataset.get("seed"), "scoring": cfg.scoring.get("seed")},
        "config": OmegaConf.to_container(cfg, resolve=True),
    }


def _fps(po, ts) -> dict:
    """Frames per second of the tracker, of the TSDF integration, and of the two together from the
    first tracked frame to the mesh: the live mapping's end to end (``runner.live_mapping``), or
    the two steps' times added when the fusion ran after tracking. None where a step was not timed
    as such (ground-truth poses)."""
    pt, tt = po.attrs["timings"], ts.attrs["timings"]
    both = pt.get("live_mapping_fps")
    if both is None and pt.get("fps") and tt.get("compute_seconds"):
        seconds = pt.get("compute_seconds", 0.0) + tt["compute_seconds"]
        both = ts.attrs["num_integrated"] / seconds if seconds > 0 else None
    return {"tracking": pt.get("fps"), "tsdf": tt.get("fps"), "tracking_and_tsdf": both}


def write_run_outputs(
    ctx: SceneContext, refs: Mapping[str, ArtifactRef], outcomes: Mapping[str, StepOutcome], output_dir: str, started: float,
    skipped: Mapping[str, str] | None = None,
) -> dict[str, Any]:
    """Write the run's files; ``started`` (a perf_counter value) dates the run for ``wall_seconds``;
    ``skipped`` names the steps that did not run and why (``skipped_steps`` in metrics.json)."""
    store = ctx.store
    fr, po, ts, sc = (store.open(refs[k]) for k in ("frames", "poses", "tsdf", "score"))
    os.makedirs(output_dir, exist_ok=True)
    write_mesh_ply(os.path.join(output_dir, "mesh.ply"), ts["vertices"][:], ts["faces"][:], ts["colors"][:])
    _atomic_write(
        os.path.join(output_dir, "trajectory.txt"),
        lambda tmp: write_tum_trajectory(tmp, fr["timestamps"][:], po["poses"][:]),
    )
    if "labels" in refs:  # with the network run, its labels are the final output, label fusion's the baseline's
        _write_semantic_outputs(store.open(refs["labels"]), ts, output_dir, "_labelfusion" if "decode" in refs else "")
    if "decode" in refs:
        _write_vertex_labels(store.open(refs["decode"])["vertex_labels"][:], ts, output_dir, "")
    _write_per_class_table(store, refs, output_dir)
    metrics: dict[str, Any] = {
        "dataset": ctx.dataset,
        "scene": ctx.scene,
        "num_frames": int(fr.attrs["num_frames"]),
        "num_keyframes": int(po["keyframes"].shape[0]),
        "skipped_frames": len(fr.attrs["skipped_frames"]),
        "skipped_frame_reasons": fr.attrs["skipped_frames"],
        "invalid_gt_poses": len(fr.attrs["invalid_gt_poses"]),
        **({"gt_pose_correction_max": fr.attrs["pose_correction_max"]} if "pose_correction_max" in fr.attrs else {}),
        "tracked_frames": int(po.attrs["tracked_frames"]),
        "tracking_lost_frames": int(po.attrs["lost_frames"]),
        "tracking_relocalised_frames": int(po.attrs.get("relocalised_frames", 0)),
        "tracking_loop_closures": int(po.attrs.get("loop_closures", 0)),
        "tracking_compile_seconds": po.attrs["timings"].get("compile_seconds"),  # numba, before the timed loop
        "tsdf_integrated_frames": int(ts.attrs["num_integrated"]),
        "mesh_vertices": int(ts["vertices"].shape[0]),
        **dict(sc.attrs["metrics"]),
        **_step_metrics(store, refs, ("mask_agreement", "mask_score", "labels", "net_score")),
        **(_network_labels(store.open(refs["decode"])) if "decode" in refs and "net_score" not in refs else {}),
        "skipped_steps": dict(skipped or {}),
        "timings_s": {k: round(o.seconds, 3) for k, o in outcomes.items()},
        "fps": _fps(po, ts),
        "steps": {
            k: {"cached": o.cached, "key": o.ref.key, "uri": o.ref.uri, "compute_seconds": store.open(o.ref).attrs["timings"].get("compute_seconds")}
            for k, o in outcomes.items()
        },
        "provenance": provenance(ctx.cfg),
    }
    metrics["wall_seconds"] = round(time.perf_counter() - started, 3)  # steps + these outputs
    _atomic_write(
        os.path.join(output_dir, "metrics.json"),
        lambda tmp: open(tmp, "w").write(json.dumps(metrics, indent=2, default=_json_default) + "\n"),
    )
    if ctx.cfg.runner.get("report", True):  # report.html: tables and pictures of this run (flows/report.py)
        from flows.report import write_run_report

        write_run_report(store, refs, metrics, output_dir)
    return metrics


def _write_per_class_table(store, refs: Mapping[str, ArtifactRef], output_dir: str) -> None:
    """per_class.csv (the paper's Table II layout): a row per method whose step stored a confusion
    matrix on the ground-truth vertices (none without ground truth: no file)."""
    from tasks.metrics.tables import write_table2_csv

    rows = {}
    for method, step in (("label fusion", "labels"), ("network", "net_score")):
        g = store.open(refs[step]) if step in refs else None
        if g is not None and "gt_confusion" in g:
            rows[method] = g["gt_confusion"][:]
    if rows:
        _atomic_write(os.path.join(output_dir, "per_class.csv"), lambda tmp: write_table2_csv(tmp, rows))


def _step_metrics(store, refs: Mapping[str, ArtifactRef], steps) -> dict[str, Any]:
    """The ``metrics`` attrs of those of ``steps`` that ran, merged in that order."""
    out: dict[str, Any] = {}
    for step in steps:
        if step in refs:
            out.update(store.open(refs[step]).attrs.get("metrics", {}))
    return out


def _network_labels(decode) -> dict[str, Any]:
    """What is known of the network's labels without ground truth to score them on."""
    labels = decode["vertex_labels"][:]
    return {"network": decode.attrs["network"], "network_labelled_vertex_share": float((labels > 0).mean()) if len(labels) else 0.0}


def _write_vertex_labels(labels: np.ndarray, ts, output_dir: str, suffix: str) -> None:
    """semantic_mesh{suffix}.ply (NYU40 palette) and labels{suffix}.txt (ScanNet benchmark format)."""
    from tasks.segmentation import label_fusion

    _atomic_write(os.path.join(output_dir, f"semantic_mesh{suffix}.ply"),
                  lambda tmp: label_fusion.write_semantic_mesh_ply(tmp, ts["vertices"][:], ts["faces"][:], labels))  # fmt: skip
    _atomic_write(os.path.join(output_dir, f"labels{suffix}.txt"), lambda tmp: label_fusion.write_labels_txt(tmp, labels))


def _write_semantic_outputs(lb, ts, output_dir: str, suffix: str = "") -> None:
    """Label fusion's semantic_mesh{suffix}.ply, labels{suffix}.txt and instances.json."""
    from tasks.segmentation import label_fusion

    _write_vertex_labels(lb["vertex_labels"][:], ts, output_dir, suffix)
    _atomic_write(os.path.join(output_dir, "instances.json"),
                  lambda tmp: label_fusion.write_instances_json(tmp, list(lb.attrs["instances"])))  # fmt: skip


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)
