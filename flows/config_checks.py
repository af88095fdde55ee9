"""Value checks of a composed config (``flows.validation`` runs them before the first step):
ranges and choices (``RANGES``), required values, files that must exist, and a look at a few
frames' depth when ``dataset.depth_scale`` is set. Each problem is one line naming its option."""

from __future__ import annotations

import math
import os
from typing import Any, Callable, Optional

import numpy as np
from omegaconf import DictConfig, OmegaConf

Check = Callable[[Any], Optional[str]]  # a value -> None (fine) or what is wrong with it


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def positive(v: Any) -> Optional[str]:
    return None if _is_number(v) and v > 0 else "must be a positive number"


def at_least(lo: float) -> Check:
    return lambda v: None if _is_number(v) and v >= lo else f"must be a number >= {lo}"


def integer(lo: int) -> Check:
    return lambda v: None if isinstance(v, int) and not isinstance(v, bool) and v >= lo else f"must be an integer >= {lo}"


def interval(lo: float, hi: float, hi_open: bool = False) -> Check:
    def check(v: Any) -> Optional[str]:
        inside = _is_number(v) and lo <= v and (v < hi if hi_open else v <= hi)
        return None if inside else f"must be in [{lo:g}, {hi:g}{')' if hi_open else ']'}"

    return check


def one_of(*choices: Any) -> Check:
    return lambda v: None if v in choices else "must be one of " + ", ".join(map(str, choices))


def optional(check: Check) -> Check:
    return lambda v: None if v is None else check(v)


UNIT = interval(0.0, 1.0)

# option -> check, applied where the option is in the config (the dataclasses' __post_init__
# checks run after these, as a backstop: flows.validation.BUILDERS).
RANGES: dict[str, Check] = {
    "dataset.num_frames": integer(1), "dataset.width": integer(1), "dataset.height": integer(1),
    "dataset.depth_scale": optional(positive), "dataset.max_depth": optional(positive),
    "dataset.stride": optional(integer(1)), "dataset.max_frames": optional(integer(1)),
    "dataset.on_bad_frame": one_of("error", "skip"),
    "tracker.method": one_of("icp", "rgbd_odometry", "groundtruth", "file"),
    "tracker.max_difference_s": positive,
    "tracker.icp.depth_max_m": positive, "tracker.icp.huber_m": positive, "tracker.icp.num_threads": integer(0),
    "tracker.odometry.num_threads": integer(0),
    "tracker.odometry.scale": interval(0.0, 1.0), "tracker.odometry.depth_max": positive,
    "tracker.odometry.method": one_of("hybrid", "point_to_plane", "intensity"),
    "keyframes.mode": one_of("motion", "every_n"), "keyframes.every_n": integer(1),
    "keyframes.min_translation_m": at_least(0), "keyframes.min_rotation_deg": at_least(0),
    "tsdf.voxel_size": positive, "tsdf.trunc_voxels": positive, "tsdf.depth_max": positive,
    "tsdf.block_resolution": integer(1), "tsdf.block_count": integer(1), "tsdf.weight_threshold": at_least(0),
    "segmenter.backend": one_of("simulated", "oracle", "model", "none"),
    "segmenter.strength": UNIT, "segmenter.score_threshold": UNIT, "segmenter.iou_threshold": UNIT,
    "segmenter.mask_threshold": UNIT, "segmenter.max_detections": integer(1), "segmenter.threads": integer(1),
    "masks.t_iou": interval(0.0, 1.0, hi_open=True), "masks.t_p1": UNIT, "masks.t_p2": UNIT,
    "masks.t_create": UNIT, "masks.voxel_size_m": positive, "masks.rule": one_of("evidence", "paper"),
    "masks.unsupported": one_of("detection", "drop"),
    "fusion.mode": one_of("count", "bayes"), "fusion.depth_tol_m": at_least(0), "fusion.depth_tol_rel": at_least(0),
    "fusion.min_instance_vertices": integer(0), "fusion.transfer_distance_m": positive,
    "network.masks": one_of("consistent", "raw", "oracle"), "network.num_views": integer(1),
    "network.view_selection": one_of("spread", "coverage"), "network.classes": one_of("all", "views"),
    "network.transfer_distance_m": positive, "network.threads": integer(1),
    "scoring.threshold_m": positive, "scoring.gt_density_per_m2": positive,
    "scoring.visibility_frame_stride": integer(1), "scoring.visibility_tolerance_m": positive,
    "scoring.visibility_max_depth": optional(positive), "scoring.rpe_delta_frames": integer(1),
    "scoring.max_difference_s": positive,
    "runner.orchestrator": one_of("prefect", "none"), "runner.frame_progress": one_of("auto", "bar", "log"),
    "runner.live_mapping": one_of("auto", "process", "thread", "off"), "runner.progress_log_s": at_least(0),
    "runner.live_mapping_slots": integer(1), "runner.live_mapping_process_min_frames": integer(0),
    "batch.runner": one_of("sequential", "threads", "processes", "dask"), "batch.workers": integer(1),
    "batch.num_scenes": integer(1),
    "train.epochs": integer(1), "train.lr": positive, "train.momentum": UNIT, "train.weight_decay": at_least(0),
    "train.lr_schedule": one_of("constant", "poly", "cosine"), "train.batch_scenes": integer(1),
    "train.num_views": integer(1), "train.target_distance_m": positive, "train.checkpoint_every": integer(0),
    "train.mask_views": UNIT, "train.mask_segmenter": one_of("simulated", "oracle"),  # masks from 2D labels
}

