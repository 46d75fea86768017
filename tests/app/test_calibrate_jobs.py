"""Calibration jobs (``POST/DELETE /api/calibrate``) are bounded: a cancelled job stops inside
its current start (the solver asks before every linear solve), counts against the job cap
until its work has ended ("cancelling"), and no ended job keeps its measurement or scene."""

from __future__ import annotations

import gc
import threading
import time
import weakref

import numpy as np
import psutil
import pytest
from timing import limit

import tissue_app.web.api.calibrate as cal
from tests.reliability.conftest import make_api
from tissue.calibration.problem import equilibrium
from tissue.studies.scenes import scene_model

TOKEN = "jobs-t0k"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
FIT = ["structural.k", "shear.k"]


@pytest.fixture(scope="module")
def api():
    client, session = make_api(token=TOKEN)
    client.headers.update(AUTH)
    yield client
    jobs = getattr(client.app.state, "calibration_jobs", None)
    if jobs is not None:
        jobs.stop()
    session.stop()


def _job_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name == "calibration-jobs" and t.is_alive()]


def _cpu_s(thread: threading.Thread) -> float:
    """CPU seconds the OS has charged to ``thread`` (0 once it is gone)."""
    for th in psutil.Process().threads():
        if th.id == thread.native_id:
            return th.user_time + th.system_time
    return 0.0


def _wait_stopped(timeout: float) -> bool:
    """Until no calibration job thread runs or keeps computing (over 25 % of a core in a
    0.2 s window); whether that happened within ``timeout`` s."""
    end = time.perf_counter() + timeout
    while True:
        busy = False
        for t in _job_threads():
            c0 = _cpu_s(t)
            time.sleep(0.2)
            busy = busy or (t.is_alive() and _cpu_s(t) - c0 > 0.05)
        if not busy:
            return True
        if time.perf_counter() > end:
            return False


def heart_measurement(api, cases: int = 4) -> dict:
    """A measurement of the running heart scene (16 x 16 particles): ``cases`` load cases,
    every particle measured (slightly off the rest lattice, so the fit has work to do)."""
    pos = api.get("/api/state").json()["rest_positions"]
    n = len(pos)
    return {"sigma": 0.1, "cases": [
        {"name": f"c{c}", "loads": [{"particle": 17 + (c * 7) % (n - 34),
                                     "force": [0.0, 0.3, 1.0 + 0.01 * c]}],
         "positions": [[x + 0.001 * c for x in q] for q in pos]} for c in range(cases)]}


def one_solve_s(api, meas: dict) -> float:
    """This machine's time for one static solve of the job's model (the unit of work a
    cancel may wait for), the best of two."""
    scene = api.app.state.ctx.loop.call(lambda sim: sim.scene.model_copy(deep=True))
    model = scene_model(scene, np.asarray(api.get("/api/state").json()["rest_positions"])
                        .reshape(16, 16, 3))
    f = np.zeros((model.n, 3))
    load = meas["cases"][0]["loads"][0]
    f[load["particle"]] = load["force"]
    best = float("inf")
    for _ in range(2):
        t0 = time.perf_counter()
        equilibrium(model, f)
        best = min(best, time.perf_counter() - t0)
    return best


def _wait_status(api, job_id: str, wanted, timeout: float) -> dict:
    end = time.perf_counter() + timeout
    while True:
        st = api.get(f"/api/calibrate/{job_id}").json()
        if st["status"] in wanted or time.perf_counter() > end:
            return st
        time.sleep(0.02)


def test_a_cancelled_running_job_stops_inside_its_start(api):
    """One start of this job takes ~16 s here (92 static solves): DELETE while it runs ends
    its thread within a few solves' time (the baseline), not at the end of the start."""
    meas = heart_measurement(api)
    bound = limit(1.0) + 5 * one_solve_s(api, meas)
    assert _wait_stopped(limit(10))
    job = api.post("/api/calibrate", json={"measurement": meas, "fit": FIT}).json()
    assert _wait_status(api, job["id"], ("running",), limit(10))["status"] == "running"
    time.sleep(0.5)  # inside the least-squares loop of the one start
    assert api.get(f"/api/calibrate/{job['id']}").json()["progress"] == 0.0
    (thread,) = _job_threads()
    assert _cpu_s(thread) > 0.1  # it computes
    t0 = time.perf_counter()
    assert api.delete(f"/api/calibrate/{job['id']}").json()["status"] in ("cancelling",
                                                                         "cancelled")
    thread.join(bound)
    took = time.perf_counter() - t0
    assert _wait_stopped(0.0), f"the cancelled job still computes {took:.1f} s later " \
        f"(bound {bound:.1f} s)"
    assert not thread.is_alive()  # nothing else waits: the job thread has ended
    st = api.get(f"/api/calibrate/{job['id']}").json()
    assert st["status"] == "cancelled" and st["result"] is None


