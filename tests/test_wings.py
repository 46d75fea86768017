"""The wings install separately (pyproject extras): the library alone imports and runs; a CLI
command whose extra is missing exits 2 with one line naming the extra.

``test_library_alone_*`` builds ONE fresh venv per session with only the library: the
repository's wheel (``project_wheel``, tests/conftest.py) installed with ``--no-deps``, and
numpy scipy pydantic trimesh pillow with their own requirements linked in from this
environment (symlinks of exactly those distributions; numba is left out on purpose: the
NumPy reference must run). About 2 s here once the wheel is built (installing the
dependencies from pip's cache into the venv took 17 s); marked slow (it still runs in CI:
nothing deselects slow).
"""

import json
import pathlib
import re
import subprocess
import sys
import venv

import pytest

from tissue_app.cli import WINGS

ROOT = pathlib.Path(__file__).resolve().parent.parent
LIBRARY_DEPS = ("numpy", "scipy", "pydantic", "trimesh", "pillow")
MESSAGES = {
    "bench": "tissue bench needs the instruments: pip install 'tissue-sim[tools]'",
    "serve": "tissue serve needs the app: pip install 'tissue-sim[app]'",
}


def _blocked_cli(blocked: tuple[str, ...], *args: str) -> subprocess.CompletedProcess:
    """``tissue ARGS`` in a process where importing any of ``blocked`` fails (a missing extra)."""
    code = ("import sys\n"
            f"for name in {blocked!r}:\n"
            "    sys.modules[name] = None  # import raises ModuleNotFoundError\n"
            "from tissue_app.cli import main\n"
            f"sys.exit(main({list(args)!r}))\n")
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                          cwd=ROOT)


@pytest.mark.parametrize("module", WINGS["tools"][1])
def test_an_instrument_without_its_extra_prints_one_line(module):
    out = _blocked_cli((module,), "bench", "--quick")
    assert out.returncode == 2
    assert out.stderr.strip().splitlines() == [MESSAGES["bench"]], out.stderr
    assert out.stdout == ""


@pytest.mark.parametrize(("args", "needs"), [(("load", "--seconds", "1"), "load"),
                                             (("soak", "--seconds", "1"), "soak"),
                                             (("accuracy", "--quick"), "accuracy")])
def test_every_instrument_command_checks_the_tools_extra(args, needs):
    out = _blocked_cli(("httpx",), *args)
    assert out.returncode == 2
    assert out.stderr.strip() == f"tissue {needs} needs the instruments: pip install 'tissue-sim[tools]'"


@pytest.mark.parametrize("args", [("serve", "--headless"), ("screenshot", "--out", "x.png")])
def test_the_app_without_its_extra_prints_one_line(args):
    out = _blocked_cli(("viser",), *args)
    assert out.returncode == 2
    assert out.stderr.strip() == f"tissue {args[0]} needs the app: pip install 'tissue-sim[app]'"


def test_a_missing_first_party_module_is_a_bug_not_a_missing_extra():
    out = _blocked_cli(("tissue_tools.bench",), "bench", "--quick")
    assert out.returncode == 1 and "Traceback" in out.stderr


def test_batch_commands_need_no_extra():
    out = _blocked_cli(("viser", "fastapi", "uvicorn", "playwright", "httpx", "matplotlib"),
                       "run", "heart", "--steps", "3", "--json")
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["steps"] == 3


# ------------------------------------------------------------------ a venv with the library only
def _distribution_closure(names) -> dict:
    """The installed distributions ``names`` need (their requirements, recursively; those of
    an extra left out, other markers kept): {normalised name: importlib.metadata.Distribution}."""
    from importlib import metadata

    found, todo = {}, list(names)
    while todo:
        dist = metadata.distribution(todo.pop())
        key = dist.metadata["Name"].lower().replace("_", "-")
        if key in found:
            continue
        found[key] = dist
        for text in dist.requires or []:
            if "extra ==" not in text.partition(";")[2].replace("extra==", "extra =="):
                todo.append(re.match(r"[A-Za-z0-9._-]+", text).group(0))
    return found


def _link_distributions(dists: dict, site: pathlib.Path) -> None:
    """Symlink every top-level file and folder of ``dists`` (packages, ``*.libs``,
    ``*.dist-info``) from this environment into the venv's ``site`` (no other package of
    this environment becomes importable there)."""
    for dist in dists.values():
        tops = {f.parts[0] for f in dist.files or () if f.parts[0] not in ("..", "__pycache__")}
        for top in tops:
            src = pathlib.Path(dist.locate_file(top))
            if src.exists() and not (site / top).exists():
                (site / top).symlink_to(src, target_is_directory=src.is_dir())


@pytest.fixture(scope="session")
def library_venv(tmp_path_factory, project_wheel):
    env_dir = tmp_path_factory.mktemp("library-alone") / "venv"
    venv.create(env_dir, with_pip=False)
    py = env_dir / "bin" / "python"
    site = pathlib.Path(subprocess.run(
        [str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        capture_output=True, text=True, check=True).stdout.strip())
    deps = _distribution_closure(LIBRARY_DEPS)
    assert "numba" not in deps and "viser" not in deps, sorted(deps)
    _link_distributions(deps, site)
    out = subprocess.run([sys.executable, "-m", "pip", "--python", str(py), "install", "-q",
                          "--no-deps", "--no-index", str(project_wheel)], capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    return env_dir


@pytest.mark.slow
def test_library_alone_imports_and_runs_a_batch(library_venv, tmp_path):
    code = ("import sys, tissue, tissue.simulation\n"
            "from tissue.batch import run_batch\n"
            "res = run_batch('heart', steps=20)\n"
            "assert res['steps'] == 20 and len(res['positions']) == 256, res\n"
            "bad = sorted(n for n in sys.modules if n.split('.')[0] in "
            "('viser', 'fastapi', 'uvicorn', 'matplotlib', 'tissue_app', 'tissue_tools'))\n"
            "print(bad)\n")
    out = subprocess.run([str(library_venv / "bin" / "python"), "-c", code], capture_output=True,
                         text=True, timeout=120, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"
    # the NumPy reference without numba: at most one warning
    assert out.stderr.count("Warning") <= 1, out.stderr


@pytest.mark.slow
@pytest.mark.parametrize("command", sorted(MESSAGES))
def test_library_alone_cli_names_the_missing_extra(library_venv, tmp_path, command):
    out = subprocess.run([str(library_venv / "bin" / "tissue"), command], capture_output=True,
                         text=True, timeout=120, cwd=tmp_path)
    assert out.returncode == 2
    assert out.stderr.strip() == MESSAGES[command]
