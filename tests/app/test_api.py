"""REST API against a real simulation session (no browser, no sockets: TestClient)."""

import time

import numpy as np
import pytest
from fastapi.testclient import TestClient

from tissue.simulation import build_simulation
from tissue_app.runtime.loop import SimulationLoop
from tissue_app.web.api import create_api
from tissue_app.web.context import AppContext, Settings


def _client(token=None, data_dir=None):
    sim = build_simulation("heart")
    session = SimulationLoop(sim, fps=60)
    session.start()
    ctx = AppContext(loop=session, settings=Settings(token=token, data_dir=data_dir),
                     build_simulation=build_simulation)
    return TestClient(create_api(ctx)), session


@pytest.fixture
def api():
    client, session = _client()
    yield client
    session.stop()


def test_health_and_scenes(api):
    h = api.get("/api/health").json()
    assert h["status"] == "ok" and h["scene"] == "heart"
    names = [s["name"] for s in api.get("/api/scenes").json()]
    assert "heart" in names


def test_state_shape(api):
    st = api.get("/api/state").json()
    assert len(st["positions"]) == 256 and len(st["rest_positions"]) == 256
    assert all(len(p) == 3 for p in st["positions"])


def test_force_then_step_moves_the_particle_and_delete_clears(api):
    api.post("/api/playback", json={"playing": False})
    before = np.array(api.get("/api/state").json()["positions"])[120]
    r = api.post("/api/forces", json={"particle": 120, "force": [0, 0, 5]})
    assert r.status_code == 200 and r.json()["forces"][0]["particle"] == 120
    out = api.post("/api/step", json={"steps": 500}).json()
    assert out["steps"] == 500
    time.sleep(0.1)  # the next published frame
    after = np.array(api.get("/api/state").json()["positions"])[120]
    assert after[2] - before[2] > 0.05
    assert api.delete("/api/forces").json() == {"forces": []}


@pytest.mark.parametrize("body", [
    {"particle": 10_000, "force": [0, 0, 1]},
    {"particle": -1, "force": [0, 0, 1]},
    {"particle": 1, "force": [0, 0]},
    {"particle": 1, "force": [0, 0, 1e9]},
    {"particle": 1, "force": [0, "x", 1]},
])
def test_bad_forces_are_422(api, body):
    r = api.post("/api/forces", json=body)
    assert r.status_code == 422, r.text


def test_params_roundtrip_and_refusal(api):
    p = api.get("/api/params").json()
    assert p["physics"]["structural"]["k"] > 0
    r = api.patch("/api/params", json={"physics": {"shear": {"k": 7.5}}})
    assert r.status_code == 200 and r.json()["physics"]["shear"]["k"] == 7.5
    r = api.patch("/api/params", json={"physics": {"shear": {"k": -7.5}}})
    assert r.status_code == 422 and "physics.shear.k" in r.json()["detail"]
    assert api.get("/api/params").json()["physics"]["shear"]["k"] == 7.5


def test_params_show_the_step_in_use_read_only(api):
    p = api.get("/api/params").json()
    ph = p["physics"]
    assert p["step"] == {"integrator": ph["integrator"], "dt": ph["dt"], "substeps": ph["substeps"],
                         "source": "manual", "reason": p["step"]["reason"], "precision": ph["precision"]}
    r = api.patch("/api/params", json={"step": {"dt": 0.5}})
    # the PATCH body has no ``step`` (issue 11: the schema says what is accepted): 422 naming it
    assert r.status_code == 422 and ["body", "step"] in [e["loc"] for e in r.json()["detail"]]
    assert api.get("/api/params").json()["step"] == p["step"]


def test_bad_scene_is_refused_and_current_scene_stays(api):
    r = api.post("/api/scene", json={"name": "nope"})
    assert r.status_code == 422 and "unknown scene" in r.json()["detail"]
    for bad in ("../../etc/passwd", "/etc/passwd", "..\\x.toml", "C:/x.toml"):
        assert api.post("/api/scene", json={"name": bad}).status_code == 403, bad
    assert api.get("/api/health").json()["scene"] == "heart"


