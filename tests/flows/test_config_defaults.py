"""One source of defaults: every config group of ``conf/`` whose values reach a dataclass of
``tasks/`` (or a function's keyword defaults) names only fields that the dataclass has, with the
dataclass's own default wherever both define one. A group may leave fields out (they keep the
dataclass's default, and the cache keys hold only what the YAML names), but it may not say
something else than the library does: a library call and ``semrecon run`` would then differ.

A difference the CLI's value should win is a ``strict`` xfail naming the file that has to change
(outside ``flows/`` and ``conf/``); it fails as soon as that file agrees, so the mark goes with it.
Presets (``masks=paper``) are deltas by design: their keys are checked, not their values.
"""

import dataclasses
import inspect

import pytest
from omegaconf import OmegaConf

from flows.config import compose
from tasks.mapping.tsdf_mesh import TSDFParams
from tasks.nn.augment import Augment
from tasks.nn.training import TrainParams
from tasks.segmentation.geometric_segmentation import GeometricSegParams
from tasks.segmentation.label_fusion import FusionParams
from tasks.segmentation.segmenter_model import ModelParams
from tasks.segmentation.segmenter_sim import SimulatedParams
from tasks.segmentation.segmenters import FilterParams
from tasks.segmentation.semantic_objects import PropagationParams
from tasks.synthetic.config import SyntheticConfig
from tasks.tracking import keyframes
from tasks.tracking.icp_params import ICPParams
from tasks.tracking.poses import OdometryParams

REQUIRED = object()  # a field without a default: the YAML must name it (``???`` or a value)


def library_defaults(source) -> dict:
    """Field (or keyword) -> default of a dataclass or a function; nested dataclasses as dicts."""
    if dataclasses.is_dataclass(source):
        out = {}
        for f in dataclasses.fields(source):
            if f.default is not dataclasses.MISSING:
                out[f.name] = f.default
            elif f.default_factory is not dataclasses.MISSING:
                out[f.name] = f.default_factory()
            else:
                out[f.name] = REQUIRED
        return {k: library_defaults(type(v)) | _values(v) if dataclasses.is_dataclass(v) else v for k, v in out.items()}
    params = inspect.signature(source).parameters.values()
    return {p.name: REQUIRED if p.default is p.empty else p.default for p in params}


def _values(instance) -> dict:
    return {f.name: getattr(instance, f.name) for f in dataclasses.fields(instance)}


def differences(yaml: dict, defaults: dict, where: str, values: bool = True) -> list[str]:
    """What the YAML says that the library does not: unknown keys, and other values."""
    out = []
    for key, value in yaml.items():
        if key not in defaults:
            out.append(f"{where}.{key}: not a field of the library's parameters")
            continue
        lib = defaults[key]
        if isinstance(lib, dict) and isinstance(value, dict):
            out += differences(value, lib, f"{where}.{key}", values)
        elif values and lib is not REQUIRED and value != "???" and not _same(value, lib):
            out.append(f"{where}.{key}: conf/ says {value!r}, the library's default is {lib!r}")
    return out


def _same(a, b) -> bool:
    if isinstance(b, tuple):
        b = list(b)
    if isinstance(a, (int, float)) and isinstance(b, (int, float)) and not isinstance(a, bool) and not isinstance(b, bool):
        return float(a) == float(b)
    return a == b


def _group(path: str, overrides=(), config_name: str = "config") -> dict:
    cfg = compose(["runner.progress=false", *overrides], config_name=config_name)
    return OmegaConf.to_container(OmegaConf.select(cfg, path), resolve=False)


def _without(d: dict, *keys) -> dict:
    return {k: v for k, v in d.items() if k not in keys}


def case(name: str, yaml, source, values: bool = True, outside: str | None = None):
    """One group; ``outside``: the known difference, the file outside flows/ and conf/ that must change."""
    marks = [pytest.mark.xfail(strict=True, reason=outside)] if outside else []
    return pytest.param(name, yaml, source, values, id=name, marks=marks)


# (id, the group's YAML as the library receives it, the library's parameters, check values)
CASES = [
    case("tsdf", lambda: _group("tsdf"), TSDFParams),
    case("tracker=icp", lambda: _group("tracker.icp"), ICPParams),
    case("tracker=rgbd_odometry", lambda: _group("tracker.odometry", ["tracker=rgbd_odometry"]), OdometryParams),
    # flows/geometry_steps.py passes the keyframes group to select_keyframes as keywords.
    case("keyframes=motion", lambda: _group("keyframes"), keyframes.select_keyframes),
    # An option's selector (mode, backend) is the choice of option, not a default.
    case("keyframes=every_n", lambda: _without(_group("keyframes", ["keyframes=every_n"]), "mode"), keyframes.select_keyframes),
    # flows/semantic_steps.py: transfer_distance_m is the scoring's, not the fusion's.
    case("fusion", lambda: _without(_group("fusion"), "transfer_distance_m"), FusionParams),
    # flows/semantic_steps.py: geometric and filter go to their own dataclasses, final_pass to propagate().
    case("masks", lambda: _without(_group("masks"), "geometric", "filter", "final_pass"), PropagationParams),
    case("masks.geometric", lambda: _group("masks.geometric"), GeometricSegParams),
    case("masks.filter", lambda: _group("masks.filter"), FilterParams),
    case("masks=paper (a preset: keys only)", lambda: _without(_group("masks", ["masks=paper"]), "geometric", "filter", "final_pass"),
         PropagationParams, values=False),
    case("segmenter=simulated", lambda: _without(_group("segmenter"), "backend"), SimulatedParams),
    case("segmenter=model", lambda: _without(_group("segmenter", ["segmenter=model"]), "backend"), ModelParams),
    # flows/datasets.py: the synthetic reader's options are SyntheticConfig's; on_bad_frame is the flow's.
    case("dataset=synthetic", lambda: _without(_group("dataset"), "name", "on_bad_frame"), SyntheticConfig),
    case("train.augment", lambda: _group("train.augment", config_name="train"), Augment),
    # flows/train.py train_params: the keys of train that TrainParams takes (the rest are the flow's).
    case("train", lambda: {k: v for k, v in _without(_group("train", config_name="train"), "augment").items()
                           if k in library_defaults(TrainParams)}, TrainParams),
]


@pytest.mark.parametrize("name, yaml, source, values", CASES)
def test_each_config_group_says_what_its_dataclass_says(name, yaml, source, values):
    found = differences(yaml(), library_defaults(source), name, values)
    assert not found, "\n".join(found)


def test_a_difference_is_found():
    """The check itself: a renamed key, a changed value and a nested change are each reported."""
    defaults = library_defaults(ICPParams)
    yaml = {"huber_m": defaults["huber_m"] * 2, "hubber_m": 0.01, "loop_closure": {"enabled": not defaults["loop_closure"]["enabled"]}}
    found = differences(yaml, defaults, "tracker.icp")
    assert [f.split(":")[0] for f in found] == ["tracker.icp.huber_m", "tracker.icp.hubber_m", "tracker.icp.loop_closure.enabled"]
    assert differences({"huber_m": 123.0}, defaults, "tracker.icp", values=False) == []
