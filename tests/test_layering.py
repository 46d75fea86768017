"""The library never pulls in the GUI / web stack (docs/design.md, three wings); the app never pulls in the
instruments (tissue_tools) except lazily from the CLI."""

import ast
import pathlib
import subprocess
import sys

FORBIDDEN = ("viser", "fastapi", "uvicorn", "starlette", "app", "tissue_app", "tissue_tools")
ROOT = pathlib.Path(__file__).resolve().parent.parent


def test_import_tissue_loads_no_gui_or_web_modules():
    code = (
        "import sys, importlib, pkgutil, tissue\n"
        "for m in pkgutil.walk_packages(tissue.__path__, 'tissue.'):\n"
        "    importlib.import_module(m.name)\n"
        f"bad = sorted(n for n in sys.modules if n.split('.')[0] in {FORBIDDEN!r})\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT
    )
    assert out.stdout.strip() == "", f"tissue imported: {out.stdout.strip()}"


def test_no_forbidden_import_statements_in_tissue_sources():
    offenders = []
    for path in (ROOT / "tissue").rglob("*.py"):
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [node.module]
            offenders += [f"{path}:{node.lineno} {n}" for n in names if n.split(".")[0] in FORBIDDEN]
    assert offenders == []


def _module_level_imports(tree: ast.AST):
    """Import nodes executed when the module is imported (not those inside a function)."""
    todo = list(ast.iter_child_nodes(tree))
    while todo:
        node = todo.pop()
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda):
            continue
        if isinstance(node, ast.Import | ast.ImportFrom):
            yield node
        todo.extend(ast.iter_child_nodes(node))


def test_app_imports_the_instruments_only_lazily():
    """tissue_app never imports tissue_tools at module level (the CLI dispatches lazily)."""
    offenders = []
    for path in (ROOT / "app").rglob("*.py"):
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in _module_level_imports(tree):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else [node.module or ""]
            offenders += [f"{path}:{node.lineno} {n}" for n in names if n.split(".")[0] == "tissue_tools"]
    assert offenders == []


def test_module_level_import_finder_sees_nested_blocks():
    tree = ast.parse("import a\nif x:\n    import b\ndef f():\n    import c\nclass K:\n    import d\n")
    assert sorted(n.names[0].name for n in _module_level_imports(tree)) == ["a", "b", "d"]


def test_importing_every_app_module_loads_no_instrument():
    code = (
        "import sys, importlib, pkgutil, tissue_app\n"
        "for m in pkgutil.walk_packages(tissue_app.__path__, 'tissue_app.'):\n"
        "    importlib.import_module(m.name)\n"
        "print(','.join(sorted(n for n in sys.modules if n.split('.')[0] == 'tissue_tools')))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=ROOT)
    assert out.stdout.strip() == "", f"tissue_app imported: {out.stdout.strip()}"


# ------------------------------------------------------------------ layers inside the library
#: tissue's layers, bottom first: a module may import its own layer and the ones below, never
#: one above (docs/design.md, "Rooms of the library"). Lazy imports inside functions count too.
LAYERS = (
    ("tissue", "tissue.errors", "tissue.names", "tissue.files"),  # the base: messages, limits, files
    ("tissue.spec", "tissue.texture", "tissue.records"),  # the scene's tables, the texture, records
    ("tissue.geometry",),
    ("tissue.physics",),
    ("tissue.stepping",),
    ("tissue.scene",),
    ("tissue.data",),
    ("tissue.playback", "tissue.interaction", "tissue.export"),
    ("tissue.changes", "tissue.simulation"),
    ("tissue.batch", "tissue.studies", "tissue.experiments", "tissue.calibration"),
)


def layer_of(module: str) -> int:
    """The layer of a tissue module: its longest listed prefix."""
    best, rank = "", -1
    for i, names in enumerate(LAYERS):
        for name in names:
            if (module == name or module.startswith(name + ".")) and len(name) > len(best):
                best, rank = name, i
    return rank


def upward_imports(graph: dict[str, set[str]]) -> list[str]:
    """``a -> b`` for every tissue module ``a`` importing a tissue module ``b`` of a higher layer."""
    out = []
    for mod, targets in sorted(graph.items()):
        if mod.split(".")[0] != "tissue":
            continue
        for t in sorted(targets):
            if t.startswith("tissue.") and layer_of(t) > layer_of(mod):
                out.append(f"{mod} -> {t}")
    return out


def test_every_library_module_has_a_layer():
    from test_import_graph import modules

    missing = [m for m in modules() if m.split(".")[0] == "tissue" and layer_of(m) < 0]
    assert missing == []


def test_no_library_module_imports_a_layer_above_its_own():
    """Geometry reads files through tissue.files (not the data loaders above it); physics
    takes its tables from tissue.spec (the experiment files are read above it)."""
    from test_import_graph import import_graph

    assert upward_imports(import_graph()) == []


def test_the_layer_check_catches_the_breaks_it_guards():
    graph = {"tissue.geometry.base_surface": {"tissue.data.loaders"},
             "tissue.physics.params": {"tissue.scene"},
             "tissue.simulation": {"tissue.physics.model", "tissue.spec"}}
    assert upward_imports(graph) == ["tissue.geometry.base_surface -> tissue.data.loaders",
                                     "tissue.physics.params -> tissue.scene"]
