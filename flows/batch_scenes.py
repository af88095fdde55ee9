"""The scenes of a batch and where their outputs go: ``scene_names`` (``batch.scenes_file``, the
dataset's split, or the synthetic seeds), ``batch_folder`` (fixed by the shared config, so the same
command finds it again), ``scene_jobs`` (one resolved ``semrecon run`` config per scene) and
``read_back`` (a scene finished with this config whose artifacts are all still in the store).
"""

from __future__ import annotations

import copy
import hashlib
import json
import os
from dataclasses import dataclass, field

from omegaconf import DictConfig, OmegaConf

from flows import config as _config  # noqa: F401  (registers the resolvers)
from flows import datasets
from flows.store import ArtifactStore
from flows.store_names import scene_folder


@dataclass(frozen=True)
class SceneJob:
    scene: str
    cfg: dict  # the resolved config of `semrecon run` for this scene (no `batch` key)
    output_dir: str


@dataclass
class BatchResult:
    folder: str
    rows: list[dict]
    aggregate: dict[str, dict]
    wall_s: float
    startup_s: float = 0.0  # Prefect API + task runner (Dask cluster) start, before the first scene
    extra: dict = field(default_factory=dict)


def scene_names(cfg: DictConfig) -> list[str]:
    """The batch's scenes, in order (synthetic: seeds as ``room%04d`` names are derived later)."""
    b, d = cfg.batch, cfg.dataset
    if b.get("scenes_file"):
        lines = open(str(b.scenes_file)).read().splitlines()
        return [ln.split("#")[0].strip() for ln in lines if ln.split("#")[0].strip()]
    if d.name == "synthetic":
        seeds = list(b.seeds) if b.get("seeds") is not None else list(range(int(b.num_scenes)))
        return [str(int(s)) for s in seeds]
    from tasks.io import list_scenes

    if not d.get("root"):
        raise ValueError(f"semrecon batch dataset={d.name}: set dataset.root (and dataset.split or batch.scenes_file)")
    return list_scenes(str(d.name), str(d.root), d.get("split"))


def batch_folder(cfg: DictConfig) -> str:
    """``<paths.outputs>/batch/<batch.name or dataset-hash>``: the same command, the same folder."""
    if cfg.batch.get("name"):
        return os.path.join(str(cfg.paths.outputs), "batch", str(cfg.batch.name))
    shared = OmegaConf.to_container(cfg, resolve=True)
    for k in ("batch", "runner"):
        shared.pop(k, None)
    shared["paths"].pop("outputs", None)
    for k in ("seed", "scene", "split"):
        shared["dataset"].pop(k, None)
    digest = hashlib.sha256(json.dumps(shared, sort_keys=True, default=str).encode()).hexdigest()[:10]
    return os.path.join(str(cfg.paths.outputs), "batch", f"{cfg.dataset.name}-{digest}")


def scene_jobs(cfg: DictConfig, folder: str) -> list[SceneJob]:
    base = OmegaConf.to_container(cfg, resolve=True)
    base.pop("batch", None)
    overrides = OmegaConf.to_container(cfg.batch.scene_overrides, resolve=True) if cfg.batch.get("scene_overrides") else {}
    jobs = []
    for name in scene_names(cfg):
        scene_cfg = copy.deepcopy(base)
        if cfg.dataset.name == "synthetic" and not cfg.batch.get("scenes_file"):
            scene_cfg["dataset"]["seed"] = int(name)
        else:
            scene_cfg["dataset"]["scene"] = name
        scene = datasets.scene_id(OmegaConf.create(scene_cfg["dataset"]))
        extra = overrides.get(scene) or []
        if extra:
            scene_cfg = OmegaConf.to_container(OmegaConf.merge(scene_cfg, OmegaConf.from_dotlist(list(extra))), resolve=True)
        jobs.append(SceneJob(scene, scene_cfg, os.path.join(folder, "scenes", scene_folder(scene))))
    if len({j.scene for j in jobs}) != len(jobs):
        raise ValueError(f"batch: scene names repeat: {[j.scene for j in jobs]}")
    return jobs


def read_back(job: SceneJob) -> dict | None:
    """The scene's metrics.json if it was written with this config and every artifact it names is
    still complete in the store (the store stays the source of truth), else None."""
    path = os.path.join(job.output_dir, "metrics.json")
    if not os.path.isfile(path):
        return None
    try:
        metrics = json.load(open(path))
    except (OSError, json.JSONDecodeError):
        return None
    if _comparable(metrics.get("provenance", {}).get("config", {})) != _comparable(job.cfg):
        return None
    store = ArtifactStore(job.cfg["paths"]["store"])
    for step, s in metrics.get("steps", {}).items():
        if store.lookup(metrics["dataset"], metrics["scene"], step, s["key"]) is None:
            return None
    return metrics


def _comparable(cfg: dict) -> str:
    cfg = {k: v for k, v in cfg.items() if k != "runner"}  # progress bars, API URL: not the result
    return json.dumps(cfg, sort_keys=True, default=str)
