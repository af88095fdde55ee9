"""The geometry steps of a scene: ``frames`` (read and check every frame), ``poses`` (track, and
select the keyframes), ``tsdf`` (fuse and extract the mesh) and ``score`` (trajectory and mesh
against the ground truth). Each is a ``compute(ctx, inputs, writer)`` over its upstream artifacts
that calls pure functions of ``tasks/``; ``flows.pipeline`` declares them (upstream, config
subtrees, version) and ``flows.steps.run_step`` decides cached vs computed.

The pose step may fuse the TSDF while it tracks (``runner.live_mapping``) and hand the volume to
the tsdf step through ``ctx.pending["tsdf"]``: the hand-over is declared in ``flows.pipeline``
(``hands_to``), and ``compute_tsdf`` uses it only when it matches its own poses and settings.
"""

from __future__ import annotations

import contextlib
import logging
import time
from typing import Any, Mapping

import numpy as np
import zarr
from omegaconf import DictConfig, OmegaConf

from flows import datasets
from flows.artifacts import read_camera
from flows.steps import SceneContext
from flows.store import ArtifactWriter
from tasks.geometry import frames as frames_task
from tasks.mapping import tsdf_mesh as tsdf_task
from tasks.metrics import scoring as scoring_task
from tasks.tracking import keyframes as keyframes_task
from tasks.tracking import poses as tracking_task

log = logging.getLogger("semrecon")


# -- frames ---------------------------------------------------------------------------------------
def compute_frames(ctx: SceneContext, inputs: Mapping[str, zarr.Group], w: ArtifactWriter) -> None:
    seq = datasets.open_dataset_sequence(ctx.cfg.dataset)
    n = len(seq)
    if n == 0:
        raise ValueError(f"{seq.dataset}/{seq.name}: the sequence is empty ({seq.source})")
    cam = seq.depth_camera
    h, wd = cam.height, cam.width
    w.create("color", (n, h, wd, 3), np.uint8)
    w.create("depth", (n, h, wd), np.float32)
    if seq.has_labels:
        w.create("labels", (n, h, wd), np.uint16)
        w.create("instances", (n, h, wd), np.int32)
    valid = np.zeros(n, bool)
    gt_poses = np.full((n, 4, 4), np.nan)
    skipped: list[dict] = []
    invalid_gt: list[dict] = []
    on_bad = ctx.cfg.dataset.get("on_bad_frame", "error")
    with ctx.bar(n, "frames") as bar:
        # Each frame is read (rendered, decoded) and checked in prefetch's thread while this one
        # stores the previous frame: the two overlap on two cores. The synthetic renderer's
        # frames are independent and its renderer thread-safe, so two are rendered at once (one
        # ray-casts while the other shades); the readers of files read one at a time.
        workers = 2 if seq.dataset == "synthetic" else 1
        reads = frames_task.read_checked_frames(seq, workers)
        for i, frame, checked, err in frames_task.prefetch(reads, size=2):
            bar.update(1)
            if err is not None:
                if on_bad != "skip":
                    raise err
                log.warning("[%s] skipping frame %d: %s", ctx.scene, i, err)
                skipped.append({"frame": i, "reason": str(err)})
                continue
            if checked.problem:
                log.warning("[%s] skipping frame %d (%s): %s", ctx.scene, i, frame.source, checked.problem)
                skipped.append({"frame": i, "reason": f"{frame.source}: {checked.problem}"})
                continue
            if checked.gt_pose_problem and seq.has_poses:
                invalid_gt.append({"frame": i, "reason": checked.gt_pose_problem})
            valid[i] = True
            gt_poses[i] = checked.gt_pose
            w.append("color", i, checked.color)
            w.append("depth", i, checked.depth)
            if seq.has_labels and checked.labels is not None:
                w.append("labels", i, checked.labels)
                w.append("instances", i, checked.instances if checked.instances is not None else 0)
    if not valid.any():
        raise ValueError(f"{seq.dataset}/{seq.name}: no usable frame among {n} ({skipped[:3]} ...)")
    w.put("valid", valid)
    w.put("timestamps", np.asarray(seq.timestamps, dtype=np.float64))
    w.put("gt_poses", gt_poses)
    gt = seq.ground_truth()
    if gt is not None:
        w.put("gt_vertices", np.asarray(gt.vertices, dtype=np.float64))
        w.put("gt_faces", np.asarray(gt.faces, dtype=np.int64).reshape(-1, 3))
        if gt.vertex_labels is not None:
            w.put("gt_vertex_labels", np.asarray(gt.vertex_labels, dtype=np.uint16))
        if gt.vertex_instances is not None:
            w.put("gt_vertex_instances", np.asarray(gt.vertex_instances, dtype=np.int32))
    w.attrs.update(
        camera=cam.to_dict(),
        dataset=seq.dataset,
        scene=seq.name,
        source=seq.source,
        num_frames=n,
        has_gt_poses=bool(seq.has_poses and np.isfinite(gt_poses).all(axis=(1, 2)).any()),
        has_labels=bool(seq.has_labels),
        has_gt_mesh=gt is not None,
        skipped_frames=skipped,
        invalid_gt_poses=invalid_gt,
    )
    # What a reader recorded about its files (7-Scenes: pose_correction_max), spread so that the
    # datasets without any keep their frames digests.
    w.attrs.update(seq.attrs)


