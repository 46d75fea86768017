"""POST /api/calibrate: a background job with progress and a result (issue 14)."""

import json
import pathlib
import time

import pytest
from fastapi.testclient import TestClient

from tissue.simulation import build_simulation
from tissue_app.runtime.loop import SimulationLoop
from tissue_app.web.api import create_api
from tissue_app.web.context import AppContext, Settings

E2 = pathlib.Path(__file__).resolve().parents[2] / "examples" / "calibration"
FIT = ["structural.k", "shear.k", "bending.k", "virtual.creep.1"]


def _api(data_dir):
    sim = build_simulation(str(E2 / "e2.toml"))
    session = SimulationLoop(sim, fps=60)
    session.start()
    ctx = AppContext(loop=session, settings=Settings(token="t0k", data_dir=data_dir),
                     build_simulation=build_simulation)
    return TestClient(create_api(ctx), headers={"Authorization": "Bearer t0k"}), session


@pytest.fixture
def api():
    client, session = _api(E2)
    yield client
    session.stop()


def _wait(api, job_id, timeout=120.0):
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < timeout:
        st = api.get(f"/api/calibrate/{job_id}").json()
        if st["status"] in ("done", "failed"):
            return st
        assert 0.0 <= st["progress"] <= 1.0
        time.sleep(0.05)
    raise AssertionError("calibration job did not finish")


def test_job_lifecycle_with_a_file_and_the_viewer_keeps_running(api):
    r = api.post("/api/calibrate", json={"measurement": "e2_measurement.json", "fit": FIT})
    assert r.status_code == 202, r.text
    job = r.json()
    t0 = api.get("/api/state").json()["time"]
    assert api.get("/api/health").status_code == 200  # answers while the job runs
    st = _wait(api, job["id"])
    assert st["status"] == "done", st["error"]
    assert st["progress"] == 1.0
    values = {p["name"]: p for p in st["result"]["parameters"]}
    assert abs(values["structural.k"]["value"] - 10.0) <= 3 * values["structural.k"]["stderr"]
    json.dumps(st, allow_nan=False)  # no NaN reaches a client
    assert api.get("/api/state").json()["time"] >= t0


def test_inline_measurement_bad_input_and_limits(api):
    meas = json.loads((E2 / "e2_measurement.json").read_text())
    bad = {**meas, "cases": [{**meas["cases"][0], "sigma": -1}]}
    r = api.post("/api/calibrate", json={"measurement": bad, "fit": FIT})
    assert r.status_code == 422 and "cases[0].sigma" in r.json()["detail"]
    r = api.post("/api/calibrate", json={"measurement": meas, "fit": ["structural.q"]})
    assert r.status_code == 422 and "structural.q" in r.json()["detail"]
    r = api.post("/api/calibrate", json={"measurement": "../e2.toml", "fit": FIT})
    assert r.status_code == 403
    assert api.get("/api/calibrate/nope").status_code == 404
    r = api.post("/api/calibrate", json={"measurement": meas, "fit": FIT},
                 headers={"Authorization": "Bearer wrong"})
    assert r.status_code == 401
    answers = [api.post("/api/calibrate", json={"measurement": meas, "fit": FIT, "starts": 4})
               for _ in range(3)]
    assert [a.status_code for a in answers] == [202, 202, 429]
    for a in answers[:2]:  # leave no work running behind the next tests
        api.delete(f"/api/calibrate/{a.json()['id']}")


def test_a_cancelled_job_stops(api):
    meas = json.loads((E2 / "e2_measurement.json").read_text())
    ids = [api.post("/api/calibrate", json={"measurement": meas, "fit": FIT, "starts": 8}
                    ).json()["id"] for _ in range(2)]
    for job_id in ids:  # the running one stops inside its start, the queued one at once
        assert api.delete(f"/api/calibrate/{job_id}").json()["status"] in ("cancelling",
                                                                           "cancelled")
    assert api.delete("/api/calibrate/nope").status_code == 404
    t0 = time.perf_counter()
    while any(api.get(f"/api/calibrate/{i}").json()["status"] != "cancelled" for i in ids):
        assert time.perf_counter() - t0 < 30, "a cancelled job did not stop"
        time.sleep(0.05)
    again = api.post("/api/calibrate", json={"measurement": meas, "fit": FIT[:1]})
    assert again.status_code == 202  # the cancelled ones no longer count
    assert [api.get(f"/api/calibrate/{i}").json()["status"] for i in ids] == ["cancelled"] * 2
    api.delete(f"/api/calibrate/{again.json()['id']}")  # no job left running at exit


def test_a_scene_naming_a_measurement_outside_the_data_dir_is_refused(tmp_path):
    (tmp_path / "s.toml").write_text('name = "x"\nmeasurement = "/etc/hostname"\n')
    client, session = _api(tmp_path)
    try:
        r = client.post("/api/scene", json={"name": "s.toml"})
        assert r.status_code == 403 and "measurement" in r.json()["detail"]
    finally:
        session.stop()


def test_a_load_on_a_particle_the_model_lacks_is_a_422_at_post(api):
    """The particle count is checked when the job is asked for, not when it runs."""
    pos = api.get("/api/state").json()["rest_positions"]
    r = api.post("/api/calibrate", json={"measurement": {"sigma": 0.1, "cases": [
        {"loads": [{"particle": len(pos) + 6, "force": [0.0, 0.0, 1.0]}], "positions": pos}]},
        "fit": ["structural.k"]})
    assert r.status_code == 422, r.text
    assert f"particle = {len(pos) + 6}" in r.json()["detail"], r.text
    assert f"0..{len(pos) - 1}" in r.json()["detail"], r.text
