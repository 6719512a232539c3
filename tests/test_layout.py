"""The package's shape (issue 15's rules): modules small enough to read in one sitting, every
``__all__`` name defined (``from module import *`` never raises), no import cycle between the
package's modules, and its imports at the top of the files (optional dependencies excepted)."""

from __future__ import annotations

import ast
import importlib
import pathlib
import pkgutil

import eventgem_jax

ROOT = pathlib.Path(__file__).resolve().parents[1]
MAX_LINES = 600


def test_no_module_over_600_lines():
    long = {str(p.relative_to(ROOT)): n for p in sorted((ROOT / "eventgem_jax").rglob("*.py"))
            + sorted((ROOT / "weights_convert").rglob("*.py"))
            if (n := len(p.read_text().splitlines())) > MAX_LINES}
    assert not long, f"modules over {MAX_LINES} lines: {long}"


def test_every_all_entry_exists():
    missing = []
    for info in pkgutil.walk_packages(eventgem_jax.__path__, "eventgem_jax."):
        if info.name.endswith("__main__"):  # runs the command line on import
            continue
        mod = importlib.import_module(info.name)
        missing += [f"{info.name}.{n}" for n in getattr(mod, "__all__", ()) if not hasattr(mod, n)]
    assert not missing


# Imported where they are used, because the package does not require them (pyproject extras).
OPTIONAL = {"pyarrow", "dv_processing", "torch"}


def _modules():
    """{dotted name: parsed module} for every file of the package."""
    out = {}
    for p in sorted((ROOT / "eventgem_jax").rglob("*.py")):
        parts = list(p.relative_to(ROOT).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = (p, ast.parse(p.read_text()))
    return out


def _imported(node, package):
    """The dotted names an Import / ImportFrom node brings in (relative ones resolved)."""
    if isinstance(node, ast.Import):
        return [a.name for a in node.names]
    base = node.module or ""
    if node.level:
        up = package.split(".")[: len(package.split(".")) - node.level + 1]
        base = ".".join(up + ([node.module] if node.module else []))
    return [base] + [f"{base}.{a.name}" for a in node.names]


def test_no_import_cycle_between_modules():
    mods = _modules()
    graph = {}
    for name, (path, tree) in mods.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        deps = set()
        for node in ast.walk(tree):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                deps |= {d for d in _imported(node, package) if d in mods and d != name}
        graph[name] = deps
    state, cycles = {}, []

    def visit(u, path):
        state[u] = "open"
        for v in sorted(graph[u]):
            if state.get(v) == "open":
                cycles.append(path[path.index(v):] + [v])
            elif v not in state:
                visit(v, path + [v])
        state[u] = "done"

    for name in sorted(graph):
        if name not in state:
            visit(name, [name])
    assert not cycles, "import cycles: " + "; ".join(" -> ".join(c) for c in cycles)


def _layer(module: str) -> str:
    """A module's node in the subpackage graph: its subpackage (``eventgem_jax.evaluation.run`` ->
    ``evaluation``), a root module itself (``eventgem_jax.checkpoint`` -> ``checkpoint``), or the
    package's ``__init__`` (``eventgem_jax``)."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else parts[0]


def _graph(edges):
    out = {}
    for a, b, where in edges:
        out.setdefault(a, {}).setdefault(b, where)
    return out


def test_no_import_cycle_between_subpackages():
    # The data flow's layers: events -> frames -> models -> stages / rerank / training -> pipeline
    # -> deploy -> evaluation -> commands; a subpackage never imports one that imports it back.
    mods = _modules()
    edges = []
    for name, (path, tree) in mods.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        for node in ast.walk(tree):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                for d in _imported(node, package):
                    if d in mods and _layer(d) != _layer(name):
                        edges.append((_layer(name), _layer(d), f"{path.relative_to(ROOT)}:{node.lineno}"))
    graph = _graph(edges)
    cycles = []
    for a, deps in graph.items():
        for b, where in deps.items():
            seen, stack = set(), [b]
            while stack:
                u = stack.pop()
                for v in graph.get(u, {}):
                    if v not in seen:
                        seen.add(v)
                        stack.append(v)
            if a in seen:
                cycles.append(f"{a} -> {b} ({where})")
    assert not cycles, "subpackage import cycles: " + "; ".join(sorted(cycles))


def test_no_function_over_100_lines():
    long = []
    for name, (path, tree) in _modules().items():
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > 100:
                    long.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.name} ({n} lines)")
    assert not long, f"functions over 100 lines: {long}"


def test_imports_at_the_top_of_each_module():
    inner = []
    for name, (path, tree) in _modules().items():
        bodies = (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)
        top = {id(n) for stmt in tree.body if not isinstance(stmt, bodies) for n in ast.walk(stmt)}
        for node in ast.walk(tree):
            if isinstance(node, (ast.Import, ast.ImportFrom)) and id(node) not in top:
                roots = {n.split(".")[0] for n in _imported(node, name)}
                if not roots <= OPTIONAL:
                    inner.append(f"{path.relative_to(ROOT)}:{node.lineno}")
    assert not inner, f"imports inside functions or classes: {inner}"
