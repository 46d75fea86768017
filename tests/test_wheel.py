"""A wheel built from the repository works from anywhere (issue 12: `pip install <repo>`).

The wheel (``pip wheel --no-deps`` of a copy of the tracked files: ``project_wheel`` in
tests/conftest.py, built once per session and shared with tests/test_wings.py), checks what it
ships (the static assets as ``tissue.static`` package data; only the top-level names
tissue, tissue_app, tissue_tools: never a generic ``app``), installs it in a fresh venv and
runs the installed ``tissue screenshot`` from a temporary folder, then checks the PNG and
that the command printed its one line and nothing from viser.

The fresh venv is made without system site-packages and gets the wheel with ``--no-deps``;
its dependencies come from this environment's site-packages, named in a ``.pth`` file of
the fresh venv (resolving and copying ~800 MB of numpy/scipy/numba/viser/playwright took
3 minutes on this 2-core machine; the dependency lists themselves are checked by
tests/test_packaging.py). A plain path in a ``.pth`` does not run this environment's own
``.pth`` files, so the checkout's editable install stays out: the test asserts that the
modules and the assets are imported from the fresh venv.
"""

from __future__ import annotations

import io
import os
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest
from PIL import Image

ALLOWED_TOP = {"tissue", "tissue_app", "tissue_tools"}

pytestmark = [pytest.mark.browser, pytest.mark.slow]


def test_the_wheel_ships_the_assets_under_its_own_names(project_wheel):
    names = zipfile.ZipFile(project_wheel).namelist()
    tops = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
    assert tops == ALLOWED_TOP, tops  # no `app`, `tools` or `static` at the top level
    top_level = next(n for n in names if n.endswith(".dist-info/top_level.txt"))
    assert set(zipfile.ZipFile(project_wheel).read(top_level).decode().split()) <= ALLOWED_TOP
    for asset in ("tissue/static/viewer_texture.js", "tissue/static/tissue_texture.png",
                  "tissue/scenes/heart.toml"):
        assert asset in names, asset


def test_installed_wheel_takes_a_screenshot_from_another_folder(project_wheel, tmp_path):
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True,
                   timeout=300)
    py = venv / "bin" / "python"
    site = Path(subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()"
                                "['purelib'])"], capture_output=True, text=True, check=True
                               ).stdout.strip())
    # this environment's packages (the dependencies), after the fresh venv's own
    here = {sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]}
    (site / "_deps_from_test_env.pth").write_text("\n".join(sorted(here)) + "\n")
    out = subprocess.run([sys.executable, "-m", "pip", "--python", str(py), "install", "-q",
                          "--no-deps", "--no-index", str(project_wheel)], capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]

    work = tmp_path / "elsewhere"
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    where = subprocess.run(
        [str(py), "-c", "import tissue, tissue_app, importlib.resources as r; "
         "print(tissue.__file__); print(tissue_app.__file__); "
         "print(r.files('tissue.static') / 'viewer_texture.js')"],
        cwd=work, env=env, capture_output=True, text=True, timeout=120)
    assert where.returncode == 0, where.stderr
    for line in where.stdout.split():
        assert line.startswith(str(site)), f"imported from outside the fresh venv: {line}"
    assert "app" not in {p.name for p in site.iterdir()}  # no generic top-level package

    png = work / "shot.png"
    shot = subprocess.run([str(venv / "bin" / "tissue"), "screenshot", "--out", "shot.png",
                           "--width", "480", "--height", "320"],
                          cwd=work, env=env, capture_output=True, text=True, timeout=600)
    assert shot.returncode == 0, shot.stderr[-3000:]
    assert shot.stdout.strip().splitlines() == [f"wrote {png}"] or \
        shot.stdout.strip().splitlines() == ["wrote shot.png"], shot.stdout
    assert "(viser)" not in shot.stdout + shot.stderr, "viser's own prints leaked"
    img = Image.open(io.BytesIO(png.read_bytes())).convert("RGB")
    assert img.size == (480, 320)
    colours = len(set(img.getdata()))
    assert colours > 50, f"a real render of the textured tissue, got {colours} colours"
