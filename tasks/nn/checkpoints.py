"""Checkpoints of ``SemanticReconNet``: one file holds the weights *and* the network's
configuration, so a path alone selects the model.

The file is a ``torch.save`` of plain containers (loaded with ``weights_only=True``: no pickled
code runs on load)::

    {"format": "semrecon-network", "format_version": 1,
     "network_config": {...},   # config_to_dict(NetworkConfig): nested dicts of numbers/lists
     "state_dict": {...}, "extra": {...}}   # extra: the caller's (epoch, metrics, ...)

Writes go to a temporary file in the same folder, then ``os.replace``: a reader never sees half a
checkpoint. ``file_digest`` (blake2b of the bytes) is what cache keys use: the same weights saved
twice give different bytes only if something in the file changed.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from dataclasses import asdict, fields
from pathlib import Path
from typing import Any

import torch

from tasks.nn.minkunet import MinkUNetConfig
from tasks.nn.network_config import NetworkConfig, SPBlockConfig, network_config
from tasks.nn.resnet18_pyramid import PyramidConfig
from tasks.nn.sp_block import SemanticReconNet

FORMAT = "semrecon-network"
FORMAT_VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint file that cannot be used (corrupt, another format, incompatible weights)."""


# Fields added after checkpoints were first written, with the default that reproduces the older
# behaviour: left out at that default, so older files' config digests (cache keys) and training
# identities (resume) stay as they were.
_LATER_FIELDS = {"sp_block": {"fine_sampling": "centre"}, "minkunet": {"constant_input": False, "norm": "batch",
                                                                         "height_input": 0.0}}


def config_to_dict(config: NetworkConfig) -> dict[str, Any]:
    """Nested plain dict of a ``NetworkConfig`` (tuples as lists; later fields at their old
    default left out)."""
    def plain(x):
        if isinstance(x, dict):
            return {k: plain(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [plain(v) for v in x]
        return x

    return without_later_defaults(plain(asdict(config)))


def without_later_defaults(d: dict[str, Any]) -> dict[str, Any]:
    """``d`` (a ``NetworkConfig`` as a nested dict) without the ``_LATER_FIELDS`` at their
    old default (in place; returned)."""
    for part, later in _LATER_FIELDS.items():
        for name, default in later.items():
            if d[part].get(name) == default:
                del d[part][name]
    return d


def _build(cls, d: dict, nested: dict, where: str):
    names = {f.name for f in fields(cls)}
    unknown = set(d) - names
    if unknown:
        raise CheckpointError(f"{where}: unknown {cls.__name__} fields {sorted(unknown)}")
    kw = {k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items() if k not in nested}
    kw.update({k: build(d[k]) for k, build in nested.items() if k in d})
    return cls(**kw)


def config_from_dict(d: dict, where: str = "network config") -> NetworkConfig:
    """Inverse of ``config_to_dict``; ``CheckpointError`` naming ``where`` on a bad entry."""
    def pyramid(p):
        return _build(PyramidConfig, p, {}, where)

    def sp_block(s):
        return _build(SPBlockConfig, s, {"pyramid": pyramid}, where)

    def minkunet(m):
        return _build(MinkUNetConfig, m, {}, where)

    try:
        return _build(NetworkConfig, d, {"minkunet": minkunet, "sp_block": sp_block}, where)
    except CheckpointError:
        raise
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"{where}: invalid network config: {e}") from e


def _as_config(config) -> NetworkConfig:
    if isinstance(config, NetworkConfig):
        return config
    if isinstance(config, str):
        return network_config(config)
    if isinstance(config, dict):
        return config_from_dict(config)
    raise TypeError(f"config must be a NetworkConfig, a preset name or a dict, got {type(config)}")


def save_checkpoint(path, model: SemanticReconNet, config: NetworkConfig | str | dict | None = None,
                    extra: dict | None = None) -> Path:
    """Write ``model``'s weights and configuration to ``path`` atomically; returns the path.
    ``config`` (default: ``model.config``) must be the configuration the model was built with."""
    cfg = model.config if config is None else _as_config(config)
    if config_to_dict(cfg) != config_to_dict(model.config):
        raise ValueError(f"the config given for {path} ({cfg.name!r}) is not the one the model was "
                         f"built with ({model.config.name!r})")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"format": FORMAT, "format_version": FORMAT_VERSION, "network_config": config_to_dict(cfg),
               "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
               "extra": dict(extra or {})}
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.partial-", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(payload, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def file_digest(path) -> str:
    """blake2b (32 hex) of the file's bytes: the checkpoint's identity in cache keys."""
    h = hashlib.blake2b(digest_size=16)
    try:
        with open(path, "rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                h.update(chunk)
    except FileNotFoundError:
        raise FileNotFoundError(f"network checkpoint not found: {path}") from None
    return h.hexdigest()


def read_checkpoint(path) -> dict[str, Any]:
    """The checkpoint's raw content, checked for format (``CheckpointError`` naming the file)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"network checkpoint not found: {path}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises several types for truncated / foreign files
        raise CheckpointError(f"{path}: not a readable checkpoint ({type(e).__name__}: {e})") from e
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a semrecon network checkpoint (no format={FORMAT!r})")
    if payload.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"{path}: checkpoint format version {payload.get('format_version')}, "
                              f"this code reads {FORMAT_VERSION}")
    for key in ("network_config", "state_dict"):
        if not isinstance(payload.get(key), dict):
            raise CheckpointError(f"{path}: checkpoint has no {key!r}")
    return payload


def load_model(path, device="cpu") -> tuple[SemanticReconNet, dict[str, Any]]:
    """The network a checkpoint holds, in eval mode on ``device``, and its metadata:
    ``config`` (NetworkConfig), ``extra`` (what the writer stored), ``digest`` (``file_digest``),
    ``path``."""
    payload = read_checkpoint(path)
    cfg = config_from_dict(payload["network_config"], where=str(path))
    model = SemanticReconNet(cfg)
    try:
        model.load_state_dict(payload["state_dict"], strict=True)
    except RuntimeError as e:
        raise CheckpointError(f"{path}: weights do not fit the {cfg.name!r} network stored with them: "
                              f"{' '.join(str(e).split())[:400]}") from e
    model.to(device).eval()
    return model, {"config": cfg, "extra": payload.get("extra", {}), "digest": file_digest(path),
                   "path": str(path)}


__all__ = ["CheckpointError", "FORMAT", "FORMAT_VERSION", "config_from_dict", "config_to_dict",
           "file_digest", "load_model", "read_checkpoint", "save_checkpoint"]
