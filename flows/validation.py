"""The whole composed config checked before the first step: unknown keys, ranges, files.

``validate(cfg, config_name, overrides)`` raises ``ConfigError`` listing every problem, each naming
its option (``tsdf.voxelsize: unknown option; did you mean tsdf.voxel_size?``,
``masks.t_iou=2: must be in [0, 1)``). The CLI prints it and exits non-zero before any work.

Known keys come from one source each:
* a group passed to a step's dataclass as ``Params(**cfg.<group>)`` knows that dataclass's fields
  (``tsdf`` -> ``TSDFParams``, ``masks`` -> ``PropagationParams`` with its ``geometric`` /
  ``filter`` parts, ``tracker.icp`` -> ``ICPParams``, a reader's keyword options, ...), so a field
  added to a dataclass is accepted without touching this module;
* every other group (``scoring``, ``runner``, ``paths``, ``keyframes``, ``network``, ``batch``,
  ``train``) knows the keys its shipped YAML has for the same group choices (the config composed
  again without the dotted overrides): those steps read exactly the keys the YAML lists.
Ranges come from ``flows.config_checks.RANGES`` and, as a backstop, from the dataclasses'
own ``__post_init__`` checks (the dataclasses are built here as the steps build them).
"""

from __future__ import annotations

import dataclasses
import difflib
import os
import re
from typing import Any, Callable, Optional, Sequence

from omegaconf import DictConfig, OmegaConf

from flows import config_checks
from flows.config import CONF_DIR

Schema = dict  # {key: Schema | None}: None = a leaf (any value; not descended into)


class ConfigError(ValueError):
    """Options that are wrong, one line each; raised before any step runs."""

    def __init__(self, problems: Sequence[str]):
        self.problems = list(problems)
        super().__init__("\n".join(self.problems))

    def report(self, command: str) -> str:
        n = len(self.problems)
        head = f"semrecon {command}: {n} option{'s' if n > 1 else ''} to fix (nothing was computed):"
        return "\n".join([head, *(f"  {p}" for p in self.problems)])


# -- schemas of the dataclass-backed groups ---------------------------------------------------------
def dataclass_schema(cls: Any) -> Schema:
    """The keys a dataclass takes; a field whose default is itself a dataclass is a nested schema."""
    out: Schema = {}
    for f in dataclasses.fields(cls):
        if f.default is not dataclasses.MISSING:
            default = f.default
        elif f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        else:
            default = None
        out[f.name] = dataclass_schema(default) if dataclasses.is_dataclass(default) else None
    return out


def _dataset(g: dict) -> Optional[Schema]:
    from flows.datasets import _NOT_OPTIONS  # keys the flow reads itself (name, root, scene, ...)

    base = dict.fromkeys(_NOT_OPTIONS)
    if g.get("name") == "synthetic":
        from tasks.synthetic import SyntheticConfig

        return {**base, **dataclass_schema(SyntheticConfig)}
    from tasks.io import READERS

    if g.get("name") in READERS:
        return {**base, **dict.fromkeys(READERS[g["name"]].options())}
    return None  # an unknown dataset name: config_checks names it


def _tracker(g: dict) -> Optional[Schema]:
    if g.get("method") == "icp":
        from tasks.tracking.icp_params import ICPParams

        return {"method": None, "icp": dataclass_schema(ICPParams)}
    if g.get("method") == "rgbd_odometry":
        from tasks.tracking.poses import OdometryParams

        return {"method": None, "odometry": dataclass_schema(OdometryParams)}
    return None  # groundtruth / file: the pose step reads their YAML's keys itself


def _tsdf(g: dict) -> Schema:
    from tasks.mapping.tsdf_mesh import TSDFParams

    return dataclass_schema(TSDFParams)


def _masks(g: dict) -> Schema:
    from tasks.segmentation.geometric_segmentation import GeometricSegParams
    from tasks.segmentation.segmenters import FilterParams
    from tasks.segmentation.semantic_objects import PropagationParams

    return {**dataclass_schema(PropagationParams), "final_pass": None,
            "geometric": dataclass_schema(GeometricSegParams), "filter": dataclass_schema(FilterParams)}


