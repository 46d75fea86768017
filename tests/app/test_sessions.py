"""Sessions: the manager's table and limits, and /api/sessions through the REST API
(in-process, TestClient; no viewer). Real websocket tabs: tests/app/test_private_mode.py."""

import time

import numpy as np
import pytest
from fastapi.testclient import TestClient

from tissue.errors import ParameterError
from tissue.simulation import build_simulation
from tissue_app.runtime.loop import SimulationStopped
from tissue_app.runtime.sessions import SessionLimitError, SessionManager, check_limits
from tissue_app.web.api import create_api
from tissue_app.web.context import AppContext, Settings


@pytest.fixture
def manager():
    m = SessionManager(build_simulation, "heart", mode="private", max_sessions=3,
                       idle_minutes=60)
    m.start()
    yield m
    m.stop()


#: the class token and the lecturer's: these tests act as the lecturer, who sees every session
CLASS, ADMIN = "class-token-0123456", "admin-token-0123456"


@pytest.fixture
def api(manager):
    ctx = AppContext(loop=manager.default.loop,
                     settings=Settings(token=CLASS, admin_token=ADMIN),
                     build_simulation=build_simulation, sessions=manager)
    return TestClient(create_api(ctx), headers={"Authorization": f"Bearer {ADMIN}"})


def test_limits_are_checked_with_the_flag_named():
    for args, flag in ((("lecture", 4, 5.0), "--mode"), (("private", 0, 5.0), "--max-sessions"),
                       (("private", 4, 0.0), "--idle-minutes"),
                       (("private", 4, float("nan")), "--idle-minutes")):
        with pytest.raises(ParameterError, match=flag):
            check_limits(*args)


def test_create_counts_against_the_limit_and_delete_frees(manager):
    a = manager.create()
    b = manager.create()
    c = manager.create()  # three besides the hidden default one
    assert len({a.id, b.id, c.id}) == 3 and manager.count() == 3 and not manager.accepting
    with pytest.raises(SessionLimitError):
        manager.create()
    assert manager.refused == 1
    assert manager.delete(a.id) and manager.accepting
    assert not manager.delete(a.id)
    with pytest.raises(ValueError):
        manager.delete("default")
    assert not a.loop.running  # its thread stopped


def test_idle_sessions_are_released_and_used_ones_kept():
    m = SessionManager(build_simulation, "heart", mode="private", max_sessions=4,
                       idle_minutes=0.01)  # 0.6 s
    m.start()
    try:
        idle = m.create()
        kept = m.create()
        t_end = time.time() + 1.5
        while time.time() < t_end:  # REST use keeps `kept` alive
            assert m.get(kept.id) is not None
            time.sleep(0.1)
        assert m.reap() in ([idle.id], [])  # the reaper thread may have been first
        assert m.get(idle.id, touch=False) is None
        assert m.get(kept.id, touch=False) is not None and m.released >= 1
        assert m.get("default", touch=False) is not None  # never released
    finally:
        m.stop()


def test_sessions_rest_list_create_delete_and_limits(api):
    r = api.get("/api/sessions")
    assert r.status_code == 200 and [s["id"] for s in r.json()] == ["default"]
    r = api.post("/api/sessions")
    assert r.status_code == 201
    sid = r.json()["id"]
    assert r.json()["origin"] == "rest" and r.json()["clients"] == 0
    assert api.post("/api/sessions").status_code == 201
    assert api.post("/api/sessions").status_code == 201  # the third: default is not counted
    full = api.post("/api/sessions")
    assert full.status_code == 503 and "--max-sessions" in full.json()["detail"]
    assert api.get("/api/ready").status_code == 503
    h = api.get("/api/health").json()
    assert h["sessions"] == 3 and h["accepting"] is False and h["mode"] == "private"
    assert {s["id"] for s in h["session_load"]} >= {"default", sid}
    assert api.delete(f"/api/sessions/{sid}").status_code == 204
    assert api.delete(f"/api/sessions/{sid}").status_code == 404
    assert api.delete("/api/sessions/default").status_code == 409
    assert api.get(f"/api/sessions/{sid}/state").status_code == 404
    assert api.get("/api/ready").json()["accepting"] is True


def test_sessions_need_the_token_but_readiness_and_health_do_not(api):
    bare = TestClient(api.app)
    sid = api.post("/api/sessions").json()["id"]
    assert bare.post("/api/sessions").status_code == 401
    assert bare.get("/api/sessions").status_code == 401
    assert bare.get(f"/api/sessions/{sid}/state").status_code == 401
    assert bare.delete(f"/api/sessions/{sid}").status_code == 401
    assert bare.get("/api/ready").status_code == 200
    health = bare.get("/api/health").json()
    # a balancer sees the count and whether this replica accepts; not the ids (or the scene)
    assert health["sessions"] == 1 and health["session_load"] == [] and health["scene"] is None
    authed = api.get("/api/health").json()
    assert {e["id"] for e in authed["session_load"]} == {"default", sid}


