"""A worker process killed with SIGKILL gives its sessions back: a real ``tissue serve --mode
private --workers 2`` on 127.0.0.1, its child ``w1`` killed while it holds a student's REST
session and a browser's tab session.

Within 10 s (on a quiet machine; scaled by :func:`timing.limit` on a slower or busier one)
the restarted child answers the same session id with the same parameters and loads to the
holder of its ``X-Session-Key`` (and, for the tab's, to the browser's owner cookie); a wrong
key of the same length, another browser's cookie and no credential at all still get 404;
while it restarts the session answers 503 with Retry-After, never 404 (a client that reads
404 as "gone" would drop its tissue); the main process's session is untouched; and the
tab that reconnects with its cookie shows its own tissue with its parameters.
"""

from __future__ import annotations

import asyncio
import os
import signal
import time

import httpx
import psutil
import pytest
from servers import still_heart
from timing import limit, until

from tissue_tools.capacity import TabClient
from tissue_tools.load import ServerProcess
from tissue_tools.viser_client import decode_frame

TOKEN = "restore-" + "c" * 24
ADMIN = "restore-admin-" + "a" * 18
STUDENT = {"Authorization": f"Bearer {TOKEN}"}
LECTURER = {"Authorization": f"Bearer {ADMIN}"}
#: the product's promise: a killed worker's sessions answer again within this (s, quiet machine)
RESTORE_S = 10.0
#: structural k values no scene starts with (force/mm; the slider's step is 0.5)
K_WORKER, K_MAIN, K_TAB = 137.5, 61.5, 151.5
LOAD = {"particle": 5, "force": [0.0, 0.0, 3.25]}


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    scene = still_heart(tmp_path_factory.mktemp("scene"))  # still: cheap sessions
    srv = ServerProcess(str(scene), extra_args=["--mode", "private", "--workers", "2",
                                                "--max-sessions", "3", "--token", TOKEN,
                                                "--admin-token", ADMIN])
    srv.start()
    http = httpx.Client(base_url=srv.viewer_url, headers=LECTURER, timeout=limit(30))
    assert asyncio.run(until(lambda: http.get("/api/ready").json()["max_sessions"] == 6, 60))
    yield srv
    assert srv.stop() == 0


def _worker1(srv) -> psutil.Process:
    """Child w1 of the server (its ids carry ``w1-``: ``--session-prefix w1-``)."""
    (p,) = [p for p in psutil.Process(srv.pid).children() if "w1-" in p.cmdline()]
    return p


def _kill_and_wait(srv, pid: int, get, done) -> tuple[float, list[int]]:
    """SIGKILL ``pid``, then ``get()`` every 50 ms until ``done(response)``; (seconds from the
    kill to that answer, the statuses seen meanwhile). Fails past ``limit(RESTORE_S)``."""
    deadline = limit(RESTORE_S)
    t0 = time.monotonic()
    os.kill(pid, signal.SIGKILL)
    seen: list[int] = []
    while time.monotonic() - t0 < deadline:
        r = get()
        seen.append(r.status_code)
        if done(r):
            took = time.monotonic() - t0
            print(f"killed worker pid {pid}: restored after {took:.2f} s "
                  f"(limit {deadline:.1f} s)")
            return took, seen
        time.sleep(0.05)
    raise AssertionError(f"not restored within {deadline:.1f} s; statuses {sorted(set(seen))}, "
                         f"last {r.status_code} {r.text[:200]}; log: {srv.log()[-3000:]}")


def _wrong(key: str) -> str:
    """Another key of the same length (its first character changed)."""
    return ("A" if key[0] != "A" else "B") + key[1:]


def test_a_killed_workers_rest_session_comes_back_with_its_parameters_and_owner(server):
    http = httpx.Client(base_url=server.viewer_url, headers=STUDENT, timeout=limit(30))
    made: dict[int, dict] = {}
    for _ in range(4):  # each goes where there is most room: the main process, then w1
        r = http.post("/api/sessions")
        assert r.status_code == 201, r.text
        made.setdefault(1 if r.json()["id"].startswith("w1-") else 0, r.json())
        if len(made) == 2:
            break
        time.sleep(0.6)  # the status thread's counts catch up (a poll is 0.5 s)
    assert set(made) == {0, 1}, made
    mine, main = made[1], made[0]
    key = {"X-Session-Key": mine["key"]}
    base = f"/api/sessions/{mine['id']}"
    r = http.patch(f"{base}/params", headers=key, json={"physics": {"structural": {"k": K_WORKER}}})
    assert r.status_code == 200, r.text
    assert http.post(f"{base}/forces", headers=key, json=LOAD).status_code == 200
    mkey = {"X-Session-Key": main["key"]}
    assert http.patch(f"/api/sessions/{main['id']}/params", headers=mkey,
                      json={"physics": {"structural": {"k": K_MAIN}}}).status_code == 200
    main_before = http.get(f"/api/sessions/{main['id']}/state", headers=mkey).json()["time"]
    old = _worker1(server)

    took, seen = _kill_and_wait(
        server, old.pid, lambda: http.get(f"{base}/params", headers=key),
        lambda r: r.status_code == 200)
    assert took <= limit(RESTORE_S)
    assert 404 not in seen, seen  # restarting: 503 with Retry-After, not "gone"
    assert _worker1(server).pid != old.pid
    params = http.get(f"{base}/params", headers=key).json()
    assert params["physics"]["structural"]["k"] == K_WORKER
    forces = http.get(f"{base}/forces", headers=key).json()["forces"]
    assert forces == [LOAD], forces
    # ownership came back as it was: the key opens it, nothing else does
    assert http.get(f"{base}/params", headers={"X-Session-Key": _wrong(mine["key"])}
                    ).status_code == 404
    assert http.get(f"{base}/params").status_code == 404
    listed = http.get("/api/sessions", headers=key).json()
    assert mine["id"] in [e["id"] for e in listed]
    # the main process's session was never touched: same parameters, its clock ran on
    r = http.get(f"/api/sessions/{main['id']}/params", headers=mkey)
    assert r.status_code == 200 and r.json()["physics"]["structural"]["k"] == K_MAIN
    assert http.get(f"/api/sessions/{main['id']}/state", headers=mkey).json()["time"] >= \
        main_before
    log = server.log()
    assert f"session {mine['id']} restored" in log and "restart from rest" in log, log[-3000:]
    for sess in (mine, main):  # leave room for the next test
        assert http.delete(f"/api/sessions/{sess['id']}",
                           headers={"X-Session-Key": sess["key"]}).status_code == 204


