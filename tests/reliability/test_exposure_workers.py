"""Worker forwarding of a ``--workers 3`` private-mode server (two real child processes) on
127.0.0.1, one regression test per break an attacker with the class token found:

- 16 sockets that sent the headers of a worker session's ``POST .../step`` and never its
  body held every forwarding slot: every call to every worker session got 429;
- ``/api/sessions/w1-x/../../params`` (and ``..%2F``, ...) reached a child's own routes
  with the pool's token (its default session, its docs, its calibration queue);
- control characters in the id (``%0d%0a``, ``%00``, ...) were a 500;
- a SIGSTOPped child held the first call 60 s, then its live sessions answered 404;
- a child's stderr was thrown away;
- the child is picked by the id's ``wK-``: a call must reach child K, not another.

Raw sockets where a client library would normalise the path; only 127.0.0.1.
"""

from __future__ import annotations

import io
import json
import logging
import os
import signal
import socket
import time

import httpx
import pytest
from servers import still_heart
from timing import limit

import tissue_app.runtime.workers as workers_module
import tissue_app.web.forwarding as forwarding_module
from tissue_app.server import TissueServer
from tissue_tools.load import free_port

TOKEN = "class-" + "c" * 26
ADMIN = "admin-" + "a" * 26
STUDENT = {"Authorization": f"Bearer {TOKEN}"}
LECTURER = {"Authorization": f"Bearer {ADMIN}"}
#: a call to a stopped worker is answered within this, plus the machine's slack (a few
#: seconds, not the step's budget)
ANSWER_S = 8.0


@pytest.fixture(scope="module")
def pooled(tmp_path_factory):
    """A private-mode server with two worker processes and a lecturer's session on each."""
    scene = still_heart(tmp_path_factory.mktemp("scene"))  # still: cheap sessions
    srv = TissueServer(str(scene), port=free_port(), mode="private", max_sessions=4,
                       token=TOKEN, admin_token=ADMIN, workers=3).start()
    try:
        srv.test_sessions = _one_session_per_child(srv)
        yield srv
    finally:
        srv.stop()


def _http(srv, headers=LECTURER) -> httpx.Client:
    return httpx.Client(base_url=srv.api_url, headers=headers, timeout=limit(30))


def _one_session_per_child(srv) -> dict[int, str]:
    """{K: id} of a session on child 1 and on child 2 (made as the lecturer; each POST goes
    where there is most room, so a few may land on the main process)."""
    found: dict[int, str] = {}
    with _http(srv) as http:
        for _ in range(12):
            r = http.post("/api/sessions")
            if r.status_code == 201:
                sid = r.json()["id"]
                k = workers_module.worker_of(sid)
                found.setdefault(k, sid)
            if 1 in found and 2 in found:
                return found
            time.sleep(0.6)  # the status thread's counts catch up (a poll is 0.5 s)
    raise AssertionError(f"no session on both children: {found}")


def _child_ids(srv, k: int) -> set[str]:
    """The session ids child K itself lists (asked directly, as the pool does)."""
    w = srv.pool.worker(k)
    r = httpx.get(w.url + "api/sessions", headers=srv.pool.headers("admin"), timeout=10)
    assert r.status_code == 200, r.text
    return {e["id"] for e in r.json()}


def _raw(srv, method: str, target: str, headers=LECTURER, body: bytes = b"") -> tuple[int, bytes]:
    """One HTTP/1.1 request with ``target`` sent byte for byte; (status, body)."""
    port = int(srv.api_url.rstrip("/").rsplit(":", 1)[1])
    head = [f"{method} {target} HTTP/1.1", f"Host: 127.0.0.1:{port}", "Connection: close",
            *(f"{k}: {v}" for k, v in headers.items())]
    if body or method in ("POST", "PATCH"):
        head += ["Content-Type: application/json", f"Content-Length: {len(body)}"]
    with socket.create_connection(("127.0.0.1", port), timeout=limit(20)) as s:
        s.sendall(("\r\n".join(head) + "\r\n\r\n").encode("latin-1") + body)
        data = b""
        while chunk := s.recv(65536):
            data += chunk
    status = int(data.split(b" ", 2)[1])
    return status, data.split(b"\r\n\r\n", 1)[1]


def test_each_worker_session_is_answered_by_its_own_child(pooled):
    """Two children: a call on a w1- session reaches child 1, on a w2- session child 2 (a
    forwarder that ignored K would send both to one child, which does not know the other's)."""
    s1, s2 = pooled.test_sessions[1], pooled.test_sessions[2]
    assert s1 in _child_ids(pooled, 1) and s1 not in _child_ids(pooled, 2)
    assert s2 in _child_ids(pooled, 2) and s2 not in _child_ids(pooled, 1)
    assert pooled.pool.worker(1).proc.pid != pooled.pool.worker(2).proc.pid
    with _http(pooled) as http:
        for sid in (s1, s2):
            assert http.get(f"/api/sessions/{sid}/state").status_code == 200, sid
        r = http.patch(f"/api/sessions/{s2}/params", json={"interaction": {"drag_stiffness": 17}})
        assert r.status_code == 200, r.text
        assert http.get(f"/api/sessions/{s1}/params").json()["interaction"]["drag_stiffness"] \
            != 17
    w2 = pooled.pool.worker(2)
    direct = httpx.get(f"{w2.url}api/sessions/{s2}/params", headers=pooled.pool.headers("admin"),
                       timeout=10).json()
    assert direct["interaction"]["drag_stiffness"] == 17  # child 2 itself holds the change


