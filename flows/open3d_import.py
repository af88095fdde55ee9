"""``import open3d`` without paying for Open3D-ML: its ``open3d.ml`` subpackage is loaded on first use.

``open3d/__init__.py`` imports ``open3d.ml`` unconditionally, and Open3D-ML's dataset classes
import scikit-learn and scipy.stats: 1.9 of the 4.5 s that ``import open3d`` took (``python -X
importtime -c "import open3d"``, 2 cores). semrecon never uses ``open3d.ml``, and Open3D has no
setting that skips it. So the spec of ``open3d.ml`` gets the standard library's
``importlib.util.LazyLoader``: the module object exists at once, and its code (with scikit-learn)
runs the first time anything reads an attribute of it, so code that does use Open3D-ML still gets
all of it. Installed by ``flows/__init__.py``, before anything imports Open3D; an Open3D already
imported is left as it is.
"""

from __future__ import annotations

import importlib.abc
import importlib.machinery
import importlib.util
import sys

DEFERRED = ("open3d.ml",)


class _DeferredFinder(importlib.abc.MetaPathFinder):
    """Finds the modules of ``DEFERRED`` as the path finder does, with a lazy loader."""

    def __init__(self, names: tuple[str, ...]) -> None:
        self.names = set(names)

    def find_spec(self, name, path, target=None):
        if name not in self.names:
            return None
        spec = importlib.machinery.PathFinder.find_spec(name, path)
        if spec is None or not isinstance(spec.loader, importlib.abc.Loader) or not hasattr(spec.loader, "exec_module"):
            return spec
        self.names.discard(name)  # once: a reload finds it as usual
        spec.loader = importlib.util.LazyLoader(spec.loader)
        return spec


def defer_unused_open3d_modules() -> None:
    if "open3d" in sys.modules or any(isinstance(f, _DeferredFinder) for f in sys.meta_path):
        return
    sys.meta_path.insert(0, _DeferredFinder(DEFERRED))