def test_scene_from_data_dir(tmp_path):
    (tmp_path / "bad.toml").write_text('name = "bad"\n[physics]\ndt = -1\n')
    frames = np.zeros((2, 3, 3, 3))
    frames[..., 0] = np.arange(3)[:, None]
    frames[..., 1] = np.arange(3)[None, :]
    np.save(tmp_path / "seq.npy", frames)
    client, session = _client(data_dir=tmp_path)
    try:
        r = client.post("/api/scene", json={"name": "bad.toml"})
        assert r.status_code == 422 and "physics.dt" in r.json()["detail"]
        assert client.get("/api/health").json()["scene"] == "heart"
        r = client.post("/api/scene", json={"name": "seq.npy"})
        assert r.status_code == 200 and r.json()["lattice"] == [16, 16]  # the default physics
        assert client.get("/api/health").json()["scene"] == "seq"
    finally:
        session.stop()


def test_token_required_for_reads_and_writes():
    client, session = _client(token="s3cret")
    try:
        assert client.get("/api/state").status_code == 401
        assert client.get("/api/state", headers={"Authorization": "Bearer s3cret"}).status_code == 200
        health = client.get("/api/health").json()  # public, but shows no scene data
        assert health["status"] == "ok" and health["scene"] is None
        assert client.delete("/api/forces").status_code == 401
        assert client.delete("/api/forces", headers={"Authorization": "Bearer nope"}).status_code == 401
        assert client.delete("/api/forces", headers={"Authorization": "Bearer s3cret"}).status_code == 200
        assert client.delete("/api/forces", headers={"X-Tissue-Token": "s3cret"}).status_code == 200
    finally:
        session.stop()


@pytest.mark.parametrize("fmt,magic", [("glb", b"glTF"), ("ply", b"ply"), ("obj", b"")])
def test_mesh_download(api, fmt, magic):
    r = api.get(f"/api/mesh?format={fmt}")
    assert r.status_code == 200 and r.content.startswith(magic) and len(r.content) > 1000


def test_playback_and_reset(api):
    r = api.post("/api/playback", json={"playing": False, "frame": 100})
    assert r.json()["playing"] is False and r.json()["frame"] == 100
    assert api.post("/api/playback", json={"frame": 10_000}).status_code == 422
    assert api.post("/api/reset").status_code == 200
    assert api.get("/api/forces").json() == {"forces": []}


def test_step_bounds(api):
    assert api.post("/api/step", json={"steps": 0}).status_code == 422
    assert api.post("/api/step", json={"steps": 10_000_000}).status_code == 422


def test_screenshot_unavailable_is_503(api):
    assert api.get("/api/screenshot.png").status_code == 503


def test_the_openapi_document_shows_the_parameter_tables(api):
    """GET/PATCH /api/params carry the scene's own tables: every field, its bounds and its
    panel metadata are in /openapi.json (not an opaque object)."""
    doc = api.get("/openapi.json").json()
    defs = doc["components"]["schemas"]
    tables = [v for k, v in defs.items() if k.startswith("PhysicsSpec") and "Patch" not in k]
    assert tables and all({"structural", "virtual", "dt", "mass"} <= set(t["properties"]) for t in tables)
    patch = defs["PhysicsSpecPatch"]["properties"]
    assert patch["dt"]["maximum"] == 1.0 and patch["dt"]["x-ui"]["label"] == "dt"
    assert defs["FamilySpecPatch"]["properties"]["k"]["minimum"] == 0.0
    body = doc["paths"]["/api/params"]["patch"]["requestBody"]["content"]["application/json"]
    assert body["schema"]["$ref"].endswith("/ParamsPatch")


def test_a_null_inside_a_table_is_a_value_and_a_null_table_no_change(api):
    assert api.patch("/api/params", json={"physics": {"tolerance": 0.01}}).status_code == 200
    r = api.patch("/api/params", json={"physics": {"tolerance": None}, "geometry": None})
    assert r.status_code == 200 and r.json()["physics"]["tolerance"] is None
