"""Issue 6.3: the API reads only built-in scenes and files under the configured data
directory. Path traversal, absolute paths, drive letters and symlinks that escape the
data directory are refused with 4xx, and so are scene files inside it that name data or
base-surface files outside it; the running scene is untouched by every refusal.
"""

from __future__ import annotations

import os

import numpy as np
import pytest

from .conftest import make_api

SAMPLE_SCENE = 'name = "{name}"\n[geometry.base_surface]\nenabled = false\n'


def _frames():
    f = np.zeros((2, 3, 3, 3))
    f[..., 0] = np.arange(3)[:, None]
    f[..., 1] = np.arange(3)[None, :]
    f[1, 1, 1, 2] = 0.1
    return f


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    """root/data (the data directory) and root/outside (must stay unreadable)."""
    root = tmp_path_factory.mktemp("files")
    data, outside = root / "data", root / "outside"
    data.mkdir()
    outside.mkdir()
    # Outside: perfectly good files, so only the confinement can refuse them.
    (outside / "secret.toml").write_text(SAMPLE_SCENE.format(name="secret"))
    np.save(outside / "frames.npy", _frames())
    np.save(outside / "base.npy", np.zeros((8, 8)))
    # Inside.
    (data / "inside.toml").write_text(SAMPLE_SCENE.format(name="inside"))
    np.save(data / "frames.npy", _frames())
    np.save(data / "base.npy", np.full((8, 8), 0.05))
    (data / "ok_refs.toml").write_text('name = "okrefs"\n[data]\nsource = "frames.npy"\n'
                                       '[geometry.base_surface]\nsource = "base.npy"\n')
    (data / "sub").mkdir()
    (data / "sub" / "nested.toml").write_text(SAMPLE_SCENE.format(name="nested"))
    # Scene files inside that point outside.
    (data / "refs_parent.toml").write_text('name = "r1"\n[data]\nsource = "../outside/frames.npy"\n')
    (data / "refs_abs.toml").write_text(
        f'name = "r2"\n[data]\nsource = "{outside / "frames.npy"}"\n')
    (data / "refs_base.toml").write_text(
        'name = "r3"\n[geometry.base_surface]\nsource = "../outside/base.npy"\n')
    (data / "refs_link.toml").write_text('name = "r4"\n[data]\nsource = "frames_link.npy"\n')
    # Symlinks.
    os.symlink(outside / "secret.toml", data / "link_out.toml")
    os.symlink(outside, data / "linkdir")
    os.symlink(outside / "frames.npy", data / "frames_link.npy")
    os.symlink(data / "inside.toml", data / "link_in.toml")
    os.symlink("/etc/hostname", data / "etc_link.npy")
    return root


@pytest.fixture
def client(tree):
    c, session = make_api(data_dir=tree / "data")
    yield c
    session.stop()


REFUSED = [
    "../outside/secret.toml",
    "../outside/does_not_exist.toml",
    "sub/../../outside/secret.toml",
    "..",
    "../../../../../../etc/passwd",
    "..\\outside\\secret.toml",
    "sub\\..\\..\\outside\\secret.toml",
    "/etc/passwd",
    "/etc/hostname",
    "C:/Windows/win.ini",
    "C:\\Windows\\win.ini",
    "\\\\server\\share\\x.toml",
    "//server/share/x.toml",
    "link_out.toml",             # a symlink to a file outside
    "linkdir/secret.toml",       # through a symlinked directory
    "linkdir/does_not_exist.toml",
    "etc_link.npy",              # a symlink to a system file
    "refs_parent.toml",          # a scene inside naming data outside (..)
    "refs_abs.toml",             # ... (absolute)
    "refs_base.toml",            # ... a base surface outside
    "refs_link.toml",            # ... data through a symlink escaping
    "frames_link.npy",           # a data file that is a symlink escaping
    "x\x00.toml",
    "y" * 256,
]


@pytest.mark.parametrize("name", REFUSED)
def test_escaping_names_are_refused_with_4xx_and_the_scene_stays(tree, client, name):
    r = client.post("/api/scene", json={"name": name})
    assert 400 <= r.status_code < 500, (name, r.status_code, r.text)
    assert r.status_code != 200
    assert client.get("/api/health").json()["scene"] == "heart"
    # Nothing from outside leaks into the answer.
    assert "secret" not in r.json()["detail"].replace("secret.toml", "")


@pytest.mark.parametrize("name,scene_name", [
    ("inside.toml", "inside"),
    ("sub/nested.toml", "nested"),
    ("link_in.toml", "inside"),      # a symlink that stays inside is fine
    ("ok_refs.toml", "okrefs"),      # a scene naming files inside is fine
    ("frames.npy", "frames"),
])
def test_files_inside_the_data_dir_load(tree, client, name, scene_name):
    r = client.post("/api/scene", json={"name": name})
    assert r.status_code == 200, r.text
    assert client.get("/api/health").json()["scene"] == scene_name


def test_without_a_data_dir_only_builtin_scenes_load(tree):
    c, session = make_api(data_dir=None)
    try:
        r = c.post("/api/scene", json={"name": str(tree / "data" / "inside.toml")})
        assert r.status_code == 403
        r = c.post("/api/scene", json={"name": "inside.toml"})
        assert r.status_code == 422 and "no data directory" in r.json()["detail"]
        assert c.post("/api/scene", json={"name": "heart"}).status_code == 200
    finally:
        session.stop()


@pytest.mark.parametrize("source,status", [
    ("/etc/hostname", 403),
    ("../outside/base.npy", 403),            # relative to the built-in scene's folder
    ("linkdir/base.npy", 403),
    ("x\x00.npy", 422),
])
def test_params_cannot_point_the_base_surface_outside(tree, client, source, status):
    before = client.get("/api/params").json()
    r = client.patch("/api/params", json={"geometry": {"base_surface": {"source": source}}})
    assert r.status_code == status, r.text
    after = client.get("/api/params").json()
    assert after["geometry"] == before["geometry"] and after["physics"] == before["physics"]


def test_params_may_use_a_base_surface_inside_the_data_dir(tree, client):
    assert client.post("/api/scene", json={"name": "inside.toml"}).status_code == 200
    r = client.patch("/api/params", json={"geometry": {"base_surface": {"source": "base.npy",
                                                                        "enabled": True}}})
    assert r.status_code == 200, r.text
    assert r.json()["geometry"]["base_surface"]["source"] == "base.npy"


def test_mesh_format_cannot_name_a_file(client):
    for fmt in ("../../etc/passwd", "/etc/passwd", "glb/../../x"):
        assert client.get("/api/mesh", params={"format": fmt}).status_code == 422
