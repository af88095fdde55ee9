"""The step graph of one scene, declared once (Kedro's ``pipeline.py`` is the model: the wiring is
data, the step functions stay pure). ``GROUPS`` lists every step in the order it runs, each a
``flows.steps.Step`` row: its name, its version, the config in its cache key, its upstream steps,
its compute function, and when it runs.

    geometry  frames -> poses -> tsdf -> score             always
    semantic  segment, masks, mask_score, labels,           a segmenter that these frames can feed
              mask_agreement
    network   net_inputs, pyramid, projection, dot,         network.checkpoint names a checkpoint;
              decode, net_score                             the 2D stages only where it has them

``reconstruct()`` (``flows.reconstruct``) walks ``plan(cfg, frames)``; so do the batch (each scene
is a ``reconstruct``), the console's step counter ("[k/n]": the n steps of the plan), ``--help``
(``describe``) and the report (the steps a run ran and the ``not run`` reasons the plan gave). A
group that does not run is one ``not run: <group>: <why>`` line; a step of a running group that
does not run, one line of its own.

Two things a step reads besides its upstream artifacts are declared here too: the pose step's
sideways hand-over of the live TSDF volume to the tsdf step (``hands_to``, through
``ctx.pending``), and the network steps' dependence on the checkpoint (``needs``; the weights' or
network config's digest is in their version, and whether the checkpoint has a 2D branch decides
which of them are in the graph, ``in_graph``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import zarr
from omegaconf import DictConfig, OmegaConf

from flows import datasets
from flows import geometry_steps as geo
from flows import semantic_steps as sem
from flows.steps import RunsWhen, SceneContext, Step
from tasks.geometry import frames as frames_task
from tasks.mapping import tsdf_mesh as tsdf_task
from tasks.metrics import mask_agreement
from tasks.metrics import masks as mask_metrics
from tasks.metrics import scoring as scoring_task
from tasks.segmentation import geometric_segmentation as geoseg
from tasks.segmentation import label_fusion, segmenter_sim, segmenters, semantic_map, semantic_objects


# -- when the steps run ----------------------------------------------------------------------------
def _where(cfg: DictConfig) -> str:
    return f"{cfg.dataset.name}/{datasets.scene_id(cfg.dataset)}"


def semantic_reason(cfg: DictConfig, frames: zarr.Group | None) -> str | None:
    """Why the 2D semantic steps do not run (None: they run). The ``oracle`` and ``simulated``
    segmenters are built from the frames' 2D labels, which real RGB-D sequences do not have; the
    ``model`` segmenter needs none."""
    backend = str(cfg.segmenter.backend)
    if backend == "none":
        return "segmenter=none"
    if frames is not None and backend in segmenters.NEEDS_GROUND_TRUTH and not frames.attrs["has_labels"]:
        return (f"segmenter={backend} is built from 2D labels and {_where(cfg)} has none; "
                "use segmenter=model segmenter.path=<a YOLO-seg .onnx>")  # fmt: skip
    return None


def _mask_score_reason(cfg: DictConfig, frames: zarr.Group | None) -> str | None:
    if frames is not None and not frames.attrs["has_labels"]:
        return ("the frames have no 2D labels to score the masks against; their cross-view "
                "agreement (mask_agreement_*) needs none")  # fmt: skip
    return None


def _has_checkpoint(cfg: DictConfig) -> bool:
    return OmegaConf.select(cfg, "network.checkpoint") is not None


def network_reason(cfg: DictConfig, frames: zarr.Group | None) -> str | None:
    """Why the network steps do not run (None: they run): no checkpoint, oracle views without 2D
    labels, or no masks to build the views from (the semantic steps did not run)."""
    if not _has_checkpoint(cfg):
        return "network.checkpoint=null"
    if str(cfg.network.masks) == "oracle" and frames is not None and not frames.attrs["has_labels"]:
        return f"network.masks=oracle reads the frames' 2D labels and {_where(cfg)} has none"
    why_not_masks = semantic_reason(cfg, frames)
    if why_not_masks is not None:
        return f"it reads the semantic steps' masks, which did not run ({why_not_masks})"
    return None


def _net_score_reason(cfg: DictConfig, frames: zarr.Group | None) -> str | None:
    if frames is not None and "gt_vertex_labels" not in frames:
        return f"{_where(cfg)} has no labelled ground-truth mesh to score the network's labels on"
    return None


# -- the network steps: torch is imported only where a checkpoint is set ---------------------------
def _network(name: str) -> Callable:
    """``flows.network_steps.<name>``, imported when first called (it imports torch)."""

    def call(*args):
        from flows import network_steps

        return getattr(network_steps, name)(*args)

    call.__name__ = call.__qualname__ = name
    return call


def _with_2d(cfg: DictConfig) -> bool:
    """The checkpoint's network has the 2D branch (raises, naming the file, for a bad checkpoint)."""
    return _has_checkpoint(cfg) and _network("uses_2d")(cfg)