# Required values (``???`` in the YAML) and what to give.
_HINTS = {
    "dataset.root": "the dataset's folder",
    "segmenter.path": "the segmenter's .onnx file (segmenter=model)",
    "tracker.path": "the trajectory file (tracker=file: TUM text, Redwood .log or a ScanNet pose/ folder)",
}


def _get(values: dict, dotted: str) -> tuple[bool, Any]:
    node: Any = values
    for part in dotted.split("."):
        if not isinstance(node, dict) or part not in node:
            return False, None
        node = node[part]
    return True, node


def missing_problems(cfg: DictConfig) -> list[str]:
    """Options left at ``???``."""
    out = []

    def walk(node: DictConfig, prefix: str) -> None:
        for key in node.keys():
            if OmegaConf.is_missing(node, key):
                name = f"{prefix}{key}"
                out.append(f"{name} is required: give {name}=<{_HINTS.get(name, 'a value')}>")
            else:
                child = node._get_node(key)
                if OmegaConf.is_dict(child):
                    walk(child, f"{prefix}{key}.")

    walk(cfg, "")
    return out


def range_problems(values: dict) -> list[str]:
    out = []
    for name, check in RANGES.items():
        present, v = _get(values, name)
        if present and v != "???":
            why = check(v)
            if why:
                out.append(f"{name}={v!r}: {why}")
    return out


def _local(path: Any) -> bool:
    return isinstance(path, str) and path != "???" and "://" not in path


def file_problems(values: dict) -> list[str]:
    """Files and folders the run will read, checked before it starts."""
    wanted: list[tuple[str, str]] = []  # (option, "file" | "dir" | "any")
    backend = _get(values, "segmenter.backend")[1]
    if backend == "model":
        wanted += [("segmenter.path", "file"), ("segmenter.class_map", "file")]
    if _get(values, "tracker.method")[1] == "file":
        wanted.append(("tracker.path", "any"))
    dataset = _get(values, "dataset.name")[1]
    if dataset not in (None, "synthetic"):
        wanted.append(("dataset.root", "any"))
    wanted += [("network.checkpoint", "file"), ("scoring.reference_trajectory", "any"), ("batch.scenes_file", "file")]
    wanted += [(k, "any") for k in ("trajectory", "mesh", "labels")]  # semrecon score
    out = []
    for name, kind in wanted:
        present, path = _get(values, name)
        if not present or path is None or not _local(path):
            continue
        if not os.path.exists(path):
            out.append(f"{name}={path}: no such {'file' if kind == 'file' else 'file or folder'}")
        elif kind == "file" and not os.path.isfile(path):
            out.append(f"{name}={path}: not a file")
    return out


def _depth_range(values: dict) -> tuple[float, float, str]:
    """The depth (metres) the configured steps use: the tracker's, else the TSDF's."""
    t = values.get("tracker") or {}
    if t.get("method") == "icp":
        from tasks.tracking.icp_params import ICPParams

        icp = {**{"depth_min_m": ICPParams.depth_min_m, "depth_max_m": ICPParams.depth_max_m}, **(t.get("icp") or {})}
        return float(icp["depth_min_m"]), float(icp["depth_max_m"]), "tracker.icp.depth_min_m / depth_max_m"
    if t.get("method") == "rgbd_odometry":
        return 0.0, float((t.get("odometry") or {}).get("depth_max", 4.0)), "tracker.odometry.depth_max"
    return 0.0, float((values.get("tsdf") or {}).get("depth_max", 4.0)), "tsdf.depth_max"


def depth_problems(values: dict, probes: int = 3) -> list[str]:
    """With ``dataset.depth_scale`` set on a real dataset: read a few frames and refuse a scale that
    puts every depth outside the range the steps use (millimetres read as metres)."""
    d = values.get("dataset") or {}
    scale = d.get("depth_scale")
    if d.get("name") in (None, "synthetic") or scale is None:
        return []
    from flows.datasets import open_dataset_sequence

    try:
        seq = open_dataset_sequence(OmegaConf.create(d))
        n = len(seq)
        picks = sorted({0, n // 2, n - 1}) if n else []
        depths = [np.asarray(seq[i].depth, np.float64) for i in picks[:probes]]
    except (ValueError, TypeError, OSError, IndexError):
        return []  # the frames step names what is wrong with the dataset itself
    valid = np.concatenate([z[np.isfinite(z) & (z > 0)] for z in depths]) if depths else np.zeros(0)
    lo, hi, used = _depth_range(values)
    frames = ", ".join(map(str, picks))
    if valid.size == 0:
        return [f"dataset.depth_scale={scale}: frames {frames} have no valid depth pixel"
                + (f" at dataset.max_depth={d.get('max_depth')}" if d.get("max_depth") else "")]
    if np.any((valid >= lo) & (valid <= hi)):
        return []
    median = float(np.median(valid))
    suggest = scale * 10.0 ** round(math.log10(median / 2.0))  # the power of ten that puts the median near 2 m
    return [f"dataset.depth_scale={scale}: the depths read from frames {frames} lie in "
            f"[{valid.min():.3g}, {valid.max():.3g}] m, outside [{lo:g}, {hi:g}] m ({used}); "
            f"the raw units per metre look like dataset.depth_scale={suggest:g} "
            f"(or dataset.depth_scale=null for the format's own)"]
