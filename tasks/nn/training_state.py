"""The resumable state of a training run (``last.pt``): written atomically, read without unpickling
code.

``last.pt`` is read back with ``torch.load(weights_only=True)``: a file planted in a checkpoint
folder must never run code (a full unpickler calls whatever the file names). So it holds only
what that loader accepts: tensors (model, optimizer, RNG states) and plain dicts, lists, numbers
and strings. The run's progress and identity, which hold numpy arrays and numpy scalars, travel
as one JSON string; JSON round-trips Python floats exactly (shortest repr), so a resumed run stays
bit for bit.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pickle
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from tasks.nn.scene_inputs import NUM_TRAIN_CLASSES

# 2: progress and identity as JSON, loadable with weights_only=True (1 pickled numpy arrays).
STATE_FORMAT = 2


def atomic_save(obj, path: str) -> None:
    """``torch.save`` to a temporary file in the same folder, then rename: a reader (or a resumed
    run) sees the previous complete file or the new one, never a torn one."""
    tmp = f"{path}.partial-{os.getpid()}"
    torch.save(obj, tmp)
    os.replace(tmp, path)


@dataclass
class Progress:
    """Where the run is: everything a resumed run needs besides the model and optimizer."""

    epoch: int = 0  # 0-based epoch in progress
    step: int = 0  # iterations done in this epoch
    order: list = field(default_factory=list)  # this epoch's batches of scene indices
    loss_sum: float = 0.0
    loss_count: int = 0
    confusion: np.ndarray = field(
        default_factory=lambda: np.zeros((NUM_TRAIN_CLASSES, NUM_TRAIN_CLASSES + 1), np.int64))
    seconds: float = 0.0  # this epoch's wall time before the checkpoint
    rows: list = field(default_factory=list)  # finished epochs' METRIC_COLUMNS


def _plain(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"cannot store {type(o).__name__} in a training state: {o!r}")


def _json(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, default=_plain)


def training_state(model, optimizer, gen: torch.Generator, progress: Progress, version: str,
                   identity: dict) -> dict:
    """The payload of ``last.pt``: only what ``torch.load(weights_only=True)`` reads back."""
    return {"format": STATE_FORMAT, "version": version, "model": model.state_dict(),
            "optimizer": optimizer.state_dict(), "generator": gen.get_state(),
            "torch_rng": torch.get_rng_state(),
            "run": _json({"identity": identity, "progress": dataclasses.asdict(progress)})}


def load_training_state(path: str, version: str, identity: dict, model, optimizer,
                        gen: torch.Generator) -> Progress:
    """Restore model, optimizer and RNG states from ``path`` and return the run's progress.

    ``ValueError`` naming ``path`` when the file holds anything but tensors and plain data (it
    is refused before any of it runs), was written by another semrecon or by another run."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        raise ValueError(
            f"{path}: refusing to load this training state: it holds objects other than tensors "
            "and plain data (a file planted there, or a checkpoint of a semrecon before state "
            f"format {STATE_FORMAT}); delete it or train with resume=false ({str(e).splitlines()[0]})"
        ) from None
    if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
        raise ValueError(f"{path} is not a training state of format {STATE_FORMAT} (an older semrecon "
                         "or another file); delete it or train with resume=false")
    run = json.loads(state["run"])
    if state.get("version") != version or run["identity"] != json.loads(_json(identity)):
        raise ValueError(f"{path} was written by a different training run (network, scenes or "
                         "hyper-parameters differ); use another checkpoint folder or resume=false")
    model.load_state_dict(state["model"])
    optimizer.load_state_dict(state["optimizer"])
    gen.set_state(state["generator"])
    torch.set_rng_state(state["torch_rng"])
    progress = run["progress"]
    progress["confusion"] = np.asarray(progress["confusion"], dtype=np.int64)
    return Progress(**progress)


__all__ = ["Progress", "STATE_FORMAT", "atomic_save", "load_training_state", "training_state"]