def _without_2d(cfg: DictConfig) -> bool:
    return _has_checkpoint(cfg) and not _network("uses_2d")(cfg)


def _segment_version(cfg: DictConfig) -> str:  # + the model segmenter's weights digest
    return f"{segmenters.VERSION}.{segmenter_sim.VERSION}" + segmenters.backend_version(OmegaConf.to_container(cfg.segmenter, resolve=True))


# -- the table -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class StepGroup:
    """Steps that run together or not at all; ``name`` keys the group's ``not run`` line."""

    title: str
    name: str
    runs_when: RunsWhen
    steps: tuple[Step, ...] = field(repr=False)


_SCENE = ("frames", "poses", "tsdf")
_WEIGHTS, _NET_CONFIG = _network("weights_version"), _network("config_version")
_CKPT = ("checkpoint",)

GEOMETRY = StepGroup("geometry", "geometry", lambda cfg, frames: None, (
    Step("frames", frames_task.VERSION, ("dataset",), (), geo.compute_frames),
    Step("poses", geo.poses_version, ("tracker", "keyframes"), ("frames",), geo.compute_poses, hands_to=("tsdf",)),
    Step("tsdf", tsdf_task.VERSION, ("tsdf",), ("frames", "poses"), geo.compute_tsdf),
    Step("score", scoring_task.VERSION, ("scoring",), _SCENE, geo.compute_score),
))  # fmt: skip

# The group's not-run key names the steps a user looks for (mask_score is the masks' 2D score).
SEMANTIC = StepGroup("semantic", "segment, masks, labels, mask_agreement", semantic_reason, (
    Step("segment", _segment_version, ("segmenter",), ("frames", "poses"), sem.compute_segment),
    Step("masks", f"{semantic_map.VERSION}.{semantic_objects.VERSION}.{geoseg.VERSION}", ("masks",),
         ("frames", "poses", "segment"), sem.compute_masks),
    Step("mask_score", mask_metrics.VERSION, (), ("frames", "segment", "masks"), sem.compute_mask_score,
         runs_when=_mask_score_reason),
    Step("labels", f"{label_fusion.VERSION}.{mask_metrics.VERSION}", ("fusion",), (*_SCENE, "score", "masks"),
         sem.compute_labels),
    Step("mask_agreement", f"{mask_agreement.VERSION}.{label_fusion.VERSION}", ("fusion",),
         (*_SCENE, "segment", "masks", "labels"), sem.compute_mask_agreement),
))  # fmt: skip

