"""The ``reconstruct_scene`` Prefect flow: the steps of ``flows.pipeline``'s plan, then the run's outputs.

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
from flows import datasets, outputs, pipeline
from flows.steps import SceneContext, StepOutcome, run_step
from flows.store import ArtifactRef, ArtifactStore

log = logging.getLogger("semrecon")

StepRunner = Callable[[str, SceneContext, dict[str, ArtifactRef]], StepOutcome]


@dataclass
class RunResult:
    output_dir: str
    metrics: dict[str, Any]
    outcomes: dict[str, StepOutcome] = field(default_factory=dict)


def _direct(step_name: str, ctx: SceneContext, upstream: dict[str, ArtifactRef]) -> StepOutcome:
    return run_step(pipeline.step_named(step_name, ctx.cfg), ctx, upstream)


def reconstruct(cfg: DictConfig, output_dir: str, step_runner: StepRunner = _direct) -> RunResult:
    """Run (or reuse) the steps ``flows.pipeline.plan`` gives for this config and scene, in its
    order, and write the run's outputs to ``output_dir``. The plan is made from the config first
    (a bad checkpoint fails here, before any work), then again from the frames once the frames
    step has them (the semantic steps need 2D labels, the scores a ground-truth mesh)."""
    t0 = time.perf_counter()
    ctx = SceneContext(
        store=ArtifactStore(cfg.paths.store),
        dataset=str(cfg.dataset.name),
        scene=datasets.scene_id(cfg.dataset),
        cfg=cfg,
        progress=bool(cfg.runner.progress),
    )
    planned = pipeline.plan(cfg)
    outcomes: dict[str, StepOutcome] = {}
    refs: dict[str, ArtifactRef] = {}
    while len(outcomes) < len(planned.steps):
        step = planned.steps[len(outcomes)]
        ctx.position = (len(outcomes) + 1, len(planned.steps))
        outcome = step_runner(step.name, ctx, {u: refs[u] for u in step.upstream})
        outcomes[step.name], refs[step.name] = outcome, outcome.ref
        pipeline.hand_over_done(ctx, step)
        if step.name == "frames":  # what the frames hold decides the rest (a plan keeps its order)
            planned = pipeline.plan(cfg, ctx.store.open(outcome.ref))
            assert planned.names[0] == "frames", planned.names
    ctx.pending.clear()
    metrics = outputs.write_run_outputs(ctx, refs, outcomes, output_dir, started=t0, skipped=planned.skipped)
    return RunResult(output_dir, metrics, outcomes)


def _prefect_runner() -> StepRunner:
    from prefect import task
    from prefect.cache_policies import NO_CACHE

    @task(cache_policy=NO_CACHE, persist_result=False, log_prints=False)
    def step(step_name: str, ctx: SceneContext, upstream: dict[str, ArtifactRef]) -> StepOutcome:
        return _direct(step_name, ctx, upstream)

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