def _fusion(g: dict) -> Schema:
    from tasks.segmentation.label_fusion import FusionParams

    return {**dataclass_schema(FusionParams), "transfer_distance_m": None}


def _segmenter(g: dict) -> Optional[Schema]:
    if g.get("backend") == "simulated":
        from tasks.segmentation.segmenter_sim import SimulatedParams

        return {"backend": None, **dataclass_schema(SimulatedParams)}
    if g.get("backend") == "model":
        from tasks.segmentation.segmenter_model import ModelParams

        return {"backend": None, **dataclass_schema(ModelParams)}
    if g.get("backend") in ("oracle", "none"):
        return {"backend": None}
    return None


# group -> its schema given the group's (unresolved) values; None: use the YAML's keys.
GROUP_SCHEMAS: dict[str, Callable[[dict], Optional[Schema]]] = {
    "dataset": _dataset, "tracker": _tracker, "tsdf": _tsdf, "masks": _masks, "fusion": _fusion,
    "segmenter": _segmenter,
}


def _build_tracker(g: dict) -> None:
    if g.get("method") == "icp":
        from tasks.tracking.icp_params import ICPParams as params

        sub = "icp"
    elif g.get("method") == "rgbd_odometry":
        from tasks.tracking.poses import OdometryParams as params

        sub = "odometry"
    else:
        return
    params(**{k: tuple(v) if isinstance(v, list) else v for k, v in (g.get(sub) or {}).items()})


def _build_masks(g: dict) -> None:
    from tasks.segmentation.geometric_segmentation import GeometricSegParams
    from tasks.segmentation.segmenters import FilterParams
    from tasks.segmentation.semantic_objects import PropagationParams

    m = dict(g)
    GeometricSegParams(**m.pop("geometric", {}))
    FilterParams(**m.pop("filter", {}))
    m.pop("final_pass", None)
    PropagationParams(**m)


def _build_dataset(g: dict) -> None:
    from flows.datasets import reader_options

    opts = reader_options(OmegaConf.create(g))
    if g.get("name") == "synthetic":
        from tasks.synthetic import SyntheticConfig

        SyntheticConfig(**opts)
    else:
        from tasks.io._common import check_common_options

        common = ("depth_scale", "intrinsics", "max_depth", "stride", "max_frames")
        check_common_options(str(g.get("name")), **{k: opts.get(k, 1 if k == "stride" else None) for k in common})


def _build_simple(module: str, cls: str, drop: tuple = ()) -> Callable[[dict], None]:
    def build(g: dict) -> None:
        import importlib

        getattr(importlib.import_module(module), cls)(**{k: v for k, v in g.items() if k not in drop})

    return build


def _build_segmenter(g: dict) -> None:
    if g.get("backend") == "simulated":
        _build_simple("tasks.segmentation.segmenter_sim", "SimulatedParams", ("backend",))(g)
    elif g.get("backend") == "model":
        _build_simple("tasks.segmentation.segmenter_model", "ModelParams", ("backend",))(g)


# group -> builds its dataclasses as the steps do, so their __post_init__ checks run up front.
BUILDERS: dict[str, Callable[[dict], None]] = {
    "dataset": _build_dataset, "tracker": _build_tracker, "masks": _build_masks,
    "tsdf": _build_simple("tasks.mapping.tsdf_mesh", "TSDFParams"),
    "fusion": _build_simple("tasks.segmentation.label_fusion", "FusionParams", ("transfer_distance_m",)),
    "segmenter": _build_segmenter,
}


# -- the reference config: the YAML's keys for the same group choices -------------------------------
def group_choices(overrides: Sequence[str]) -> list[str]:
    """The overrides that choose a config group (``tracker=file``, ``+sweep=x``, ``experiment=exact``)."""
    groups = {d for d in os.listdir(CONF_DIR) if os.path.isdir(os.path.join(CONF_DIR, d))}
    chosen = []
    for o in overrides:
        key = o.split("=", 1)[0].lstrip("+~").split("@", 1)[0]
        if "." not in key and key in groups:
            chosen.append(o)
    return chosen


