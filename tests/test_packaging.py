"""The distribution lists every package of the tree, claims no generic import name, and its
dependencies follow the wings (the library installs alone; app, tools and test are extras)."""

import ast
import pathlib
import re
import sys
import tomllib

ROOT = pathlib.Path(__file__).resolve().parent.parent


def _config() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]


def _tree_packages() -> set[str]:
    """Every folder with an ``__init__.py``, named as it installs (package-dir mapping)."""
    dirs = {folder: name for name, folder in _config()["package-dir"].items()}
    dirs.setdefault("tissue", "tissue")
    found = set()
    for folder, name in dirs.items():
        for init in (ROOT / folder).rglob("__init__.py"):
            rel = init.parent.relative_to(ROOT / folder).parts
            found.add(".".join((name, *rel)))
    return found


def test_every_package_in_the_tree_is_listed():
    assert set(_config()["packages"]) == _tree_packages()


def test_no_generic_top_level_import_name():
    tops = {name.split(".")[0] for name in _config()["packages"]}
    assert tops <= {"tissue", "tissue_app", "tissue_tools"}, tops


#: import name -> distribution name, where they differ
DIST_OF = {"PIL": "pillow", "warp": "warp-lang", "yaml": "pyyaml",
           "check_jsonschema": "check-jsonschema", "kubernetes_validate": "kubernetes-validate"}
#: folder -> the extras its modules may rely on (the core dependencies always)
#: (tools: "bench" holds the optional peers of `tissue bench --peers`, imported lazily)
WING_EXTRAS = {"tissue": (), "app": ("app",), "tools": ("tools", "bench"), "tests": ("test",)}
#: third-party modules the library may import lazily (inside a function) for an optional feature
LIBRARY_OPTIONAL = {"matplotlib": "experiment plots; `tissue experiment --plot` checks the app extra",
                    "distributed": "parallel studies (tissue.studies.runner); `tissue sweep` and "
                                   "`tissue calibrate --scheduler` check the studies extra"}


def _requirement_names(reqs: list[str], extras: dict) -> set[str]:
    """Distribution names of ``reqs``, self-referencing extras (``tissue-sim[app]``) expanded."""
    names = set()
    for req in reqs:
        name = re.split(r"[\s\[<>=!~;]", req, maxsplit=1)[0].lower()
        if name == "tissue-sim":
            for extra in re.search(r"\[(.*?)\]", req).group(1).split(","):
                names |= _requirement_names(extras[extra.strip()], extras)
        else:
            names.add(name)
    return names


def _module_level(tree: ast.AST) -> set[ast.AST]:
    """The import nodes run at import time (outside any function)."""
    found, todo = set(), list(ast.iter_child_nodes(tree))
    while todo:
        node = todo.pop()
        if not isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda):
            found.add(node)
            todo.extend(ast.iter_child_nodes(node))
    return found


def _third_party_imports(folder: str, module_level_only: bool = False) -> dict[str, list[str]]:
    first_party = {"tissue", "tissue_app", "tissue_tools", "tests"}
    # tests/ is on pytest's pythonpath: its own helper modules (tolerances.py, ...) are local
    first_party |= {p.stem for p in (ROOT / "tests").glob("*.py")}
    found: dict[str, list[str]] = {}
    for path in sorted((ROOT / folder).rglob("*.py")):
        tree = ast.parse(path.read_text(), filename=str(path))
        nodes = _module_level(tree) if module_level_only else ast.walk(tree)
        for node in nodes:
            if isinstance(node, ast.Import):
                tops = [a.name.split(".")[0] for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                tops = [node.module.split(".")[0]]
            else:
                continue
            for top in tops:
                if top not in sys.stdlib_module_names and top not in first_party:
                    found.setdefault(DIST_OF.get(top, top).lower(), []).append(
                        f"{path.relative_to(ROOT)}:{node.lineno}")
    return found


def test_every_third_party_import_is_a_dependency_of_its_wing():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    extras = project["optional-dependencies"]
    core = _requirement_names(project["dependencies"], extras)
    missing = []
    for folder, wing_extras in WING_EXTRAS.items():
        allowed = set(core) | (set(LIBRARY_OPTIONAL) if folder == "tissue" else set())
        for extra in wing_extras:
            allowed |= _requirement_names(extras[extra], extras)
        for dist, where in _third_party_imports(folder).items():
            if dist not in allowed:
                missing.append(f"{dist} ({folder}, e.g. {where[0]})")
    assert missing == []


def test_the_library_needs_only_the_core_dependencies():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    core = _requirement_names(project["dependencies"], project["optional-dependencies"])
    assert core == {"numpy", "scipy", "pydantic", "trimesh", "pillow", "numba"}
    assert set(_third_party_imports("tissue")) <= core | set(LIBRARY_OPTIONAL)
    assert set(_third_party_imports("tissue", module_level_only=True)) <= core


def test_the_cli_checks_the_modules_its_extras_install():
    """tissue_app.cli.WINGS (what a command checks before running) lists only modules of that extra."""
    from tissue_app.cli import WINGS

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    extras = project["optional-dependencies"]
    for extra, (_label, modules) in WINGS.items():
        dists = _requirement_names(extras[extra], extras)
        assert {DIST_OF.get(m, m) for m in modules} <= dists, extra
