"""Session-wide: the machine's timing baseline (tests/timing.py), measured at the start and
shown in pytest's header, so a slow pass says why it was slow; and ``project_wheel``, the
wheel of the repository built once per session (tests/test_wheel.py installs it in a fresh
venv, tests/test_wings.py in a venv with the library's dependencies only)."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import timing

ROOT = Path(__file__).resolve().parent.parent


def pytest_report_header(config) -> str:
    m = timing.measure()
    return (f"timing baseline: slowness {m['slowness']:.2f} (contention {m['contention']:.2f}, "
            f"cpu factor {m['cpu_factor']:.2f}; workload {m['cpu_s'] * 1e3:.0f} ms CPU in "
            f"{m['wall_s'] * 1e3:.0f} ms wall); time limits scale by it")


def _tracked_copy(dst: Path) -> Path:
    """The repository's tracked files (git ls-files; the tree minus caches without git)."""
    try:
        files = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True,
                               check=True).stdout.decode().split("\0")
    except (OSError, subprocess.CalledProcessError):
        ignore = shutil.ignore_patterns(".git", ".venv", "build", "*.egg-info", "__pycache__")
        shutil.copytree(ROOT, dst, ignore=ignore)
        return dst
    for rel in filter(None, files):
        src = ROOT / rel
        if src.is_file():
            (dst / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dst / rel)
    return dst


@pytest.fixture(scope="session")
def project_wheel(tmp_path_factory) -> Path:
    """``pip wheel --no-deps`` of a copy of the tracked files (one build per session)."""
    tmp = tmp_path_factory.mktemp("wheel")
    src = _tracked_copy(tmp / "src")
    out = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w",
                          str(tmp / "dist"), str(src)], capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    (whl,) = (tmp / "dist").glob("tissue_sim-*.whl")
    return whl