def test_post_delete_pairs_never_exceed_the_cap(api, monkeypatch):
    """A running job that is told to stop keeps counting ("cancelling") until its work has
    ended: the cap then refuses (429) instead of starting a third job beside it. The job
    acknowledges the cancel only when the test opens ``gate`` (a solver in the middle of a
    long linear solve); the solver itself is the real one."""
    gate = threading.Event()
    real = cal.calibrate

    def slow_to_stop(*args, should_stop=None, **kw):
        if should_stop is None:
            return real(*args, **kw)
        return real(*args, should_stop=lambda: should_stop() and gate.is_set(), **kw)

    monkeypatch.setattr(cal, "calibrate", slow_to_stop)
    meas = heart_measurement(api, cases=2)
    assert _wait_stopped(limit(10))

    def post():
        return api.post("/api/calibrate", json={"measurement": meas, "fit": FIT})

    a = post()
    assert a.status_code == 202, a.text
    a = a.json()["id"]
    assert _wait_status(api, a, ("running",), limit(10))["status"] == "running"
    b = post().json()["id"]  # queued behind a
    assert api.delete(f"/api/calibrate/{a}").json()["status"] == "cancelling"
    assert api.get(f"/api/calibrate/{a}").json()["status"] == "cancelling"
    third = post()
    assert third.status_code == 429 and "cancelling" in third.json()["detail"], third.text
    assert api.delete(f"/api/calibrate/{b}").json()["status"] == "cancelled"  # queued: at once
    c = post()
    assert c.status_code == 202, c.text  # a (cancelling) + c (queued)
    assert post().status_code == 429
    gate.set()
    assert _wait_status(api, a, ("cancelled",), limit(10))["status"] == "cancelled"
    c = c.json()["id"]
    assert api.delete(f"/api/calibrate/{c}").json()["status"] in ("cancelling", "cancelled")
    # the attacker's loop: POST + DELETE pairs; never more than the cap active at once
    ids = [a, b, c]
    for _ in range(12):
        r = post()
        assert r.status_code in (202, 429), r.text
        if r.status_code == 202:
            ids.append(r.json()["id"])
        active = [i for i in ids if api.get(f"/api/calibrate/{i}").json().get("status")
                  in ("queued", "running", "cancelling")]  # (404: an ended job, forgotten)
        assert len(active) <= cal.MAX_PENDING, active
        if r.status_code == 202:
            api.delete(f"/api/calibrate/{ids[-1]}")
    assert _wait_stopped(limit(10))


def test_ended_jobs_hold_no_measurement_or_scene(api, monkeypatch):
    """After POST + DELETE pairs of a large inline measurement (and one job that ran to its
    end), no job, queue or thread keeps a measurement or a scene copy alive."""
    measurements, scenes = [], []
    real_parse, real_submit = cal.measurement_from_dict, cal.CalibrationJobs.submit

    def parse(*args, **kw):
        m = real_parse(*args, **kw)
        measurements.append(weakref.ref(m))
        return m

    def submit(self, scene, *args, **kw):
        scenes.append(weakref.ref(scene))
        return real_submit(self, scene, *args, **kw)

    monkeypatch.setattr(cal, "measurement_from_dict", parse)
    monkeypatch.setattr(cal.CalibrationJobs, "submit", submit)
    assert _wait_stopped(limit(10))
    small = heart_measurement(api, cases=1)
    done = api.post("/api/calibrate", json={"measurement": small, "fit": FIT[:1]})
    assert done.status_code == 202, done.text
    st = _wait_status(api, done.json()["id"], ("done", "failed"), limit(120))
    assert st["status"] == "done", st
    big = heart_measurement(api, cases=40)  # ~0.4 MB of JSON
    codes = []
    for _ in range(6):
        r = api.post("/api/calibrate", json={"measurement": big, "fit": FIT, "starts": 4})
        codes.append(r.status_code)
        if r.status_code == 202:
            api.delete(f"/api/calibrate/{r.json()['id']}")
    assert codes.count(202) >= 3, codes
    _wait_stopped(limit(10))
    gc.collect()
    assert len(measurements) == 7 and len(scenes) == 1 + codes.count(202)
    alive = [r for r in measurements + scenes if r() is not None]
    assert not alive, f"{len(alive)} measurement / scene objects still held by ended jobs"


def test_a_model_over_the_job_size_is_refused_before_it_queues(api):
    """A 65 x 65 inline rest lattice (one static solve ~25 s here, every linear solve of it
    seconds long) is a 422 naming measurement.rest; 64 x 64 passes validation."""
    def meas(m: int) -> dict:
        rest = [[[float(i), float(j), 0.0] for j in range(m)] for i in range(m)]
        return {"rest": rest, "cases": [{"loads": [{"particle": m + 1, "force": [0, 0, 1]}],
                                         "positions": [[1.0, 1.0, 0.1]] + [None] * (m * m - 1)}]}

    r = api.post("/api/calibrate", json={"measurement": meas(65), "fit": FIT})
    assert r.status_code == 422, r.text
    assert "measurement.rest" in r.json()["detail"] and str(cal.MAX_JOB_PARTICLES) in \
        r.json()["detail"]
    assert _wait_stopped(limit(10))
    ok = api.post("/api/calibrate", json={"measurement": meas(64), "fit": FIT})
    assert ok.status_code == 202, ok.text
    assert api.delete(f"/api/calibrate/{ok.json()['id']}").status_code == 200
    assert _wait_stopped(limit(20))
