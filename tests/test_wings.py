"""The wings install separately (pyproject extras): the library alone imports and runs; a CLI
command whose extra is missing exits 2 with one line naming the extra.

``test_library_alone_*`` builds ONE fresh venv per session with only the library
(``pip install --no-deps --no-build-isolation`` of a copy of the tree, plus numpy scipy pydantic
trimesh pillow from pip's cache; numba is left out on purpose: the NumPy reference must run).
About 25 s here; marked slow (it still runs in CI: nothing deselects slow).
"""

import json
import pathlib
import shutil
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
@pytest.fixture(scope="session")
def library_venv(tmp_path_factory):
    base = tmp_path_factory.mktemp("library-alone")
    src = base / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    for folder in ("tissue", "app", "tools", "static"):
        shutil.copytree(ROOT / folder, src / folder, ignore=shutil.ignore_patterns("__pycache__"))
    env_dir = base / "venv"
    venv.create(env_dir, with_pip=True)
    py = env_dir / "bin" / "python"

    def pip(*args):
        out = subprocess.run([str(py), "-m", "pip", "install", "-q", *args], capture_output=True,
                             text=True, timeout=300)
        assert out.returncode == 0, out.stderr[-3000:]

    pip(*LIBRARY_DEPS, "setuptools>=68", "wheel")
    pip("--no-deps", "--no-build-isolation", str(src))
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
