"""The ``reconstruct_scene`` Prefect flow: frames -> poses -> tsdf -> score, then the run's outputs.

Tasks pass ``ArtifactRef`` (uri + digest), never arrays. Prefect's own result cache is off: its
default key holds the run id (no reuse across runs) and would not know when an artifact was
deleted, so the store decides what is done (``flows.steps.run_step``), whatever Prefect remembers.
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import dataclass, field
from typing import Any, Callable

from omegaconf import DictConfig, OmegaConf

from flows import config as _config  # noqa: F401  (registers the resolvers)
from flows import datasets, outputs
from flows.semantic_steps import SEMANTIC_STEPS
from flows.steps import GEOMETRY_STEPS, SceneContext, StepOutcome, run_step
from flows.store import ArtifactRef, ArtifactStore
from tasks.segmentation import segmenters

log = logging.getLogger("semrecon")

STEPS = {s.name: s for s in (*GEOMETRY_STEPS, *SEMANTIC_STEPS)}

StepRunner = Callable[[str, SceneContext, dict[str, ArtifactRef]], StepOutcome]


@dataclass
class RunResult:
    output_dir: str
    metrics: dict[str, Any]
    outcomes: dict[str, StepOutcome] = field(default_factory=dict)


def _network_steps(cfg: DictConfig) -> tuple:
    """The network's steps for this config (none without a checkpoint); torch is imported only then."""
    if OmegaConf.select(cfg, "network.checkpoint") is None:
        return ()
    from flows import network_steps

    return network_steps.network_steps(cfg)


def _step(step_name: str, cfg: DictConfig):
    """The step of that name; the network's depend on the checkpoint (no 2D stages for a 3D-only net)."""
    if step_name in STEPS:
        return STEPS[step_name]
    from flows import network_steps

    return network_steps.network_step(step_name, cfg)


def _direct(step_name: str, ctx: SceneContext, upstream: dict[str, ArtifactRef]) -> StepOutcome:
    return run_step(_step(step_name, ctx.cfg), ctx, upstream)


def reconstruct(cfg: DictConfig, output_dir: str, step_runner: StepRunner = _direct) -> RunResult:
    """Run (or reuse) every step of one scene and write its outputs to ``output_dir``."""
    t0 = time.perf_counter()
    ctx = SceneContext(
        store=ArtifactStore(cfg.paths.store),
        dataset=str(cfg.dataset.name),
        scene=datasets.scene_id(cfg.dataset),
        cfg=cfg,
        progress=bool(cfg.runner.progress),
    )
    net_steps = _network_steps(cfg)  # a missing checkpoint fails here, before any work
    outcomes: dict[str, StepOutcome] = {}
    refs: dict[str, ArtifactRef] = {}
    for step in GEOMETRY_STEPS:
        outcome = step_runner(step.name, ctx, {u: refs[u] for u in step.upstream})
        outcomes[step.name], refs[step.name] = outcome, outcome.ref
    ctx.pending.clear()  # a live TSDF volume that the tsdf step did not need (it was cached)
    frames = ctx.store.open(refs["frames"])
    skipped: dict[str, str] = {}  # step (or group) -> why it did not run, one console line each
    semantic_reason = semantic_skip_reason(cfg, bool(frames.attrs["has_labels"]), ctx)
    if semantic_reason is None:
        for step in SEMANTIC_STEPS:
            if step.name == "mask_score" and not frames.attrs["has_labels"]:
                skipped[step.name] = ("the frames have no 2D labels to score the masks against; their cross-view "
                                      "agreement (mask_agreement_*) needs none")  # fmt: skip
                continue
            outcome = step_runner(step.name, ctx, {u: refs[u] for u in step.upstream})
            outcomes[step.name], refs[step.name] = outcome, outcome.ref
    else:
        skipped["segment, masks, labels, mask_agreement"] = semantic_reason
    if not net_steps:
        skipped["network"] = "network.checkpoint=null"
    elif str(cfg.network.masks) == "oracle" and not frames.attrs["has_labels"]:
        skipped["network"] = f"network.masks=oracle reads the frames' 2D labels and {ctx.dataset}/{ctx.scene} has none"
    elif "masks" not in refs:
        skipped["network"] = f"it reads the semantic steps' masks, which did not run ({semantic_reason})"
    else:
        for step in net_steps:
            if step.name == "net_score" and "gt_vertex_labels" not in frames:
                skipped[step.name] = f"{ctx.dataset}/{ctx.scene} has no labelled ground-truth mesh to score the network's labels on"
                continue
            outcome = step_runner(step.name, ctx, {u: refs[u] for u in step.upstream})
            outcomes[step.name], refs[step.name] = outcome, outcome.ref
    metrics = outputs.write_run_outputs(ctx, refs, outcomes, output_dir, started=t0, skipped=skipped)
    return RunResult(output_dir, metrics, outcomes)


