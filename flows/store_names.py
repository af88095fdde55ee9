"""Names in the artifact store: each of dataset, scene, step and key is one safe path component,
so no name can reach outside the store's root (``../../escape`` as a scene wrote every step
folder beside the store before this check).

A scene made of folders (7-Scenes' ``chess/seq-01``) is stored as one folder with ``+`` for each
``/`` (``chess+seq-01``): every artifact then sits at the same depth, where ``list`` finds it, and
the mapping is one to one because ``+`` is not allowed inside a name.
"""

from __future__ import annotations

import re
from typing import Any

# Letters, digits, '_', '-', '.', ' ', ',', '=', '@', '(', ')', starting with a letter, digit or '_':
# no separator, no '..', no glob character (list and remove_leftovers glob), no ':' / '#' / '%'
# (fsspec URL syntax), no '+' (it stands for '/' in a scene's folder).
_SAFE_NAME = re.compile(r"\w(?:[\w .,=@()-]*[\w.,=@()-])?")
_SCENE_SEP = "+"
_NAME_MAX = 200


def check_name(value: Any, what: str) -> str:
    """``value`` if it is a single safe path component, else ``ValueError`` naming it and ``what``
    (the dataset, scene, step or key it was given as)."""
    if not isinstance(value, str) or len(value) > _NAME_MAX or not _SAFE_NAME.fullmatch(value):
        raise ValueError(
            f"{what} name {value!r} is not a single safe path component (letters, digits and "
            f"'_-., =@()', starting with a letter, digit or '_', at most {_NAME_MAX} characters): "
            "an artifact is never written outside the store"
        )
    return value


def scene_folder(scene: Any) -> str:
    """The one folder a scene's artifacts live in: its name, with ``+`` for each ``/`` of a scene
    made of folders (each part a safe name). ``ValueError`` naming ``scene`` otherwise."""
    if not isinstance(scene, str):
        raise ValueError(f"scene name {scene!r} is not a string")
    try:
        return _SCENE_SEP.join(check_name(part, "scene") for part in scene.split("/"))
    except ValueError:
        raise ValueError(
            f"scene name {scene!r} (dataset.scene, or the dataset root's folder name) must be a safe "
            "name or folders of safe names joined by '/' (letters, digits and '_-., =@()'; no '..', "
            "no leading '/' or '.'): an artifact is never written outside the store"
        ) from None


def scene_of_folder(folder: str) -> str:
    return folder.replace(_SCENE_SEP, "/")


__all__ = ["check_name", "scene_folder", "scene_of_folder"]
