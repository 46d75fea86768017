"""The library never pulls in the GUI / web stack (docs/design.md, three wings)."""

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
