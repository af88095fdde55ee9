"""Read a finished run back: its ``metrics.json`` names the store and the key of every step's
artifact, and the store (``ArtifactStore.lookup`` / ``open``) gives them back, read-only.

    run = open_run("outputs/runs/2026-12-13/15-00-00-000000")
    run.open("poses")["poses"][:]          # (N, 4, 4) camera-to-world, metres
    color, raw, consistent = run.keyframe_masks(0)

For notebooks and scripts: nothing here computes or writes.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from typing import Any

import numpy as np
import zarr

from flows.artifacts import read_segmentation
from flows.store import ArtifactRef, ArtifactStore


@dataclass
class RunCatalog:
    output_dir: str
    metrics: dict[str, Any]
    store: ArtifactStore
    refs: dict[str, ArtifactRef]

    @property
    def config(self) -> dict[str, Any]:
        """The run's resolved config (as ``metrics.json`` recorded it)."""
        return self.metrics["provenance"]["config"]

    def open(self, step: str) -> zarr.Group:
        """The step's artifact (a read-only Zarr group)."""
        if step not in self.refs:
            raise KeyError(f"this run has no step {step!r}; it has {', '.join(self.refs)}")
        return self.store.open(self.refs[step])

    def trajectory(self) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """(timestamps (N,), estimated poses (N, 4, 4), ground-truth poses or None), NaN where unknown."""
        fr, po = self.open("frames"), self.open("poses")
        gt = fr["gt_poses"][:] if fr.attrs.get("has_gt_poses") else None
        return fr["timestamps"][:], po["poses"][:], gt

    def keyframe_masks(self, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(colour (H, W, 3) uint8, raw R_rgb labels, consistent labels) of the k-th keyframe (NYU40 ids)."""
        sg, ms = self.open("segment"), self.open("masks")
        frame = int(sg["keyframes"][k])
        return self.open("frames")["color"][frame], read_segmentation(sg, k).label_map(), ms["labels"][k]

    def mesh(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(vertices (V, 3), faces (F, 3), colours (V, 3) uint8) of the TSDF mesh."""
        ts = self.open("tsdf")
        return ts["vertices"][:], ts["faces"][:], ts["colors"][:]

    def vertex_labels(self) -> np.ndarray | None:
        """NYU40 id per mesh vertex: the network's when it ran, else label fusion's; None without either."""
        for step in ("decode", "labels"):
            if step in self.refs:
                return self.open(step)["vertex_labels"][:]
        return None


def open_run(output_dir: str) -> RunCatalog:
    """The run in ``output_dir``; a step whose artifact is no longer complete in the store is an error."""
    path = os.path.join(output_dir, "metrics.json")
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{output_dir}: no metrics.json (not a finished semrecon run)")
    metrics = json.load(open(path))
    store = ArtifactStore(metrics["provenance"]["config"]["paths"]["store"])
    refs = {}
    for step, s in metrics["steps"].items():
        ref = store.lookup(metrics["dataset"], metrics["scene"], step, s["key"])
        if ref is None:
            raise FileNotFoundError(f"{output_dir}: the {step} artifact {s['uri']} is not in the store any more (rerun the run)")
        refs[step] = ref
    return RunCatalog(os.path.abspath(output_dir), metrics, store, refs)
