"""Opens the sequence a ``dataset`` config names: the synthetic generator or a reader of ``tasks.io``."""

from __future__ import annotations

import os

from omegaconf import DictConfig, OmegaConf

from tasks.geometry.sequence import RGBDSequence

# Keys of a dataset config that are not options of the reader / generator.
_NOT_OPTIONS = {"name", "root", "scene", "split", "on_bad_frame"}


def reader_options(dataset_cfg: DictConfig) -> dict:
    opts = OmegaConf.to_container(dataset_cfg, resolve=True)
    return {k: v for k, v in opts.items() if k not in _NOT_OPTIONS and v is not None}


def scene_id(dataset_cfg: DictConfig) -> str:
    """The scene's name in the store, known before any frame is read."""
    if dataset_cfg.get("scene"):
        return str(dataset_cfg.scene)
    if dataset_cfg.name == "synthetic":
        return f"room{int(dataset_cfg.seed):04d}"
    root = dataset_cfg.get("root")
    if not root:
        raise ValueError(f"dataset={dataset_cfg.name} needs dataset.root (and usually dataset.scene)")
    return os.path.basename(os.path.normpath(str(root)))


def open_dataset_sequence(dataset_cfg: DictConfig) -> RGBDSequence:
    if dataset_cfg.name == "synthetic":
        from tasks.synthetic import SyntheticConfig, open_synthetic_sequence

        return open_synthetic_sequence(SyntheticConfig(**reader_options(dataset_cfg)))
    from tasks.io import open_sequence

    if not dataset_cfg.get("root"):
        raise ValueError(f"dataset={dataset_cfg.name} needs dataset.root=<path to the dataset>")
    return open_sequence(str(dataset_cfg.name), str(dataset_cfg.root), dataset_cfg.get("scene"), **reader_options(dataset_cfg))
