"""No import cycles among the modules of tissue, tissue_app and tissue_tools.

The graph: one node per module, one edge per ``import`` / ``from ... import`` statement
anywhere in the file (module level AND inside functions: a lazy import is still a
dependency), read from the source's AST. ``from pkg import name`` points at the module
``pkg.name`` when that is a module, else at ``pkg``.
"""

import ast
import pathlib

ROOT = pathlib.Path(__file__).resolve().parent.parent
#: installed name -> folder (pyproject's package-dir)
WINGS = {"tissue": "tissue", "tissue_app": "app", "tissue_tools": "tools"}
#: pairs allowed for now, each with the change that removes it (none left)
ALLOWED_CYCLES: set[frozenset[str]] = set()


def modules() -> dict[str, pathlib.Path]:
    found = {}
    for name, folder in WINGS.items():
        for path in (ROOT / folder).rglob("*.py"):
            rel = path.relative_to(ROOT / folder).with_suffix("").parts
            if rel[-1] == "__init__":
                rel = rel[:-1]
            found[".".join((name, *rel))] = path
    return found


def import_graph() -> dict[str, set[str]]:
    mods = modules()
    graph: dict[str, set[str]] = {m: set() for m in mods}
    for mod, path in mods.items():
        package = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            targets = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    parts = package.split(".")
                    parts = parts[: len(parts) - node.level + 1]
                    base = ".".join(parts + ([node.module] if node.module else []))
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in mods else base
                           for a in node.names]
            graph[mod].update(t for t in targets if t in mods and t != mod)
    return graph


def cycles(graph: dict[str, set[str]]) -> list[set[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[set[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.add(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(comp)

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_graph_sees_lazy_and_relative_imports():
    graph = import_graph()
    assert "tissue.scene" in graph["tissue_tools.load"]  # imported inside main()
    assert "tissue_app.viewer.view" in graph["tissue_app.server"]  # imported inside a method
    assert "tissue.physics.state" in graph["tissue.physics.model"]


def test_no_import_cycles():
    found = [c for c in cycles(import_graph()) if frozenset(c) not in ALLOWED_CYCLES]
    assert found == [], f"import cycles: {[sorted(c) for c in found]}"


def test_the_check_catches_a_lazy_cycle():
    graph = {"a": {"b"}, "b": {"a"}, "c": {"a"}}
    assert cycles(graph) == [{"a", "b"}]