def test_the_callers_role_and_session_key_go_along(pooled):
    """A student's session on a child: its key opens it through the front, no key or another
    length of key does not (404), the lecturer's token does (the children's admin token)."""
    with _http(pooled, STUDENT) as student, _http(pooled) as lecturer:
        made = []
        for _ in range(4):  # a student's burst; each goes where there is most room
            r = student.post("/api/sessions")
            assert r.status_code == 201, r.text
            made.append(r.json())
            if workers_module.worker_of(made[-1]["id"]):
                break
            time.sleep(0.6)  # the status thread's counts catch up
        for m in made[:-1]:
            lecturer.delete(f"/api/sessions/{m['id']}")
        sid, key = made[-1]["id"], made[-1]["key"]
        assert workers_module.worker_of(sid), f"no student session landed on a child: {made}"
        url = f"/api/sessions/{sid}/state"
        assert student.get(url, headers={"X-Session-Key": key}).status_code == 200
        assert student.get(url).status_code == 404
        assert student.get(url, headers={"X-Session-Key": key + "x" * 129}).status_code == 404
        assert lecturer.get(url).status_code == 200
        assert student.delete(f"/api/sessions/{sid}", headers={"X-Session-Key": key}
                              ).status_code == 204
        assert lecturer.get(url).status_code == 404


def test_bodies_that_never_come_hold_no_forwarding_slot(pooled):
    """More sockets than forwarding slots send the headers of ``POST .../step`` with
    ``Content-Length: 1000`` and no body: every other call to a worker session still answers
    at once, and each silent socket gets 408 after the body deadline."""
    from tissue_app.web.api.limits import BODY_TIMEOUT_S

    s1, s2 = pooled.test_sessions[1], pooled.test_sessions[2]
    port = int(pooled.api_url.rstrip("/").rsplit(":", 1)[1])
    silent = []
    try:
        for _ in range(forwarding_module.MAX_FORWARDS + 4):
            s = socket.create_connection(("127.0.0.1", port), timeout=limit(30))
            s.sendall((f"POST /api/sessions/{s1}/step HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n"
                       f"Authorization: Bearer {ADMIN}\r\nContent-Type: application/json\r\n"
                       "Content-Length: 1000\r\n\r\n").encode())
            silent.append(s)
        time.sleep(0.5)  # every one of them is waiting for its body now
        t0 = time.perf_counter()
        with _http(pooled) as http:
            for sid in (s1, s2, s1, s2):
                r = http.get(f"/api/sessions/{sid}/state")
                assert r.status_code == 200, r.text
        assert time.perf_counter() - t0 < limit(4.0)
        for s in silent:
            s.settimeout(limit(BODY_TIMEOUT_S + 10))
            assert s.recv(200).split(b"\r\n", 1)[0].split(b" ")[1] == b"408"
    finally:
        for s in silent:
            s.close()


@pytest.mark.parametrize("target", [
    "/api/sessions/w1-x/../../params",
    "/api/sessions/w1-x/..%2F..%2Fparams",
    "/api/sessions/w1-x%2F..%2F..%2Fparams",
    "/api/sessions/w1-x/%2e%2e/%2e%2e/docs",
    "/api/sessions/{s1}/../../params",
    "/api/sessions/{s1}/../../../docs",
    "/api/sessions/{s1}/..%2F..%2F..%2Fopenapi.json",
    "/api/sessions/{s1}/state/../../../params",
    "/api/sessions/{s1}/docs",
    "/api/sessions/{s1}/calibrate",
    "/api/sessions/{s1}/sessions",
    "/api/sessions/{s1}/state/extra",
    "/api/sessions/{s1}/",
    "/api/sessions/w1-default/state",
    "/api/sessions/w01-{hex}/state",
    "/api/sessions/W1-{hex}/state",
    "/api/sessions/w1-{hex}0/state",
    "/api/sessions/w1-{hex}%0d%0aX-Evil:%201/state",
    "/api/sessions/w1-{hex}%00/state",
    "/api/sessions/w1-{hex}%09/state",
    "/api/sessions/w1-{hex}%7f/state",
    "/api/sessions/w1-{hex}%20/state",
    "/api/sessions/%0d%0a/state",
    "/api/sessions/w1-{hex}/state%00",
    "/api/sessions/w1-{hex}/state%0d%0a",
])
def test_only_a_worker_sessions_own_routes_are_forwarded(pooled, target):
    """Anything but a session id and one of its route names is a 404 of the front's own (the
    attacker reached a child's /api/params, /docs and calibration queue this way; control
    characters were a 500)."""
    s1 = pooled.test_sessions[1]
    target = target.format(s1=s1, hex=s1[3:])
    for method in ("GET", "POST"):
        status, body = _raw(pooled, method, target, headers=STUDENT)
        assert status == 404, (method, target, status, body[:200])
        detail = json.loads(body)["detail"]  # the front's own answer, not a child's page
        assert detail.startswith(("no session", "no route")), detail


