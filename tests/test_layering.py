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