NETWORK = StepGroup("network", "network", network_reason, (
    Step("net_inputs", _NET_CONFIG, ("network.masks", "network.num_views", "network.view_selection"), (*_SCENE, "segment", "masks"),
         _network("compute_net_inputs"), in_graph=_has_checkpoint, needs=_CKPT),
    Step("pyramid", _network("pyramid_version"), (), ("net_inputs",), _network("compute_pyramid"), in_graph=_with_2d, needs=_CKPT),
    Step("projection", _NET_CONFIG, (), ("net_inputs", "pyramid"), _network("compute_projection"), in_graph=_with_2d,
         needs=_CKPT),
    Step("dot", _WEIGHTS, (), ("net_inputs", "projection"), _network("compute_dot"), in_graph=_with_2d, needs=_CKPT),
    Step("decode", _WEIGHTS, ("network.classes",), ("net_inputs", "dot"), _network("compute_decode"), in_graph=_with_2d,
         needs=_CKPT),
    # A checkpoint of the 3D branch alone (the -3d presets): decode reads the voxels only.
    Step("decode", _WEIGHTS, (), ("net_inputs",), _network("compute_decode"), in_graph=_without_2d, needs=_CKPT),
    Step("net_score", _network("score_version"), ("network.transfer_distance_m",), (*_SCENE, "score", "decode"),
         _network("compute_net_score"), runs_when=_net_score_reason, in_graph=_has_checkpoint, needs=_CKPT),
))  # fmt: skip

GROUPS = (GEOMETRY, SEMANTIC, NETWORK)
STEP_NAMES = tuple(dict.fromkeys(s.name for g in GROUPS for s in g.steps))


# -- walking it ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Plan:
    """The steps a config runs on a scene, in order, and why each of the others does not."""

    steps: tuple[Step, ...]
    skipped: dict[str, str]

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.steps)


def plan(cfg: DictConfig, frames: zarr.Group | None = None) -> Plan:
    """What runs for this config: before the frames step (``frames`` None) every reason that needs
    the frames is unknown and its steps are counted in; with the frames artifact, exactly what
    runs. Raises for a missing or unusable checkpoint, so a run fails before any work."""
    steps: list[Step] = []
    skipped: dict[str, str] = {}
    for group in GROUPS:
        members = [s for s in group.steps if s.in_graph(cfg)]
        why = group.runs_when(cfg, frames)
        if why is not None:
            skipped[group.name] = why
            continue
        for step in members:
            why = step.runs_when(cfg, frames)
            if why is None:
                steps.append(step)
            else:
                skipped[step.name] = why
    return Plan(tuple(steps), skipped)


def step_named(name: str, cfg: DictConfig) -> Step:
    """The step called ``name`` in this config's graph (``decode`` differs for a 3D-only network)."""
    for group in GROUPS:
        for step in group.steps:
            if step.name == name and step.in_graph(cfg):
                return step
    raise KeyError(f"no step {name!r} in the graph of this config (network.checkpoint={OmegaConf.select(cfg, 'network.checkpoint')})")


def hand_over_done(ctx: SceneContext, step: Step) -> None:
    """After ``step`` ran (computed or cached), drop what an earlier step left it in ``ctx.pending``
    (a live TSDF volume the tsdf step did not need because it was cached)."""
    ctx.pending.pop(step.name, None)


_GROUP_RUNS = {"geometry": "always", "semantic": "with a segmenter the frames can feed, not with segmenter=none",
               "network": "with network.checkpoint set, after the semantic steps"}  # fmt: skip
_VARIANT = {_with_2d: "; a checkpoint with the 2D branch", _without_2d: "; a 3D-only checkpoint"}


def describe() -> list[str]:
    """The table as text, a line per group and per step (``semrecon run --help``)."""
    lines = []
    for group in GROUPS:
        lines.append(f"{group.title} (runs {_GROUP_RUNS[group.title]}):")
        for s in group.steps:
            notes = [f"needs {', '.join(s.needs)}"] if s.needs else []
            notes += [f"hands its live volume to {', '.join(s.hands_to)}"] if s.hands_to else []
            keys = ", ".join(s.config_keys) or "no config"
            where = _VARIANT.get(s.in_graph, "")
            lines.append(f"  {s.name:<15}<- {', '.join(s.upstream) or '(the dataset)'}  [{keys}{''.join('; ' + n for n in notes)}{where}]")
    return lines