def _odometry():
    return tracking_task.OdometryParams, tracking_task.track_rgbd_odometry, "odometry"


def _icp():
    from tasks.tracking import icp_params, icp_tracker  # numba kernels: imported only when used

    return icp_params.ICPParams, icp_tracker.track_icp, "icp"


# RGB-D trackers: method -> (params dataclass, track function, config subtree), built lazily.
_TRACKERS = {"rgbd_odometry": _odometry, "icp": _icp}


# -- poses ----------------------------------------------------------------------------------------
def compute_poses(ctx: SceneContext, inputs: Mapping[str, zarr.Group], w: ArtifactWriter) -> None:
    fr = inputs["frames"]
    tcfg = ctx.cfg.tracker
    valid = fr["valid"][:]
    n = len(valid)
    t0 = time.perf_counter()
    lost = np.zeros(n, bool)
    if tcfg.method == "groundtruth":
        if not fr.attrs["has_gt_poses"]:
            raise ValueError(f"tracker=groundtruth: {ctx.dataset}/{ctx.scene} has no ground-truth poses")
        poses = np.where(valid[:, None, None], fr["gt_poses"][:], np.nan)
    elif tcfg.method == "file":
        from tasks.io.trajectory import read_trajectory

        stamps, file_poses = read_trajectory(tcfg.path)
        poses, _ = tracking_task.poses_from_trajectory(
            fr["timestamps"][:], stamps, file_poses, tcfg.max_difference_s, source=str(tcfg.path)
        )
        poses[~valid] = np.nan
    elif tcfg.method in _TRACKERS:
        params_cls, track, subtree = _TRACKERS[tcfg.method]()
        values = {k: tuple(v) if isinstance(v, list) else v for k, v in OmegaConf.to_container(tcfg[subtree]).items()}
        frames_iter = ((bool(valid[i]), fr["color"][i], fr["depth"][i]) for i in range(n))
        params = params_cls(**values)
        if tcfg.method == "icp":  # numba: compiled (or loaded from its cache) before the timed loop
            from tasks.tracking.icp_warmup import warm_up

            w.timings["compile_seconds"] = round(warm_up(read_camera(fr), params), 3)
            t0 = time.perf_counter()
        mode = live_mapping_mode(ctx, n, params)
        with live_fusion(ctx, fr, n, mode) as live, ctx.bar(n, "tracking" if live is None else "tracking+tsdf") as bar:
            res = track(frames_iter, n, read_camera(fr), params, progress=bar.update,
                        on_frame=None if live is None else live.submit)
            tracked_at = time.perf_counter()
            if live is not None:
                _finish_live(ctx, live, w, t0)
        # The tracker's own rate: the time it waited for a lagging live fusion is the fusion's.
        tracking_seconds = tracked_at - t0 - (live.wait_seconds if live is not None else 0.0)
        poses, lost = res.poses, res.lost
        if hasattr(res, "relocalised"):  # the ICP tracker: recovered frames and loop closures
            w.put("relocalised", res.relocalised)
            w.attrs.update(relocalised_frames=int(res.relocalised.sum()), loop_closures=len(res.loops),
                           tracker_keyframes=[int(k) for k in res.keyframes])
        w.put("fitness", res.fitness.astype(np.float32))
        # Per-frame times differ from run to run for the same poses: beside the content, never in
        # its digest (a recomputed pose step with the same poses keeps every downstream key).
        w.timings["frame_seconds"] = [round(float(s), 6) for s in res.seconds]
    else:
        raise ValueError(f"tracker.method must be one of {sorted(_TRACKERS) + ['groundtruth', 'file']}, got {tcfg.method!r}")
    seconds = tracking_seconds if tcfg.method in _TRACKERS else time.perf_counter() - t0
    k = ctx.cfg.keyframes
    keys = keyframes_task.select_keyframes(poses, k.mode, k.every_n, k.min_translation_m, k.min_rotation_deg)
    w.put("poses", poses)
    w.put("lost", lost)
    w.put("keyframes", keys)
    tracked = int(np.all(np.isfinite(poses.reshape(n, -1)), axis=1).sum())
    w.attrs.update(method=str(tcfg.method), tracked_frames=tracked, lost_frames=int(lost.sum()))
    w.timings.update(tracking_seconds=seconds, fps=(tracked / seconds) if seconds > 0 else None)