class _GuiTab(TabClient):
    """A tab that also keeps every (label, value) its GUI controls were sent."""

    def __init__(self, url: str, name: str = "tab") -> None:
        super().__init__(url, name=name)
        self.labels: dict[str, str] = {}  # control uuid -> label
        self.values: list[tuple[str, object]] = []

    def _inspect(self, raw: bytes) -> None:
        super()._inspect(raw)
        try:
            msgs, _ = decode_frame(raw)
        except Exception:  # noqa: BLE001 - counted by the base class
            return
        for m in msgs:
            typ, uid = str(m.get("type", "")), m.get("uuid")
            if typ.startswith("Gui") and "value" in m:  # a control, with its first value
                self.labels[uid] = str((m.get("props") or {}).get("label", ""))
                self.values.append((self.labels[uid], m["value"]))
            elif typ == "GuiUpdateMessage" and "value" in (m.get("updates") or {}):
                self.values.append((self.labels.get(uid, ""), m["updates"]["value"]))


def _browser(srv) -> str:
    """A browser's Cookie header: the login cookie and a signed owner cookie of its own."""
    r = httpx.get(srv.viewer_url, params={"token": TOKEN}, follow_redirects=False)
    assert r.status_code == 303, r.text
    return "; ".join(f"{k}={v}" for k, v in r.cookies.items())


def test_a_tab_reconnects_to_its_tissue_with_its_parameters_after_its_worker_is_killed(server):
    lecturer = httpx.Client(base_url=server.viewer_url, headers=LECTURER, timeout=limit(30))
    for s in lecturer.get("/api/sessions").json():  # nothing left over on either process
        if s["id"] != "default":
            lecturer.delete(f"/api/sessions/{s['id']}")
    assert asyncio.run(until(lambda: lecturer.get("/api/ready").json()["sessions"] == 0, 10))
    time.sleep(0.6)  # the pool's own counts follow its next status read
    filler = lecturer.post("/api/sessions").json()["id"]  # the main process: w1 has more room
    assert "-" not in filler, filler
    cookie = _browser(server)
    browser = httpx.Client(base_url=server.viewer_url, headers={"Cookie": cookie},
                           timeout=limit(30))

    async def run():
        tab = _GuiTab(server.viewer_url, name="before")
        await tab.connect(headers={"Cookie": cookie})
        assert await until(lambda: tab.session_id is not None, 30), tab.types
        sid = tab.session_id
        assert sid.startswith("w1-"), sid
        # the owner cookie alone (no key) drives the tab's session over the real socket
        r = browser.patch(f"/api/sessions/{sid}/params",
                          json={"physics": {"structural": {"k": K_TAB}}})
        assert r.status_code == 200, r.text
        old = _worker1(server)
        took, seen = await asyncio.to_thread(
            _kill_and_wait, server, old.pid, lambda: browser.get(f"/api/sessions/{sid}/params"),
            lambda r: r.status_code == 200)
        assert 404 not in seen, seen
        assert await until(lambda: tab.closed_by_server, 10)  # its worker's socket is gone
        await tab.close()
        back = _GuiTab(server.viewer_url, name="after")  # the browser's tab reconnects
        await back.connect(headers={"Cookie": cookie})
        assert await until(lambda: back.session_id is not None and back.vertices is not None
                           or back.full_notice, 30), back.types
        assert back.session_id == sid and not back.full_notice
        assert await until(lambda: ("k (force/mm)", K_TAB) in back.values, 20), \
            ("the reconnected tab's panel shows the patched k", back.values)
        await back.close()
        return sid, took

    sid, took = asyncio.run(run())
    assert took <= limit(RESTORE_S)
    assert browser.get(f"/api/sessions/{sid}/params").json()["physics"]["structural"]["k"] \
        == K_TAB
    stranger = httpx.Client(base_url=server.viewer_url, headers={"Cookie": _browser(server)},
                            timeout=limit(30))
    assert stranger.get(f"/api/sessions/{sid}/params").status_code == 404
    lecturer.delete(f"/api/sessions/{filler}")
    lecturer.delete(f"/api/sessions/{sid}")