def test_a_patch_load_and_reset_in_one_session_never_change_another(api):
    a = api.post("/api/sessions").json()["id"]
    b = api.post("/api/sessions").json()["id"]
    for sid in (a, b):
        api.post(f"/api/sessions/{sid}/playback", json={"playing": False})
    base = api.get(f"/api/sessions/{b}/params").json()
    r = api.patch(f"/api/sessions/{a}/params", json={"interaction": {"drag_stiffness": 17}})
    assert r.status_code == 200 and r.json()["interaction"]["drag_stiffness"] == 17
    assert api.get(f"/api/sessions/{b}/params").json() == base
    assert api.get("/api/params").json()["interaction"]["drag_stiffness"] == \
        base["interaction"]["drag_stiffness"]
    # a load plus steps moves only a's particle
    before_b = np.array(api.get(f"/api/sessions/{b}/state").json()["positions"])
    assert api.post(f"/api/sessions/{a}/forces",
                    json={"particle": 120, "force": [0, 0, 5]}).status_code == 200
    assert api.post(f"/api/sessions/{a}/step", json={"steps": 300}).json()["steps"] == 300
    assert api.get(f"/api/sessions/{b}/forces").json() == {"forces": []}
    time.sleep(0.1)
    pa = np.array(api.get(f"/api/sessions/{a}/state").json()["positions"])
    pb = np.array(api.get(f"/api/sessions/{b}/state").json()["positions"])
    ra = np.array(api.get(f"/api/sessions/{a}/state").json()["rest_positions"])
    assert np.linalg.norm(pa[120] - ra[120]) > 0.05
    assert np.allclose(pb, before_b)
    # a reset of b leaves a's load
    assert api.post(f"/api/sessions/{b}/reset").status_code == 200
    assert len(api.get(f"/api/sessions/{a}/forces").json()["forces"]) == 1
    assert api.get(f"/api/sessions/{a}/playback").json()["playing"] is False


def test_session_routes_are_in_the_openapi_schema(api):
    paths = api.get("/openapi.json").json()["paths"]
    assert "/api/sessions" in paths and "/api/ready" in paths
    assert "/api/sessions/{session_id}/state" in paths
    assert "/api/sessions/{session_id}/health" not in paths  # a server route, not a session's
    params = paths["/api/sessions/{session_id}/params"]["patch"]["parameters"]
    assert any(p["name"] == "session_id" and p["in"] == "path" for p in params)


def test_an_unused_private_session_sleeps_and_a_rest_call_wakes_it(monkeypatch):
    """Private mode: the default session (no tab shows it) and any session without a tab or
    REST use go dormant after DORMANT_S: no frames, so no CPU; the next call wakes them."""
    import tissue_app.runtime.sessions as sessions_module

    monkeypatch.setattr(sessions_module, "DORMANT_S", 0.3)
    m = SessionManager(build_simulation, "heart", mode="private", max_sessions=3,
                       idle_minutes=60)
    m.start()
    try:
        ctx = AppContext(loop=m.default.loop, settings=Settings(),
                         build_simulation=build_simulation, sessions=m)
        client = TestClient(create_api(ctx))
        sid = client.post("/api/sessions").json()["id"]
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and not all(e["dormant"] for e in m.list()):
            time.sleep(0.1)
        assert all(e["dormant"] and e["fps"] == 0.0 for e in m.list()), m.list()
        seq = m.default.loop.latest().seq
        time.sleep(0.5)
        assert m.default.loop.latest().seq == seq, "a dormant session advanced"
        health = client.get("/api/health").json()
        assert health["status"] == "ok" and m.default.loop.dormant  # a probe wakes nothing
        # a woken session stays awake for the checks below (a loaded machine may take longer
        # than 0.3 s between two requests, and it would doze off again)
        monkeypatch.setattr(sessions_module, "DORMANT_S", 60.0)
        t0 = client.get("/api/state").json()["time"]  # the default session is used: it wakes
        assert not m.default.loop.dormant and m.get(sid, touch=False).loop.dormant
        time.sleep(0.3)
        assert client.get("/api/state").json()["time"] > t0, "the woken session runs again"
        client.get(f"/api/sessions/{sid}/state")
        assert not m.get(sid, touch=False).loop.dormant
    finally:
        m.stop()