def live_mapping_mode(ctx: SceneContext, num_frames: int, params: Any) -> str | None:
    """How the TSDF is fused while this pose step tracks (``runner.live_mapping``): "process",
    "thread" or None (the tsdf step fuses after tracking, reading the frames again). ``auto``: a
    child process for sequences of ``runner.live_mapping_process_min_frames`` or more where this
    process may start one, else a thread. A child first imports Open3D (2.7 s), a thread
    shares the GIL: on the 150-frame demo a thread ran tracking + fusion at 31.8 fps, a child at
    23.4 fps, one after the other 19.7 fps (DESIGN.md "Live mapping")."""
    from tasks.mapping import live_fusion

    mode = str(OmegaConf.select(ctx.cfg, "runner.live_mapping", default="off") or "off")
    if mode not in ("auto", "off", *live_fusion.MODES):
        raise ValueError(f"runner.live_mapping must be auto, process, thread or off, got {mode!r}")
    if mode == "off":
        return None
    loop_closure = getattr(getattr(params, "loop_closure", None), "enabled", False)
    if loop_closure:  # it moves the poses after the last frame: a live volume would be fused again
        log.info("[%s] live mapping off: loop closure corrects the poses after the last frame", ctx.scene)
        return None
    if mode == "auto":
        long = num_frames >= int(OmegaConf.select(ctx.cfg, "runner.live_mapping_process_min_frames", default=300))
        return "process" if long and live_fusion.can_start_processes() else "thread"
    if mode == "process" and not live_fusion.can_start_processes():
        raise ValueError("runner.live_mapping=process: this is a daemonic worker process, which may not start "
                         "one; use runner.live_mapping=thread or auto")
    return mode


def live_fusion(ctx: SceneContext, fr: zarr.Group, num_frames: int, mode: str | None):
    """The fusion beside the tracker (a context manager; None inside when ``mode`` is None)."""
    if mode is None:
        return contextlib.nullcontext()
    from tasks.mapping import live_fusion as lf

    params = tsdf_task.TSDFParams(**OmegaConf.to_container(ctx.cfg.tsdf))
    slots = int(OmegaConf.select(ctx.cfg, "runner.live_mapping_slots", default=8))
    return lf.LiveFusion(read_camera(fr), params, num_frames, mode, slots)


