"""The house rules of the code (docs/design.md), read from the source with ``ast``: modules under
400 lines, functions under 80, no import circle among the project's modules, and no ``tasks/``
module that imports Prefect, Hydra, Zarr or ``flows/``.

Each rule is a plain function of {module name: source text}; the tests run it on the tree and on a
tiny example that breaks it, so each shows it can fail.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("tasks", "flows", "tests")
MAX_MODULE_LINES = 400
MAX_FUNCTION_LINES = 80
ORCHESTRATION = ("prefect", "hydra", "zarr", "flows")  # what no module of tasks/ may import


def project_sources(root: Path = ROOT, packages=PACKAGES) -> dict[str, str]:
    """{dotted module name: source} of every .py file under ``packages`` (``pkg/__init__.py`` is ``pkg``)."""
    out = {}
    for package in packages:
        for path in sorted((root / package).rglob("*.py")):
            parts = path.relative_to(root).with_suffix("").parts
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path.read_text(encoding="utf-8")
    return out


def _where(module: str) -> str:
    return module.replace(".", "/") + ".py"


def oversize_modules(sources: dict[str, str], limit: int = MAX_MODULE_LINES) -> list[str]:
    """'path: N lines' of every module longer than ``limit`` lines."""
    return [f"{_where(m)}: {n} lines (limit {limit})"
            for m, src in sources.items() if (n := len(src.splitlines())) > limit]


def long_functions(sources: dict[str, str], limit: int = MAX_FUNCTION_LINES) -> list[str]:
    """'path:line name: N lines' of every function (methods and nested ones too) longer than
    ``limit`` lines, decorators not counted."""
    out = []
    for m, src in sources.items():
        for node in ast.walk(ast.parse(src)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > limit:
                    out.append(f"{_where(m)}:{node.lineno} {node.name}: {n} lines (limit {limit})")
    return out


def _imported_names(module: str, tree: ast.AST, is_package: bool):
    """(line, dotted name) of everything ``module`` imports, at module level or inside functions;
    ``from x import y`` gives ``x.y`` (a module, or a name in ``x``), relative imports resolved."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parent = module.split(".")[: len(module.split(".")) - node.level + (1 if is_package else 0)]
                base = ".".join(parent + ([base] if base else []))
            for alias in node.names:
                yield node.lineno, f"{base}.{alias.name}" if base else alias.name


def import_graph(sources: dict[str, str]) -> dict[str, set[str]]:
    """{module: the project modules it imports}. ``from x import y`` is an edge to ``x.y`` when that
    is a module of the project, else to ``x``; ``import a.b`` an edge to ``a.b``."""
    modules = set(sources)
    packages = {m.rsplit(".", 1)[0] for m in modules if "." in m}
    graph: dict[str, set[str]] = {}
    for m, src in sources.items():
        edges = set()
        for _, name in _imported_names(m, ast.parse(src), m in packages):
            target = name if name in modules else name.rsplit(".", 1)[0] if "." in name else name
            if target in modules and target != m:
                edges.add(target)
        graph[m] = edges
    return graph


def import_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(cycles)


def _describe_cycle(component: list[str], graph: dict[str, set[str]]) -> str:
    inside = set(component)
    edges = [f"{a} -> {b}" for a in component for b in sorted(graph[a] & inside)]
    return f"import circle among {', '.join(component)}: " + "; ".join(edges)


def forbidden_imports(sources: dict[str, str], package: str = "tasks", forbidden=ORCHESTRATION) -> list[str]:
    """'path:line imports name' for every import of a ``forbidden`` top-level package by a module of
    ``package`` (at module level or inside a function)."""
    out = []
    for m, src in sources.items():
        if m != package and not m.startswith(package + "."):
            continue
        tree = ast.parse(src)
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            for name in names:
                if name.split(".")[0] in forbidden:
                    out.append(f"{_where(m)}:{node.lineno} imports {name}")
    return out


# --------------------------------------------------------------------------- the tree
def test_no_module_is_over_400_lines():
    bad = oversize_modules(project_sources())
    assert not bad, "modules over the limit (split them by what they do):\n" + "\n".join(bad)


def test_no_function_is_over_80_lines():
    bad = long_functions(project_sources())
    assert not bad, "functions over the limit:\n" + "\n".join(bad)


def test_no_import_circle():
    graph = import_graph(project_sources())
    assert len(graph) > 100 and sum(map(len, graph.values())) > 200  # the walk saw the project
    cycles = import_cycles(graph)
    assert not cycles, "\n".join(_describe_cycle(c, graph) for c in cycles)


def test_tasks_import_no_orchestration_library():
    sources = project_sources()
    assert sum(m.startswith("tasks.") for m in sources) > 50
    bad = forbidden_imports(sources)
    assert not bad, "tasks/ must not import Prefect, Hydra, Zarr or flows/:\n" + "\n".join(bad)


# --------------------------------------------------------------------------- the checkers can fail
def _body(n: int, indent: int = 4) -> str:
    return "".join(f"{' ' * indent}x{i} = {i}\n" for i in range(n))


def test_the_size_checkers_flag_what_is_over_their_limit():
    module = "def short():\n" + _body(3) + "\n\nclass C:\n    def long(self):\n" + _body(80, 8)
    sources = {"pkg.small": "x = 1\n" * 400, "pkg.big": "x = 1\n" * 401, "pkg.funcs": module}
    assert oversize_modules(sources) == ["pkg/big.py: 401 lines (limit 400)"]
    assert long_functions(sources) == ["pkg/funcs.py:8 long: 81 lines (limit 80)"]


def test_the_circle_checker_finds_function_level_and_from_imports():
    sources = {
        "pkg": "",
        "pkg.a": "from pkg import b\n",  # pkg.b is a module: an edge to it, not to pkg
        "pkg.b": "def f():\n    from .c import thing\n",  # relative, inside a function
        "pkg.c": "import pkg.a\nimport numpy\n",
        "pkg.d": "from pkg.a import name\n",  # into the circle, not part of it
    }
    graph = import_graph(sources)
    assert graph["pkg.a"] == {"pkg.b"} and graph["pkg.b"] == {"pkg.c"} and graph["pkg.d"] == {"pkg.a"}
    assert import_cycles(graph) == [["pkg.a", "pkg.b", "pkg.c"]]
    assert "pkg.b -> pkg.c" in _describe_cycle(["pkg.a", "pkg.b", "pkg.c"], graph)
    del sources["pkg.c"]
    assert import_cycles(import_graph(sources)) == []


def test_the_package_relative_import_resolves_to_the_package():
    sources = {"pkg": "from .a import x\n", "pkg.a": "from . import helper\n", "pkg.helper": ""}
    assert import_graph(sources) == {"pkg": {"pkg.a"}, "pkg.a": {"pkg.helper"}, "pkg.helper": set()}


def test_the_orchestration_checker_flags_tasks_only():
    sources = {
        "tasks.step": "import numpy\ndef f():\n    import prefect\n",
        "tasks.store": "from zarr.storage import LocalStore\n",
        "tasks.wiring": "from flows.store import open_store\n",
        "tasks.fine": "import hydrant\nfrom .prefect import x\n",  # other names, a relative module
        "flows.cli": "import hydra\n",
    }
    assert forbidden_imports(sources) == [
        "tasks/step.py:3 imports prefect", "tasks/store.py:1 imports zarr.storage", "tasks/wiring.py:1 imports flows.store",
    ]
