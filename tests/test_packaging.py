"""The distribution lists every package of the tree and claims no generic import name."""

import pathlib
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