def _finish_live(ctx: SceneContext, live, w: ArtifactWriter, t0: float) -> None:
    """Hand the live volume to the TSDF step. A fusion that failed is logged and left to the TSDF
    step to redo after tracking (its own error, if any, is the one the user should see).
    ``live_mapping_seconds``: tracking plus fusion plus marching cubes, end to end, from ``t0``."""
    try:
        result = live.finish()
    except (RuntimeError, ValueError) as e:
        log.warning("[%s] live mapping failed; the tsdf step fuses after tracking: %s", ctx.scene, e)
        return
    ctx.pending["tsdf"] = result
    end_to_end = time.perf_counter() - t0
    w.timings.update(live_mapping=result.mode, live_mapping_wait_seconds=round(result.wait_seconds, 3),
                     live_mapping_seconds=round(end_to_end, 3),
                     live_mapping_fps=result.fusion.num_integrated / end_to_end if end_to_end > 0 else None)


def poses_version(cfg: DictConfig) -> str:
    version = f"{tracking_task.VERSION}.{keyframes_task.VERSION}"
    if cfg.tracker.method == "icp":
        from tasks.tracking import icp_tracker, loop_closure, relocalisation

        version += f".icp{icp_tracker.VERSION}.lc{loop_closure.VERSION}.rl{relocalisation.VERSION}"
    return version


# -- tsdf -----------------------------------------------------------------------------------------
def compute_tsdf(ctx: SceneContext, inputs: Mapping[str, zarr.Group], w: ArtifactWriter) -> None:
    fr, po = inputs["frames"], inputs["poses"]
    poses = po["poses"][:]
    n = len(poses)
    params = tsdf_task.TSDFParams(**OmegaConf.to_container(ctx.cfg.tsdf))
    live = ctx.pending.pop("tsdf", None)  # fused while the pose step tracked (runner.live_mapping)
    if live is not None and live.matches(poses, params):
        res = live.fusion
        w.timings.update(live_mapping=live.mode, fusion_cpu_seconds=live.fusion_cpu_seconds)
        log.info("[%s] tsdf    fused while tracking (%s)", ctx.scene, live.mode)
    else:
        frames_iter = (
            (poses[i], fr["color"][i], fr["depth"][i]) if np.all(np.isfinite(poses[i])) else (poses[i], None, None)
            for i in range(n)
        )
        with ctx.bar(n, "tsdf") as bar:
            res = tsdf_task.fuse_tsdf(frames_iter, read_camera(fr), params, progress=bar.update)
    m = res.mesh
    w.put("vertices", m.vertices)
    w.put("faces", m.faces)
    w.put("colors", m.colors)
    w.put("normals", m.normals)
    w.attrs["num_integrated"] = res.num_integrated
    w.timings.update(
        integrate_seconds=res.integrate_seconds,
        extract_seconds=res.extract_seconds,
        fps=res.num_integrated / res.integrate_seconds if res.integrate_seconds > 0 else None,
    )


# -- score ----------------------------------------------------------------------------------------
def compute_score(ctx: SceneContext, inputs: Mapping[str, zarr.Group], w: ArtifactWriter) -> None:
    fr, po, ts = inputs["frames"], inputs["poses"], inputs["tsdf"]
    has_mesh = "gt_vertices" in fr
    arrays = scoring_task.SceneArrays(
        camera=read_camera(fr),
        timestamps=fr["timestamps"][:],
        valid=fr["valid"][:],
        gt_poses=fr["gt_poses"][:],
        est_poses=po["poses"][:],
        depth=lambda i: fr["depth"][i],
        rec_vertices=ts["vertices"][:],
        rec_faces=ts["faces"][:],
        gt_vertices=fr["gt_vertices"][:] if has_mesh else None,
        gt_faces=fr["gt_faces"][:] if has_mesh else None,
    )
    scored = scoring_task.score_scene_and_vertices(arrays, OmegaConf.to_container(ctx.cfg.scoring, resolve=True))
    w.attrs["metrics"] = scored.metrics
    if scored.gt_vertex_observed is not None:  # the vertices the semantic scores count (labels, net_score)
        w.put("gt_vertex_observed", scored.gt_vertex_observed)
