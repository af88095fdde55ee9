"""The step machinery: ``SceneContext`` (what every step of one scene run needs besides its
inputs), ``Step`` (name, version, config keys, upstream steps, compute function) and ``run_step``,
the one place that decides cached vs computed. The steps themselves live in
``flows.geometry_steps``, ``flows.semantic_steps`` and ``flows.network_steps``; which run, in
which order and when is declared once, in ``flows.pipeline``.

From a step's name, version, config and the digests of its upstream artifacts the store derives
its cache key (``flows.store.cache_key``).
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

import zarr
from omegaconf import DictConfig, OmegaConf

from flows import store_integrity
from flows.progress import LogProgress, frame_bar
from flows.store import ArtifactRef, ArtifactStore, ArtifactWriter, cache_key

log = logging.getLogger("semrecon")


@dataclass
class SceneContext:
    """What every step of one scene run needs besides its inputs."""

    store: ArtifactStore
    dataset: str
    scene: str
    cfg: DictConfig
    progress: bool = True
    # Results a step computed for a later step of this run, by name (the TSDF volume fused while
    # the pose step tracked: ``hands_to`` in ``flows.pipeline``); the later step checks that they
    # match its inputs before using them.
    pending: dict = field(default_factory=dict)
    # (k, n): the step about to run is the k-th of the n this run plans (``flows.pipeline.plan``);
    # ``run_step`` puts it on its log line, where the console's step counter shows it.
    position: tuple[int, int] | None = None

    def bar(self, total: int, what: str) -> "Any | LogProgress":
        """Frame progress of one step (``flows.progress.frame_bar``)."""
        return frame_bar(self.cfg, self.scene, total, what, self.progress)


# Why a step does not run for this config and these frames (None: it runs). ``frames`` is the
# frames step's artifact, or None before it exists: a reason that needs the frames is then None.
RunsWhen = Callable[[DictConfig, "zarr.Group | None"], "str | None"]


def runs_always(cfg: DictConfig, frames: "zarr.Group | None") -> str | None:
    return None


def always_in_graph(cfg: DictConfig) -> bool:
    return True


@dataclass(frozen=True)
class Step:
    """One row of the step graph (``flows.pipeline``). ``name``, ``version``, ``config_keys`` and the
    digests of the ``upstream`` artifacts make the cache key; the rest says when the step runs:

    * ``runs_when(cfg, frames)``: why it does not run for this config and scene (None: it runs),
      the reason of the run's ``not run: <step>: <why>`` line and ``skipped_steps``;
    * ``in_graph(cfg)``: whether the step belongs to this config's graph at all (a variant: the
      3D-only ``decode`` or the 2D one); a step outside it is neither run nor reported;
    * ``needs``: what the step reads besides its upstream artifacts and config ("checkpoint": the
      network's weights, whose digest is in its version);
    * ``hands_to``: steps this one may hand a result to sideways, through ``ctx.pending[<step>]``
      (the pose step's live TSDF volume for the tsdf step); the receiver checks it matches.
    """

    name: str
    version: str | Callable[[DictConfig], str]  # a callable when the version depends on the config
    config_keys: tuple[str, ...]  # config subtrees (``tsdf``) or single values (``network.masks``)
    upstream: tuple[str, ...]
    compute: Callable[[SceneContext, Mapping[str, zarr.Group], ArtifactWriter], None] = field(repr=False)
    runs_when: RunsWhen = field(default=runs_always, repr=False, compare=False)
    in_graph: Callable[[DictConfig], bool] = field(default=always_in_graph, repr=False, compare=False)
    needs: tuple[str, ...] = ()
    hands_to: tuple[str, ...] = ()

    def config(self, cfg: DictConfig) -> dict[str, Any]:
        """The config this step reads (what goes into its cache key): subtrees and single values."""
        out = {}
        for k in self.config_keys:
            v = OmegaConf.select(cfg, k, throw_on_missing=True)
            out[k] = OmegaConf.to_container(v, resolve=True) if OmegaConf.is_config(v) else v
        return out

    def version_for(self, cfg: DictConfig) -> str:
        return self.version(cfg) if callable(self.version) else self.version


@dataclass(frozen=True)
class StepOutcome:
    ref: ArtifactRef
    cached: bool
    seconds: float


def run_step(step: Step, ctx: SceneContext, upstream: Mapping[str, ArtifactRef]) -> StepOutcome:
    """Reuse the step's complete artifact if the store has it and its chunks are intact, else
    compute and commit it.

    Damaged artifacts (``flows.store_integrity``). Every chunk carries a CRC-32C. A cached
    artifact has its chunk files checked against it before it is reused. The check reads the files
    but decompresses nothing. A damaged one is marked incomplete, with a warning that names it, and
    recomputed in this run; downstream keys then follow its new digest. A user expects a rerun to
    repair itself. Found only where it is read, the damage would fail whichever later step or
    output decodes the bad chunk first, or no step at all: with tsdf and score both cached, only
    the run's outputs read the mesh. Each step of a run passes through here, so every artifact a
    run reads has been checked. A full re-hash, which also finds a valid chunk copied over
    another, reads and decodes everything; that is ``semrecon store verify``, not every run.

    A compute that still fails on a read (an input written before checksums, or damaged since it
    was checked) is named: the damaged input is marked incomplete and the error names it, so the
    next run recomputes it.
    """
    t0 = time.perf_counter()
    key = cache_key(step.name, step.version_for(ctx.cfg), step.config(ctx.cfg), {n: upstream[n].digest for n in step.upstream})
    names = (ctx.dataset, ctx.scene, step.name, key)
    ref = ctx.store.lookup(*names)
    if ref is not None and store_integrity.damaged_chunks(ctx.store, ref):
        ref = None  # checked again under the lock, and set aside there
    if ref is None:
        with ctx.store.lock(*names):
            ref = ctx.store.lookup(*names)  # another process may have finished it while we waited
            if ref is not None and (problems := store_integrity.damaged_chunks(ctx.store, ref)):
                store_integrity.set_aside(ctx.store, ref, problems)
                ref = None
            if ref is None:
                inputs = {n: ctx.store.open(upstream[n]) for n in step.upstream}
                try:
                    with ctx.store.writer(*names) as w:
                        step.compute(ctx, inputs, w)
                        _fault_pause(step.name)
                        w.timings["compute_seconds"] = round(time.perf_counter() - t0, 3)
                except Exception as e:
                    damaged = store_integrity.damaged_input(ctx.store, {n: upstream[n] for n in step.upstream}, e)
                    if damaged is not None:
                        raise damaged from e
                    raise
                seconds = time.perf_counter() - t0
                log.info("[%s] %-6s computed in %.1f s (%s)", ctx.scene, step.name, seconds, key, extra=_position(ctx))
                return StepOutcome(w.ref, False, seconds)
    log.info("[%s] %-6s cached   (%s)", ctx.scene, step.name, key, extra=_position(ctx))
    return StepOutcome(ref, True, time.perf_counter() - t0)


def _position(ctx: SceneContext) -> dict:
    """The step line's place in the run's plan, for the console's "[k/n]" (``flows.cli_console``)."""
    return {"semrecon_position": ctx.position} if ctx.position is not None else {}


def _fault_pause(step_name: str) -> None:
    """Fault injection for the resume tests: ``SEMRECON_FAULT_PAUSE=tsdf:30`` holds the tsdf step
    for 30 s after its arrays are written but before it commits, so a test can SIGKILL it there."""
    spec = os.environ.get("SEMRECON_FAULT_PAUSE", "")
    if spec.partition(":")[0] == step_name:
        time.sleep(float(spec.partition(":")[2] or 30))