def semantic_skip_reason(cfg: DictConfig, has_labels: bool, ctx: SceneContext) -> str | None:
    """Why the 2D semantic steps do not run for this config and scene (None: they run). The
    ``oracle`` and ``simulated`` segmenters are built from the frames' 2D labels, which real RGB-D
    sequences do not have; the ``model`` segmenter needs none."""
    backend = str(cfg.segmenter.backend)
    if backend == "none":
        return "segmenter=none"
    if backend in segmenters.NEEDS_GROUND_TRUTH and not has_labels:
        return (f"segmenter={backend} is built from 2D labels and {ctx.dataset}/{ctx.scene} has none; "
                "use segmenter=model segmenter.path=<a YOLO-seg .onnx>")
    return None


def _prefect_runner() -> StepRunner:
    from prefect import task
    from prefect.cache_policies import NO_CACHE

    @task(cache_policy=NO_CACHE, persist_result=False, log_prints=False)
    def step(step_name: str, ctx: SceneContext, upstream: dict[str, ArtifactRef]) -> StepOutcome:
        return run_step(_step(step_name, ctx.cfg), ctx, upstream)

    def runner(step_name: str, ctx: SceneContext, upstream: dict[str, ArtifactRef]) -> StepOutcome:
        return step.with_options(name=step_name, task_run_name=f"{ctx.scene}/{step_name}")(step_name, ctx, upstream)

    return runner


def reconstruct_scene_flow():
    """The Prefect flow object (built lazily so importing this module does not import Prefect)."""
    from prefect import flow

    @flow(name="reconstruct_scene", persist_result=False, log_prints=False, validate_parameters=False)
    def reconstruct_scene(cfg: dict, output_dir: str) -> dict:
        return reconstruct(OmegaConf.create(cfg), output_dir, _prefect_runner()).metrics

    return reconstruct_scene


def _quiet_prefect() -> None:
    """Prefect's run loggers at the configured level (PREFECT_LOGGING_LEVEL, WARNING by default):
    Hydra's logging set-up otherwise lets their INFO lines through to the console."""
    level = os.environ.get("PREFECT_LOGGING_LEVEL", "WARNING")
    for name in ("prefect", "prefect.flow_runs", "prefect.task_runs", "httpx"):
        logging.getLogger(name).setLevel(level)


def run_scene(cfg: DictConfig, output_dir: str) -> dict[str, Any]:
    """Entry point of ``semrecon run``: the flow under Prefect, or plain calls with runner.orchestrator=none."""
    os.makedirs(output_dir, exist_ok=True)
    if cfg.runner.orchestrator == "prefect":
        container = OmegaConf.to_container(cfg, resolve=True)
        flow = reconstruct_scene_flow()
        _quiet_prefect()
        from flows.prefect_api import prefect_api

        # A standing server, or our ephemeral one: retried at start-up, gone with this process even
        # when it is SIGKILLed (Prefect's own outlived its run), its failure names the remedy.
        with prefect_api(cfg.runner.get("prefect_api_url")):
            return flow(container, output_dir)
    if cfg.runner.orchestrator != "none":
        raise ValueError(f"runner.orchestrator must be 'prefect' or 'none', got {cfg.runner.orchestrator!r}")
    return reconstruct(cfg, output_dir).metrics


def summary_lines(metrics: dict[str, Any], output_dir: str) -> list[str]:
    keys = ("num_frames", "num_keyframes", "tracking_lost_frames", "ate_rmse_m", "ate_vs_reference_rmse_m",
            "recon_accuracy_m", "recon_completeness_m", "recon_fscore", "mask_agreement_raw", "mask_agreement_consistent",
            "miou", "macc", "labelfusion_miou")  # fmt: skip
    shown = {k: metrics[k] for k in keys if metrics.get(k) is not None}
    steps = ", ".join(f"{k}={'cached' if v['cached'] else 'computed'}" for k, v in metrics["steps"].items())
    fps = ", ".join(f"{k}={v:.1f}" for k, v in metrics.get("fps", {}).items() if v)
    return [
        "metrics: " + json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in shown.items()}),
        *(f"not run: {name}: {why}" for name, why in metrics.get("skipped_steps", {}).items()),
        f"steps: {steps}" + (f"; fps: {fps}" if fps else ""),
        f"outputs: {output_dir}",
    ]