def reference_config(config_name: str, overrides: Sequence[str]) -> dict:
    """``config_name`` composed with only the group choices of ``overrides`` (unresolved)."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    choices = group_choices(overrides)
    if GlobalHydra.instance().is_initialized():  # inside a @hydra.main app: its search path is ours
        ref = compose(config_name=config_name, overrides=choices)
    else:
        with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
            ref = compose(config_name=config_name, overrides=choices)
    tree = OmegaConf.to_container(ref, resolve=False)
    tree.pop("hydra", None)
    return tree


def _yaml_schema(node: Any) -> Optional[Schema]:
    if isinstance(node, dict) and node:
        return {k: _yaml_schema(v) for k, v in node.items()}
    return None  # a value, or an empty mapping (free-form: batch.scene_overrides)


def config_schema(tree: dict, reference: dict) -> Schema:
    """The known keys of the composed ``tree``: dataclass fields where a group feeds one, else YAML."""
    schema: Schema = {k: _yaml_schema(v) for k, v in reference.items()}
    for group, make in GROUP_SCHEMAS.items():
        if group in tree and isinstance(tree[group], dict):
            derived = make(tree[group])
            if derived is not None:
                schema[group] = derived
    return schema


# -- unknown keys ------------------------------------------------------------------------------------
def _leaves(schema: Schema, prefix: str = "") -> list[str]:
    out = []
    for k, sub in schema.items():
        out += _leaves(sub, f"{prefix}{k}.") if sub else [f"{prefix}{k}"]
    return out


def unknown_key_problems(tree: dict, schema: Schema) -> list[str]:
    everything = _leaves(schema)
    problems: list[str] = []

    def walk(node: dict, sch: Schema, prefix: str) -> None:
        for key, value in node.items():
            if key not in sch:
                problems.append(f"{prefix}{key}: unknown option; {_suggest(str(key), sch, prefix, everything)}")
            elif sch[key] is not None and isinstance(value, dict):
                walk(value, sch[key], f"{prefix}{key}.")

    walk(tree, schema, "")
    return problems


def _suggest(key: str, siblings: Schema, prefix: str, everything: list[str]) -> str:
    near = difflib.get_close_matches(key, list(siblings), n=3, cutoff=0.6)
    if near:
        return "did you mean " + " or ".join(f"{prefix}{k}" for k in near) + "?"
    elsewhere = [p for p in everything if difflib.get_close_matches(key, [p.rsplit(".", 1)[-1]], n=1, cutoff=0.8)]
    if elsewhere:
        return "did you mean " + " or ".join(elsewhere[:3]) + "?"
    where = prefix.rstrip(".") or "the config"
    return f"{where} has {', '.join(sorted(map(str, siblings)))}"


# -- the dataclasses' own checks ----------------------------------------------------------------------
def builder_problems(values: dict, skip: set) -> list[str]:
    problems = []
    for group, build in BUILDERS.items():
        g = values.get(group)
        if group in skip or not isinstance(g, dict):
            continue
        try:
            build(g)
        except (ValueError, TypeError) as e:
            named = [k for k in _flat(g) if re.search(rf"\b{re.escape(k.rsplit('.', 1)[-1])}\b", str(e))]
            given = ", ".join(f"{group}.{k}={_flat(g)[k]!r}" for k in named)
            problems.append(f"{group}: {e}" + (f" (given {given})" if given else ""))
    return problems


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict) and v:
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


# -- the whole check ---------------------------------------------------------------------------------
def config_problems(cfg: DictConfig, config_name: str = "config", overrides: Sequence[str] = (),
                    reference: Optional[dict] = None) -> list[str]:
    """Every problem of ``cfg`` (empty when it is fine); ``overrides`` as given on the command line."""
    tree = OmegaConf.to_container(cfg, resolve=False)
    tree.pop("hydra", None)
    if reference is None:
        reference = reference_config(config_name, overrides)
    problems = unknown_key_problems(tree, config_schema(tree, reference))
    problems += config_checks.missing_problems(cfg)
    try:
        values = OmegaConf.to_container(cfg, resolve=True, throw_on_missing=False)
    except Exception as e:  # an interpolation that does not resolve
        return problems + [f"the config does not resolve: {e}"]
    values.pop("hydra", None)
    ranges = config_checks.range_problems(values)
    problems += ranges
    problems += config_checks.file_problems(values)
    broken = {p.split(".", 1)[0].split(":", 1)[0].split("=", 1)[0] for p in problems}
    problems += builder_problems(values, skip=broken)
    if not problems and config_name == "config":
        problems += config_checks.depth_problems(values)
    return problems


def validate(cfg: DictConfig, config_name: str = "config", overrides: Sequence[str] = ()) -> None:
    """Raise ``ConfigError`` unless ``cfg`` is fine. ``batch`` configs: each scene override too."""
    reference = reference_config(config_name, overrides)
    problems = config_problems(cfg, config_name, overrides, reference)
    per_scene = OmegaConf.select(cfg, "batch.scene_overrides")
    per_scene = OmegaConf.to_container(per_scene, resolve=True) if OmegaConf.is_dict(per_scene) else {}
    plain = OmegaConf.create(OmegaConf.to_container(cfg, resolve=False))  # not struct: merged as flows.batch does
    for scene, extra in per_scene.items():
        merged = OmegaConf.merge(plain, OmegaConf.from_dotlist([str(e) for e in extra or []]))
        for p in config_problems(merged, config_name, overrides, reference):
            if p not in problems:
                problems.append(f"batch.scene_overrides.{scene}: {p}")
    if problems:
        raise ConfigError(problems)


# -- a multirun's members, all before the first ----------------------------------------------------
def sweep_problems(config_name: str, overrides: Sequence[str]) -> list[str]:
    """Every member of ``semrecon <cmd> -m <overrides>`` (Hydra's basic sweeper: the command line's
    sweeps and ``hydra.sweeper.params``) checked before the first runs: a bad value in the last
    member must not wait for the others' work. A problem of some members only is prefixed with
    their swept values. Empty when the sweep cannot be expanded here (Hydra then reports it)."""
    from hydra import compose, initialize_config_dir
    from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
    from hydra.core.override_parser.overrides_parser import OverridesParser

    parser = OverridesParser.create()
    try:
        parsed = parser.parse_overrides(list(overrides))
        with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
            fixed = [o.input_line for o in parsed if not o.is_sweep_override()]
            sweeper = compose(config_name=config_name, overrides=fixed, return_hydra_config=True).hydra.sweeper
            if not str(sweeper.get("_target_", "")).endswith("BasicSweeper"):
                return []
            params = [f"{k}={v}" for k, v in (sweeper.get("params") or {}).items()]
            every = parser.parse_overrides(params + list(overrides))
            swept = {o.get_key_element() for o in every if o.is_sweep_override()}
            [members] = BasicSweeper.split_arguments(every, None)
            found = []
            bases: dict[tuple, DictConfig] = {}  # one composition per set of group choices (~1 s each)
            for m in members:
                cfg, reference = _member_config(config_name, m, bases, parser)
                found.append((m, config_problems(cfg, config_name, m, reference)))
    except Exception:  # noqa: BLE001 - a sweep Hydra itself refuses: its own message is the one to see
        return []
    out: list[str] = []
    for member, problems in found:
        label = " ".join(o for o in member if o.split("=", 1)[0] in swept)
        for p in problems:
            line = p if all(p in q for _, q in found) else f"[{label}] {p}"
            if line not in out:
                out.append(line)
    return out


def _member_config(config_name: str, member: list[str], bases: dict, parser) -> tuple[DictConfig, dict]:
    """A member's config and reference: its group choices composed once (shared by the members
    that make the same choices), its other overrides applied as Hydra applies them."""
    import copy

    from hydra import compose
    from hydra._internal.config_loader_impl import ConfigLoaderImpl

    choices = group_choices(member)
    if tuple(choices) not in bases:
        bases[tuple(choices)] = compose(config_name=config_name, overrides=choices)
    base = bases[tuple(choices)]
    cfg = copy.deepcopy(base)
    rest = [o for o in member if o not in choices and not o.lstrip("+~").startswith("hydra")]
    ConfigLoaderImpl._apply_overrides_to_config(parser.parse_overrides(rest), cfg)
    return cfg, OmegaConf.to_container(base, resolve=False)
