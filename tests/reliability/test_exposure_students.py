"""A class of students who all hold the class token, against a real private-mode server on
127.0.0.1 (``tissue serve --mode private --token T --admin-token A``): no student can list,
read, change or end another's tissue; the lecturer can; creation is bounded per address;
a tab whose tissue the lecturer ends is told so and can start a new one.

On the main branch before sessions had owners, every one of these failed: the class token
alone listed every id (``GET /api/sessions``, ``/api/health``) and opened every session.
"""

from __future__ import annotations

import asyncio

import httpx
import pytest
from servers import still_heart
from tabs import RecordingTab
from timing import until

from tissue_app.server import TissueServer
from tissue_app.web.gateway import COOKIE_NAME, OWNER_COOKIE
from tissue_tools.load import free_port
from tissue_tools.viser_client import encode_client_message

TOKEN = "class-" + "c" * 26
ADMIN = "admin-" + "a" * 26
STUDENT = {"Authorization": f"Bearer {TOKEN}"}
LECTURER = {"Authorization": f"Bearer {ADMIN}"}


@pytest.fixture(scope="module")
def srv(tmp_path_factory):
    scene = still_heart(tmp_path_factory.mktemp("scene"))  # still: cheap tabs
    s = TissueServer(str(scene), port=free_port(), mode="private", max_sessions=8,
                     token=TOKEN, admin_token=ADMIN, sessions_per_client=3).start()
    try:
        yield s
    finally:
        s.stop()


@pytest.fixture
def server(srv):
    yield srv
    for e in srv.sessions.list():  # a clean class for the next test
        if e["id"] != "default":
            srv.sessions.delete(e["id"])


def _client(srv, source: str = "127.0.0.1", headers=STUDENT) -> httpx.Client:
    return httpx.Client(base_url=srv.api_url, headers=headers, timeout=30,
                        transport=httpx.HTTPTransport(local_address=source))


def test_a_student_cannot_see_or_touch_another_students_session(server):
    with _client(server) as alice, _client(server, "127.0.0.2") as bob, \
            _client(server, "127.0.0.3", LECTURER) as lecturer:
        made = alice.post("/api/sessions")
        assert made.status_code == 201, made.text
        sid, key = made.json()["id"], made.json()["key"]
        mine = {"X-Session-Key": key}
        wrong = {"X-Session-Key": key[:-1] + ("A" if key[-1] != "A" else "B")}  # same length
        # the owner, by key
        assert alice.get(f"/api/sessions/{sid}/state", headers=mine).status_code == 200
        assert alice.patch(f"/api/sessions/{sid}/params", headers=mine,
                           json={"physics": {"global_damping": 0.5}}).status_code == 200
        # anyone else with the class token: as if it did not exist
        assert [e["id"] for e in bob.get("/api/sessions").json()] == []
        assert bob.get("/api/health").json()["session_load"] == []
        for headers in ({}, wrong):
            for method, route, body in (("GET", "state", None), ("GET", "params", None),
                                        ("PATCH", "params", {"physics": {"global_damping": 0.9}}),
                                        ("POST", "forces", {"particle": 1, "force": [0, 0, 1]}),
                                        ("POST", "reset", None), ("POST", "step", {"steps": 1}),
                                        ("POST", "scene", {"name": "heart"}),
                                        ("GET", "mesh", None)):
                r = bob.request(method, f"/api/sessions/{sid}/{route}", json=body,
                                headers=headers)
                assert r.status_code == 404, (method, route, headers, r.status_code, r.text)
            assert bob.delete(f"/api/sessions/{sid}", headers=headers).status_code == 404
        # nothing Bob tried changed Alice's tissue
        params = alice.get(f"/api/sessions/{sid}/params", headers=mine).json()
        assert params["physics"]["global_damping"] == 0.5
        assert alice.get(f"/api/sessions/{sid}/forces", headers=mine).json() == {"forces": []}
        # the class token alone opens the lecturer's default session neither
        assert bob.get("/api/state").status_code == 403
        assert "POST /api/sessions" in bob.get("/api/params").json()["detail"]
        # the lecturer sees, reads and ends every session
        assert sid in {e["id"] for e in lecturer.get("/api/sessions").json()}
        assert sid in {e["id"] for e in lecturer.get("/api/health").json()["session_load"]}
        assert lecturer.get(f"/api/sessions/{sid}/params").status_code == 200
        assert lecturer.get("/api/state").status_code == 200
        assert lecturer.delete(f"/api/sessions/{sid}").status_code == 204
        assert alice.get(f"/api/sessions/{sid}/state", headers=mine).status_code == 404


