"""Every numbered example in examples/ runs as a user would run it (a subprocess) and prints
what it claims. The subprocesses run three at a time (one module fixture, each on its own
free ports); each example is still its own test."""

import pathlib
import re
import socket
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
EXAMPLES = sorted((ROOT / "examples").glob("[0-9][0-9]_*.py"))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


#: example -> (extra arguments, a pattern its output must match)
EXPECT = {
    "01_model_and_step.py": ([], r"equilibrium: converged=True .* centre displaced [1-9]\.\d+ mm"),
    "02_scene_batch.py": ([], r"example-batch: converged=True"),
    "03_stream_to_viewer.py": (["--seconds", "2", "--port", str(_free_port())],
                               r"viewer: http://127\.0\.0\.1:\d+/[\s\S]*streamed [1-9]\d* frames"),
    "04_rest_client.py": ([], r"particle \d+: moved 0\.[1-9]\d* mm"),
    "05_export.py": ([], r"GLB: 4096 vertices, 7938 faces"),
}


def test_every_example_is_checked():
    assert [p.name for p in EXAMPLES] == sorted(EXPECT)


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, subprocess.CompletedProcess]:
    """Every example's finished process, each run in a folder of its own."""

    def run(name):
        cwd = tmp_path_factory.mktemp(name.removesuffix(".py"))
        return subprocess.run([sys.executable, str(ROOT / "examples" / name), *EXPECT[name][0]],
                              cwd=cwd, capture_output=True, text=True, timeout=240)

    with ThreadPoolExecutor(max_workers=3) as pool:
        return dict(zip(sorted(EXPECT), pool.map(run, sorted(EXPECT)), strict=True))


@pytest.mark.parametrize("name", sorted(EXPECT))
def test_example_runs(name, runs):
    _args, pattern = EXPECT[name]
    out = runs[name]
    assert out.returncode == 0, out.stderr[-2000:]
    assert re.search(pattern, out.stdout), out.stdout[-2000:]