def test_a_worker_sessions_routes_still_work(pooled):
    s1 = pooled.test_sessions[1]
    with _http(pooled) as http:
        assert http.post(f"/api/sessions/{s1}/step", json={"steps": 3}).json()["steps"] == 3
        r = http.get(f"/api/sessions/{s1}/mesh", params={"format": "ply"})
        assert r.status_code == 200 and r.headers["content-disposition"].endswith('.ply"')
        assert http.post(f"/api/sessions/{s1}/forces", json={"particle": 5, "force": [0, 0, 1]}
                         ).json()["forces"]
        assert http.delete(f"/api/sessions/{s1}/forces").json()["forces"] == []
        r = http.get(f"/api/sessions/{s1}")
        assert r.status_code == 405 and r.headers["allow"] == "DELETE"
        assert http.post(f"/api/sessions/{s1}/playback", json={"speed": 2.0}).status_code == 200


def test_a_stopped_worker_is_a_503_with_retry_after_and_its_sessions_come_back(pooled):
    """SIGSTOP child 1 (the test started it, through the server): its session answers 503
    naming the worker within the forward timeout (not after 60 s, not 404), child 2's
    sessions answer as before, and after SIGCONT the same session answers 200 again."""
    s1, s2 = pooled.test_sessions[1], pooled.test_sessions[2]
    pid = pooled.pool.worker(1).proc.pid
    with _http(pooled) as http:
        http.timeout = httpx.Timeout(limit(ANSWER_S + 5))
        assert http.get(f"/api/sessions/{s1}/state").status_code == 200
        os.kill(pid, signal.SIGSTOP)
        try:
            t0 = time.perf_counter()
            r = http.get(f"/api/sessions/{s1}/state")
            first = time.perf_counter() - t0
            assert r.status_code == 503 and "worker 1" in r.json()["detail"], r.text
            assert int(r.headers["retry-after"]) >= 1
            assert first < ANSWER_S + limit(2.0), first  # the timeout is wall time
            assert http.get(f"/api/sessions/{s2}/state").status_code == 200
            end = time.perf_counter() + limit(5.0)  # the status thread sees it too
            while pooled.pool.worker(1).alive and time.perf_counter() < end:
                time.sleep(0.1)
            for _ in range(3):
                r = http.get(f"/api/sessions/{s1}/params")
                assert r.status_code == 503 and "worker 1" in r.json()["detail"], r.text
        finally:
            os.kill(pid, signal.SIGCONT)
        end = time.perf_counter() + limit(15)
        while (code := http.get(f"/api/sessions/{s1}/state").status_code) != 200 and \
                time.perf_counter() < end:
            time.sleep(0.2)
        assert code == 200  # the session was never gone


def test_worker_stderr_reaches_the_servers_log(pooled, caplog):
    caplog.set_level(logging.INFO, logger="tissue.workers")
    with _http(pooled) as http:
        made = []
        for _ in range(8):
            r = http.post("/api/sessions")
            if r.status_code == 201:
                made.append(r.json()["id"])
                if workers_module.worker_of(made[-1]):
                    break
            time.sleep(0.6)
        sid = next(i for i in made if workers_module.worker_of(i))
        k = workers_module.worker_of(sid)
        end = time.perf_counter() + limit(10)
        want = f"worker {k}: INFO tissue.sessions: session {sid} created"
        while not any(want in r.getMessage() for r in caplog.records) and \
                time.perf_counter() < end:
            time.sleep(0.1)
        assert any(want in r.getMessage() and r.levelno == logging.INFO
                   for r in caplog.records), [r.getMessage() for r in caplog.records][-20:]
        for i in made:
            http.delete(f"/api/sessions/{i}")


def test_a_childs_log_lines_keep_their_level_and_a_bound():
    records = []

    class Keep(logging.Handler):
        def emit(self, record):
            records.append(record)

    logger = logging.getLogger("tissue.test-pipe-log")
    logger.addHandler(Keep())
    logger.propagate = False
    logger.setLevel(logging.DEBUG)
    text = ("WARNING tissue.x: slow\nTraceback (most recent call last):\n  File x\n"
            + "E" * 50_000 + "\nERROR tissue.y: broke\nINFO tissue.z: fine\n")
    workers_module.pipe_log(io.StringIO(text), "worker 7: ", logger, max_line=100)
    got = [(r.levelno, r.getMessage()) for r in records]
    assert got[0] == (logging.WARNING, "worker 7: WARNING tissue.x: slow")
    assert got[1][0] == got[2][0] == logging.ERROR  # a traceback and its lines
    assert got[3][0] == logging.ERROR and len(got[3][1]) < 150 and "cut" in got[3][1]
    assert got[4] == (logging.ERROR, "worker 7: ERROR tissue.y: broke")
    assert got[5] == (logging.INFO, "worker 7: INFO tissue.z: fine") and len(got) == 6