def test_session_creation_is_bounded_per_address(server):
    with _client(server, "127.0.0.4") as flood, _client(server, "127.0.0.5") as other:
        answers = [flood.post("/api/sessions") for _ in range(6)]
        codes = [r.status_code for r in answers]
        assert codes[:3] == [201] * 3, codes  # --sessions-per-client 3
        assert set(codes[3:]) == {429}, codes
        assert "--sessions-per-client 3" in answers[3].json()["detail"]  # the live count
        assert "one more every" in answers[-1].json()["detail"]  # then the rate
        assert other.post("/api/sessions").status_code == 201  # another address is not held


def test_creation_rate_is_bounded_even_when_sessions_are_ended(server):
    from tissue_app.web.api.sessions import CREATE_BURST

    with _client(server, "127.0.0.6") as churn:
        codes = []
        for _ in range(CREATE_BURST + 2):
            r = churn.post("/api/sessions")
            codes.append(r.status_code)
            if r.status_code == 201:
                churn.delete(f"/api/sessions/{r.json()['id']}",
                             headers={"X-Session-Key": r.json()["key"]})
        assert codes[:CREATE_BURST] == [201] * CREATE_BURST and codes[-1] == 429, codes


def _browser(srv, source: str) -> httpx.Client:
    """A browser that logged in: the login cookie and its own owner cookie."""
    h = _client(srv, source, headers={})
    r = h.get(f"/?token={TOKEN}")
    assert r.status_code == 303 and OWNER_COOKIE in h.cookies
    return h



def test_a_tab_belongs_to_its_browser_and_is_told_when_the_lecturer_ends_it(server):
    from viser import _messages as vm

    alice, bob = _browser(server, "127.0.0.7"), _browser(server, "127.0.0.8")
    cookie = "; ".join(f"{k}={v}" for k, v in alice.cookies.items())

    async def run():
        tab = RecordingTab(server.viewer_url)
        await tab.connect(headers={"Cookie": cookie})
        assert await until(lambda: tab.session_id is not None, 30), "no session label"
        sid = tab.session_id
        # the browser whose tab made it may use it over REST (its cookies); others may not
        got = await asyncio.to_thread(alice.get, f"/api/sessions/{sid}/state")
        assert got.status_code == 200
        assert (await asyncio.to_thread(bob.get, f"/api/sessions/{sid}/state")).status_code \
            == 404
        listed = await asyncio.to_thread(alice.get, "/api/sessions")
        assert [e["id"] for e in listed.json()] == [sid]
        # Alice's owner id with a made-up signature is nobody's
        forged = {"Cookie": f"{COOKIE_NAME}={bob.cookies[COOKIE_NAME]}; {OWNER_COOKIE}="
                            f"{alice.cookies[OWNER_COOKIE].split('.')[0]}.{'0' * 32}"}
        r = await asyncio.to_thread(httpx.get, f"{server.api_url}api/sessions/{sid}/state",
                                    headers=forged)
        assert r.status_code == 404, r.text
        # the lecturer ends it: the tab is told, and offered a new one
        with _client(server, "127.0.0.3", LECTURER) as lecturer:
            assert (await asyncio.to_thread(lecturer.delete, f"/api/sessions/{sid}")
                    ).status_code == 204
        assert await until(lambda: any("ended by the lecturer" in t for t in tab.texts), 20), \
            tab.texts[-5:]
        assert await until(lambda: "Start a new tissue" in tab.buttons, 10), tab.buttons
        tab.session_id = None
        await tab.send(encode_client_message(vm.GuiUpdateMessage(
            tab.buttons["Start a new tissue"], {"value": True})))
        assert await until(lambda: tab.session_id not in (None, sid), 30), tab.texts[-5:]
        new = tab.session_id
        await tab.close()
        return new

    new = asyncio.run(run())
    entry = server.sessions.get(new, touch=False)
    assert entry is not None and entry.origin == "tab"
    assert entry.owner == alice.cookies[OWNER_COOKIE].split(".")[0]  # still Alice's browser
    alice.close()
    bob.close()
