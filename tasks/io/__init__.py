"""Dataset readers: one module per official layout, each returning a ``tasks.geometry.sequence.RGBDSequence``.

``open_sequence(dataset, root, scene, **options)`` and ``list_scenes(dataset, root, split)`` reach
every reader by name (``READERS``). Every reader takes the common overrides ``depth_scale``,
``intrinsics``, ``max_depth``, ``stride`` and ``max_frames`` (see ``tasks.io._common``) plus its
own options (e.g. ScanNet's ``source`` and ``label_map``, 3RScan's ``rotate_upright``, Replica's
``pixel_center_offset``); an option a reader does not know is a ``TypeError`` naming it.
"""

from __future__ import annotations

import inspect
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

from tasks.io.redwood import list_redwood_scenes, open_redwood
from tasks.io.replica import list_replica_scenes, open_replica
from tasks.io.rscan import list_rscan_scenes, open_rscan
from tasks.io.scannet import list_scannet_scenes, open_scannet
from tasks.io.sevenscenes import list_sevenscenes_scenes, open_sevenscenes
from tasks.io.tum import list_tum_scenes, open_icl_nuim, open_tum
from tasks.geometry.sequence import RGBDSequence


@dataclass(frozen=True)
class Reader:
    """One dataset layout: ``open(root, scene=None, **options)`` and ``list_scenes(root, split)``."""

    open: Callable[..., RGBDSequence]
    list_scenes: Callable[..., list]

    def options(self) -> list[str]:
        """The keyword options ``open`` accepts."""
        params = inspect.signature(self.open).parameters.values()
        return [p.name for p in params if p.kind is inspect.Parameter.KEYWORD_ONLY]


READERS: dict[str, Reader] = {
    "scannet": Reader(open_scannet, list_scannet_scenes),
    "rscan": Reader(open_rscan, list_rscan_scenes),
    "tum": Reader(open_tum, list_tum_scenes),
    "icl_nuim": Reader(open_icl_nuim, list_tum_scenes),
    "sevenscenes": Reader(open_sevenscenes, list_sevenscenes_scenes),
    "redwood": Reader(open_redwood, list_redwood_scenes),
    "replica": Reader(open_replica, list_replica_scenes),
}


def _reader(dataset: str) -> Reader:
    if dataset not in READERS:
        raise ValueError(f"unknown dataset {dataset!r}; known: {', '.join(sorted(READERS))}")
    return READERS[dataset]


def open_sequence(dataset: str, root: str | Path, scene: Optional[str] = None, **options) -> RGBDSequence:
    """The sequence ``scene`` of ``dataset`` under ``root`` (``scene=None``: ``root`` is the scene)."""
    reader = _reader(dataset)
    known = reader.options()
    unknown = [k for k in options if k not in known]
    if unknown:
        raise TypeError(f"{dataset}: unknown option(s) {', '.join(map(repr, unknown))}; known: {', '.join(known)}")
    return reader.open(root, scene, **options)


def list_scenes(dataset: str, root: str | Path, split: Optional[str] = None) -> list[str]:
    """Scene names of ``dataset`` under ``root``, all or those of ``split`` (e.g. "train", "val")."""
    return _reader(dataset).list_scenes(root, split)


__all__ = ["READERS", "Reader", "open_sequence", "list_scenes"]