def test_a_worker_that_does_not_answer_is_a_503_not_a_crash(manager):
    """A ``--workers`` server whose picked worker process is gone: POST /api/sessions answers
    503 naming the worker (not a 500), GET /api/sessions lists the sessions of the processes
    that answer."""
    import socket

    from tissue_app.runtime.workers import Worker, WorkerPool

    with socket.socket() as s:  # a loopback port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    pool = WorkerPool(2, [], local_room=lambda: 0)
    gone = Worker(index=1, proc=None, url=f"http://127.0.0.1:{port}/", sessions=0,
                  max_sessions=3, alive=True)
    pool.workers = [gone]
    ctx = AppContext(loop=manager.default.loop,
                     settings=Settings(token=CLASS, admin_token=ADMIN),
                     build_simulation=build_simulation, sessions=manager, workers=pool)
    api = TestClient(create_api(ctx), headers={"Authorization": f"Bearer {ADMIN}"})
    r = api.post("/api/sessions")
    assert r.status_code == 503 and "worker 1" in r.json()["detail"], r.text
    assert r.headers["retry-after"] == "5"
    assert [e["id"] for e in api.get("/api/sessions").json()] == ["default"]


def test_private_max_sessions_counts_the_tabs_a_user_sees():
    """--max-sessions 2 in private mode: two sessions besides the hidden default one."""
    m = SessionManager(build_simulation, "heart", mode="private", max_sessions=2)
    m.start()
    try:
        a, b = m.create(owner="o1"), m.create(owner="o2")
        assert m.count() == 2 and a.id != b.id
        with pytest.raises(SessionLimitError):
            m.create(owner="o3")
    finally:
        m.stop()


def test_a_reload_on_a_full_server_gets_its_own_tissue_back():
    """A full server (--max-sessions 1): a reload of Alice's tab whose new connection comes
    before the old one closed shows Alice's tissue (before: "the class is full"); Bob's new
    tab is still refused."""
    m = SessionManager(build_simulation, "heart", mode="private", max_sessions=1)
    m.start()
    try:
        first = m.attach(object(), 1, owner="alice")
        again = m.attach(object(), 2, owner="alice")  # tab 1 not detached yet
        assert again.id == first.id and again.clients == {1, 2}
        with pytest.raises(SessionLimitError):
            m.attach(object(), 3, owner="bob")
        m.detach(1)  # the old tab closes: the tissue stays with the reloaded one
        assert m.get(first.id, touch=False).clients == {2}
    finally:
        m.stop()


def test_a_session_ended_while_its_tabs_view_is_built_leaves_the_tab_nowhere(manager):
    """The lecturer (or the owner) ends a session while a tab's view of it is being built:
    the view's first read fails at once with SimulationStopped (not after the 30 s call
    timeout, which held a stopping server past its SIGKILL), and the tab is counted on no
    session; a REST request to it is a 503 that says so, and a stopped manager makes none."""
    entry = manager.create()

    def show():
        manager.delete(entry.id, "ended by the lecturer")
        return entry.loop.call(lambda sim: sim.params())  # what a view's panel reads first

    t0 = time.perf_counter()
    with pytest.raises(SimulationStopped, match=f"{entry.id}`\\) is gone: ended by the lecturer"):
        manager.watch(entry, 7, show)
    assert time.perf_counter() - t0 < 5.0
    assert manager.for_client(7) is None and 7 not in entry.clients and not entry.views
    manager.stop()
    with pytest.raises(SimulationStopped, match="stopping"):
        manager.create()


def test_a_request_to_a_stopped_simulation_is_a_503_naming_it(manager, api):
    manager.default.loop.stop()
    r = api.get("/api/params")
    assert r.status_code == 503 and "has stopped" in r.json()["detail"], r.text


def test_a_burst_from_one_address_gets_no_more_than_its_sessions_per_client():
    """Eight tabs of one address asking at once, each session slow to build: the ones still
    being built count against the address's limit (before, every request passed the check
    before any was built, and all eight got a session)."""
    import threading

    from tissue_app.runtime.sessions import ClientLimitError

    def slow(spec):
        time.sleep(0.3)
        return build_simulation(spec)

    m = SessionManager(slow, "heart", mode="private", max_sessions=10, idle_minutes=60,
                       sessions_per_client=3)
    m.start()
    made, refused = [], []
    go = threading.Barrier(8)

    def ask():
        go.wait()
        try:
            made.append(m.create(origin="tab", client="10.0.0.7"))
        except ClientLimitError as exc:
            refused.append(str(exc))

    try:
        threads = [threading.Thread(target=ask) for _ in range(8)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(30)
        assert len(made) == 3 and len(refused) == 5, (len(made), refused)
        assert all("10.0.0.7" in r and "--sessions-per-client 3" in r for r in refused)
        assert m.create(origin="tab", client="10.0.0.8") is not None  # another address
        m.delete(made[0].id)
        assert m.create(origin="tab", client="10.0.0.7") is not None  # room again
    finally:
        m.stop()
