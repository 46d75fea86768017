"""The `tissue` command line, run as a user runs it (subprocess)."""

import json
import subprocess
import sys

import pytest


def tissue(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "tissue_app.cli", *args], capture_output=True,
                          text=True, timeout=timeout)


def test_help_lists_the_commands():
    out = tissue("--help")
    assert out.returncode == 0
    for cmd in ("serve", "screenshot", "scenes", "run", "export", "experiment", "bench"):
        assert cmd in out.stdout


def test_scenes_json():
    out = tissue("scenes", "--json")
    assert out.returncode == 0
    names = [row["name"] for row in json.loads(out.stdout)]
    assert "heart" in names


def test_run_steps_json():
    out = tissue("run", "heart", "--steps", "50", "--json")
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout)
    assert res["steps"] == 50 and res["scene"] == "heart" and len(res["positions"]) == 256


def test_export_writes_a_loadable_file(tmp_path):
    import trimesh

    path = tmp_path / "heart.glb"
    out = tissue("export", "heart", "--out", str(path))
    assert out.returncode == 0, out.stderr
    mesh = trimesh.load(path, force="mesh")
    assert len(mesh.vertices) == 64 * 64


@pytest.mark.parametrize("args,needle", [
    (("run", "nope", "--steps", "1"), "unknown scene 'nope'"),
    (("experiment", "E9"), "unknown experiment 'E9'"),
    (("export", "heart", "--out", "/tmp/x.xyz"), "unknown format"),
    (("serve", "--headless", "--max-sessions", "0"), "--max-sessions 0: expected 1..1000"),
    (("serve", "--headless", "--idle-minutes", "-1"), "--idle-minutes -1.0"),
    (("serve", "--headless", "--mode", "class"), "invalid choice: 'class'"),
    (("load", "--mode", "private", "--clients", "0"), "--clients 0: expected 1..200"),
])
def test_user_errors_exit_2_without_traceback(args, needle):
    out = tissue(*args)
    assert out.returncode == 2
    assert needle in out.stderr
    assert "Traceback" not in out.stderr
