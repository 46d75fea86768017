"""Class mode against a real ``tissue serve --mode class --token T --admin-token A`` process on
127.0.0.1 (REST with httpx, tabs over viser's websocket protocol, no rendering): student tabs
watch the lecturer's one session (no session of their own, their drags and slider messages
change nothing), "Take my own tissue" gives a tab a copy of the lecturer's tissue, the
lecturer pushes and resets, a student token gets 403 and a wrong one 401, and every bound is
hit. Browsers: tests/browser/test_class_browser.py."""

from __future__ import annotations

import asyncio
import os
import subprocess
import sys
import time

import httpx
import numpy as np
import pytest
from servers import still_heart
from tabs import RecordingTab
from timing import poll, until

from tissue_app.runtime.classroom import MAX_ROWS, MAX_WATCHERS, TABLE_EVERY_S
from tissue_app.web.api.limits import MAX_BODY_BYTES
from tissue_app.web.gateway import OWNER_COOKIE
from tissue_tools.load import ServerProcess, free_port
from tissue_tools.viser_client import encode_client_message

TOKEN = "class-" + "c" * 26
ADMIN = "admin-" + "a" * 26
WRONG = "class-" + "x" * 26  # the class token's length
STUDENT = {"Authorization": f"Bearer {TOKEN}"}
LECTURER = {"Authorization": f"Bearer {ADMIN}"}
MAX_SESSIONS = 3
FORK = "Take my own tissue"
K = "k (force/mm)"  # the families' k sliders' label (structural's first in the panel)


@pytest.fixture(scope="module")
def srv(tmp_path_factory):
    scene = still_heart(tmp_path_factory.mktemp("scene"))  # still: cheap tabs
    s = ServerProcess(str(scene), extra_args=[
        "--mode", "class", "--token", TOKEN, "--admin-token", ADMIN,
        "--max-sessions", str(MAX_SESSIONS), "--sessions-per-client", "8",
        "--data-dir", str(scene.parent)]).start()
    try:
        yield s
    finally:
        assert s.stop() == 0
        assert "Traceback" not in s.log(), s.log()[-3000:]


def _http(srv, headers=LECTURER, source="127.0.0.1") -> httpx.Client:
    return httpx.Client(base_url=srv.api_url, headers=headers, timeout=60,
                        transport=httpx.HTTPTransport(local_address=source))


@pytest.fixture
def server(srv):
    """The module's server with no student session left by the test before, and the
    lecturer's tissue back at the scene's parameters and at rest."""
    yield srv
    with _http(srv) as lecturer:
        for e in lecturer.get("/api/sessions").json():
            if e["id"] != "default":
                lecturer.delete(f"/api/sessions/{e['id']}")
        if lecturer.get("/api/class").json()["lecturer"]["scene"] != "heart-still":
            assert lecturer.post("/api/class/push", json={"scene": "heart-still.toml"}
                                 ).status_code == 200
        lecturer.delete("/api/forces")
        lecturer.patch("/api/params", json={"physics": {"shear": {"k": 20.0},
                                                        "structural": {"k": 40.0}}})
        lecturer.post("/api/reset")


class ClassTab(RecordingTab):
    """A recording tab that can press a button of its panel."""

    async def press(self, label: str) -> None:
        from viser import _messages as vm

        await self.send(encode_client_message(vm.GuiUpdateMessage(self.buttons[label],
                                                                  {"value": True})))

    def slider(self, label: str = K) -> str:
        """The uuid of the first slider labelled ``label`` (``K``: the structural family's)."""
        return next(u for lab, u in self.sliders if lab == label)

    async def slide(self, value: float, label: str = K) -> None:
        from viser import _messages as vm

        await self.send(encode_client_message(vm.GuiUpdateMessage(self.slider(label),
                                                                  {"value": value})))


def _login(srv, source: str) -> httpx.Client:
    """A student's browser that logged in: the login cookie and its own owner cookie."""
    h = _http(srv, headers={}, source=source)
    r = h.get(f"/?token={TOKEN}")
    assert r.status_code == 303 and OWNER_COOKIE in h.cookies
    return h


async def _tab(srv, headers) -> ClassTab:
    tab = ClassTab(srv.viewer_url)
    await tab.connect(headers=headers)
    assert await until(lambda: tab.session_id is not None and tab.vertices is not None, 60), \
        tab.texts[-3:]
    return tab


def _cookie(browser: httpx.Client) -> dict[str, str]:
    return {"Cookie": "; ".join(f"{k}={v}" for k, v in browser.cookies.items())}




def _k(params: dict, fam: str = "shear") -> float:
    return params["physics"][fam]["k"]


def _serve(*args: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("TISSUE_TOKEN", "TISSUE_ADMIN_TOKEN")}
    return subprocess.run([sys.executable, "-m", "tissue_app.cli", "serve", "--headless",
                           "--port", str(free_port()), *args], capture_output=True, text=True,
                          timeout=60, env=env)


def test_class_mode_refuses_to_start_without_both_tokens_or_with_workers():
    from tissue.errors import ParameterError
    from tissue_app.runtime.workers import check_workers
    from tissue_app.server import TissueServer

    for args, missing in ((["--token", TOKEN], ["--admin-token"]),
                          ([], ["--token", "--admin-token"])):
        out = _serve("--mode", "class", *args)
        assert out.returncode == 2, out
        assert "--mode class needs" in out.stderr and all(m in out.stderr for m in missing), \
            out.stderr
    out = _serve("--mode", "class", "--token", TOKEN, "--admin-token", ADMIN, "--workers", "2")
    assert out.returncode == 2 and "--mode class runs in one process" in out.stderr, out.stderr
    with pytest.raises(ParameterError, match="--admin-token"):
        TissueServer("heart", mode="class", token=TOKEN)
    check_workers(1, "class")  # one process is the supported way


def test_a_student_token_cannot_push_reset_or_see_the_class(server):
    with _http(server, STUDENT) as student, _http(server, {"Authorization": f"Bearer {WRONG}"},
                                                 "127.0.0.2") as wrong, _http(server) as lecturer:
        calls = (("GET", "/api/class", None), ("POST", "/api/class/push",
                                               {"params": {"physics": {"shear": {"k": 1.0}}}}),
                 ("POST", "/api/class/reset", None), ("GET", "/class", None),
                 ("PATCH", "/api/params", {"physics": {"shear": {"k": 1.0}}}))
        for method, path, body in calls:
            assert student.request(method, path, json=body).status_code == 403, path
            assert wrong.request(method, path, json=body).status_code == 401, path
        assert _k(lecturer.get("/api/params").json()) == 20.0  # nothing reached the lecturer
        assert lecturer.get("/api/class").status_code == 200
        page = lecturer.get("/class")
        assert page.status_code == 200 and "/api/class" in page.text


def test_watching_tabs_share_the_lecturers_session_and_cannot_drive_it(server):
    async def run():
        watchers = [await _tab(server, STUDENT) for _ in range(3)]
        teacher = await _tab(server, LECTURER)
        try:
            # every tab shows the one session: no student has a simulation of their own
            assert [t.session_id for t in (*watchers, teacher)] == ["default"] * 4
            with _http(server) as lecturer:
                assert [e["id"] for e in lecturer.get("/api/sessions").json()] == ["default"]
                assert await until(lambda: lecturer.get("/api/class").json()["watching"] == 3,
                                   10)
                # a watcher's drag and its slider messages change nothing
                w = watchers[0]
                assert await until(lambda: w.sliders and FORK in w.buttons, 20)
                hit = w.vertices[len(w.vertices) // 2].astype(float)
                await w.drag_own("start", hit, hit + np.array([0.0, 0.0, 4.0]))
                w.values[w.slider()] = None  # what the server sends from here on
                await w.slide(33.0)
                # the watcher's slider is set back to the lecturer's value
                assert await until(lambda: w.values[w.slider()] == 40.0, 10)
                await asyncio.sleep(1.0)
                table = lecturer.get("/api/class").json()
                assert not table["lecturer"]["dragging"]
                assert _k(lecturer.get("/api/params").json(), "structural") == 40.0
                await w.drag_own("end", hit, hit)
                # the same messages from the lecturer's tab drive the tissue (the control)
                assert await until(lambda: teacher.sliders, 20)
                await teacher.slide(33.0)
                assert await until(lambda: _k(lecturer.get("/api/params").json(),
                                              "structural") == 33.0, 10)
                hit = teacher.vertices[len(teacher.vertices) // 2].astype(float)
                await teacher.drag_own("start", hit, hit + np.array([0.0, 0.0, 4.0]))
                assert await until(lambda: lecturer.get("/api/class").json()["lecturer"]
                                   ["dragging"], 10)
                await teacher.drag_own("end", hit, hit)
                # the watchers' panels follow the lecturer's change
                assert await until(lambda: all(t.values[t.slider()] == 33.0
                                               for t in watchers), 10), \
                    [t.values[t.slider()] for t in watchers]
        finally:
            for t in (*watchers, teacher):
                await t.close()

    asyncio.run(run())


def test_take_my_own_forks_the_lecturers_tissue_and_leaves_the_others(server):
    alice = _login(server, "127.0.0.5")
    with _http(server) as lecturer:
        assert lecturer.patch("/api/params", json={"physics": {"shear": {"k": 12.0}}}
                              ).status_code == 200
        assert lecturer.post("/api/forces", json={"particle": 120, "force": [0, 0, 2.0]}
                             ).status_code == 200
        assert lecturer.post("/api/step", json={"steps": 300}).status_code == 200

        def pulled() -> np.ndarray:  # /state is the last published frame: poll the next one
            st = lecturer.get("/api/state").json()
            return np.array(st["positions"]) - np.array(st["rest_positions"])

        assert poll(lambda: np.abs(pulled()).max() > 0.1, 10), np.abs(pulled()).max()
        moved = np.abs(pulled()).max()

        async def run():
            a = await _tab(server, _cookie(alice))
            b = await _tab(server, STUDENT)
            try:
                assert await until(lambda: FORK in a.buttons, 20)
                a.session_id = None
                await a.press(FORK)
                assert await until(lambda: a.session_id not in (None, "default"), 30), \
                    a.texts[-3:]
                return a.session_id, b.session_id
            finally:
                await a.close()
                await b.close()

        own, other = asyncio.run(run())
        assert other == "default"
        mine = alice.get(f"/api/sessions/{own}/params")
        assert mine.status_code == 200 and _k(mine.json()) == 12.0
        assert alice.get(f"/api/sessions/{own}/forces").json()["forces"][0]["particle"] == 120
        state = alice.get(f"/api/sessions/{own}/state").json()
        rest = np.array(state["rest_positions"])
        # it starts where the lecturer's tissue was (pulled by the load), not from rest
        assert np.abs(np.array(state["positions"]) - rest).max() > 0.5 * moved
        # the student's change stays in the student's session
        assert alice.patch(f"/api/sessions/{own}/params",
                           json={"physics": {"shear": {"k": 3.0}}}).status_code == 200
        assert _k(lecturer.get("/api/params").json()) == 12.0
        table = lecturer.get("/api/class").json()
        assert [(r["kind"], r["session"], r["k"]["shear"]) for r in table["rows"]
                if r["kind"] != "watching"] == [("forked", own, 3.0)]
    alice.close()


def test_push_reaches_every_student_session_and_reset_brings_back_the_lecturers(server):
    students = []
    with _http(server) as lecturer:
        for i in range(2):
            with _http(server, STUDENT, f"127.0.0.{20 + i}") as s:
                r = s.post("/api/sessions")
                assert r.status_code == 201, r.text
                students.append((r.json()["id"], {"X-Session-Key": r.json()["key"], **STUDENT}))
        with _http(server, STUDENT) as st:
            def k_of(sid, key, fam="shear"):
                return _k(st.get(f"/api/sessions/{sid}/params", headers=key).json(), fam)

            st.patch(f"/api/sessions/{students[0][0]}/params", headers=students[0][1],
                     json={"physics": {"shear": {"k": 3.0}}})
            r = lecturer.post("/api/class/push", json={"params": {"physics": {"shear": {
                "k": 9.0}, "structural": {"k": 30.0}}}})
            assert r.status_code == 200, r.text
            assert sorted(r.json()["sessions"]) == sorted(["default", *(i for i, _ in students)])
            for sid, key in students:
                assert (k_of(sid, key), k_of(sid, key, "structural")) == (9.0, 30.0)
            assert _k(lecturer.get("/api/params").json()) == 9.0
            # a student changes their own and pulls it; reset gives the lecturer's back
            sid, key = students[1]
            st.patch(f"/api/sessions/{sid}/params", headers=key,
                     json={"physics": {"shear": {"k": 2.0}}})
            st.post(f"/api/sessions/{sid}/forces", headers=key,
                    json={"particle": 30, "force": [0, 0, 3.0]})
            st.post(f"/api/sessions/{sid}/step", headers=key, json={"steps": 200})
            ours = np.array(lecturer.get("/api/state").json()["positions"])

            def off() -> float:  # /state is the last published frame: the next one shows it
                theirs = np.array(st.get(f"/api/sessions/{sid}/state", headers=key).json()
                                  ["positions"])
                return float(np.abs(theirs - ours).max())

            assert poll(lambda: off() > 0.1, 10), off()  # the student's pull moved theirs
            r = lecturer.post("/api/class/reset")
            assert r.status_code == 200 and sorted(r.json()["sessions"]) == \
                sorted(i for i, _ in students)
            assert k_of(sid, key) == 9.0
            assert st.get(f"/api/sessions/{sid}/forces", headers=key).json()["forces"] == []
            assert poll(lambda: off() < 1e-9, 10), off()  # back at the lecturer's tissue
            # a scene push: every session runs it
            r = lecturer.post("/api/class/push", json={"scene": "heart-loaded"})
            assert r.status_code == 200, r.text
            assert lecturer.get(f"/api/sessions/{sid}/forces").json()["forces"] != []
            assert lecturer.get("/api/forces").json()["forces"] != []


def test_a_refused_push_changes_nothing_and_names_the_field(server):
    with _http(server) as lecturer, _http(server, STUDENT, "127.0.0.30") as st:
        r = st.post("/api/sessions")
        sid, key = r.json()["id"], {"X-Session-Key": r.json()["key"]}
        st.patch(f"/api/sessions/{sid}/params", headers=key,
                 json={"physics": {"shear": {"k": 3.0}}})
        def both():
            out = (lecturer.get("/api/params").json(), st.get(f"/api/sessions/{sid}/params",
                                                              headers=key).json())
            return [{k: v for k, v in p.items() if k != "playback"} for p in out]

        before = both()
        for body, field in (({"params": {"physics": {"shear": {"k": 5.0},
                                                     "structural": {"k": -1.0}}}},
                             "structural"),
                            ({"params": {"physics": {"shear": {"stiffness": 5.0}}}},
                             "stiffness"),
                            ({"scene": "no-such-scene"}, "no-such-scene"),
                            ({"params": {"physics": {"shear": {"k": 5.0}}}, "scene": "heart"},
                             "exactly one")):
            r = lecturer.post("/api/class/push", json=body)
            assert r.status_code == 422 and field in r.text, (body, r.text)
        # a file outside the data directory is refused as PATCH /api/params refuses it
        r = lecturer.post("/api/class/push", json={"params": {"geometry": {"base_surface": {
            "source": "/etc/passwd"}}}})
        assert r.status_code == 403 and "outside" in r.text, r.text
        assert both() == before and _k(before[1]) == 3.0


def _told(tab: ClassTab) -> str | None:
    """The notice that the tab's session ended, if it has one."""
    return next((t for t in tab.texts if "is gone: ended by the lecturer" in t), None)


def test_a_fork_the_lecturer_ends_while_it_opens_is_told_to_its_tab(server):
    """The lecturer ends a student's new session the moment it is listed, while its tab's
    view is still being built (round after round): the tab is told why either way, and the
    module's server logs no traceback and still stops at once (its fixture checks)."""
    async def one_round(lecturer: httpx.AsyncClient) -> str | None:
        tab = await _tab(server, STUDENT)
        try:
            assert await until(lambda: FORK in tab.buttons, 20)
            await tab.press(FORK)
            ended, deadline = None, time.monotonic() + 30
            while ended is None and time.monotonic() < deadline:
                ids = [e["id"] for e in (await lecturer.get("/api/sessions")).json()
                       if e["id"] != "default"]
                if ids:
                    ended = ids[0]
                    r = await lecturer.delete(f"/api/sessions/{ended}")
                    assert r.status_code == 204, (r.text, server.log()[-2000:])
            assert ended is not None, server.log()[-2000:]
            assert await until(lambda: _told(tab) is not None, 20), \
                (tab.texts[-3:], server.log()[-2000:])
            return _told(tab)
        finally:
            await tab.close()

    async def run() -> list[str | None]:
        async with httpx.AsyncClient(base_url=server.api_url, headers=LECTURER,
                                     timeout=60) as lecturer:
            return [await one_round(lecturer) for _ in range(4)]

    assert all(asyncio.run(run()))
    assert "Traceback" not in server.log(), server.log()[-3000:]


def test_the_class_bounds_sessions_body_size_and_refresh(server):
    with _http(server) as lecturer, _http(server, STUDENT, "127.0.0.40") as st:
        made = [st.post("/api/sessions") for _ in range(MAX_SESSIONS + 1)]
        assert [r.status_code for r in made] == [201] * MAX_SESSIONS + [503]
        # a full class leaves a tab watching, with a notice
        async def run():
            tab = await _tab(server, STUDENT)
            try:
                assert await until(lambda: FORK in tab.buttons, 20)
                await tab.press(FORK)
                assert await until(lambda: any("class is full" in t for t in tab.texts), 20)
                return tab.session_id
            finally:
                await tab.close()

        assert asyncio.run(run()) == "default"
        big = {"params": {"physics": {"fixed": list(range(MAX_BODY_BYTES // 4))}}}
        assert lecturer.post("/api/class/push", json=big).status_code == 413
        a, b = lecturer.get("/api/class").json(), lecturer.get("/api/class").json()
        assert a["generated"] == b["generated"] and a["refresh_s"] == TABLE_EVERY_S
        time.sleep(TABLE_EVERY_S + 0.05)
        c = lecturer.get("/api/class").json()
        assert c["generated"] > a["generated"]
        assert len(c["rows"]) <= MAX_ROWS and c["forked"] == MAX_SESSIONS
        assert c["max_watchers"] == MAX_WATCHERS


def test_watching_tabs_are_bounded_per_class(tmp_path):
    """One more student tab than ``max_watchers`` is told the class is full (the lecturer's
    tabs are not counted); in-process, so the bound can be set low."""
    from tissue_app.server import TissueServer

    srv = TissueServer("heart", port=free_port(), mode="class", token=TOKEN,
                       admin_token=ADMIN).start()
    try:
        srv.classroom.max_watchers = 2

        async def run():
            tabs = []
            try:
                for _ in range(2):
                    tabs.append(await _tab(srv, STUDENT))
                tabs.append(await _tab(srv, LECTURER))
                extra = ClassTab(srv.viewer_url)
                tabs.append(extra)
                await extra.connect(headers=STUDENT)
                assert await until(lambda: extra.full_notice, 30), extra.texts[-3:]
                assert extra.session_id is None and FORK not in extra.buttons
                assert srv.classroom.watching() == sorted(int(t.owner) for t in tabs[:2])
            finally:
                for t in tabs:
                    await t.close()

        asyncio.run(run())
        assert poll(lambda: srv.classroom.watching() == [], 10)
    finally:
        srv.stop()


def test_a_scenes_serve_mode_class_is_checked_and_served_as_the_flag_is(tmp_path):
    """`[serve] mode = "class"` in a scene file: refused without both tokens like --mode
    class, and with them the lecturer's /api/class answers."""
    from tissue.scene import builtin_scene_path

    scene = tmp_path / "lecture.toml"
    scene.write_text(builtin_scene_path("heart").read_text().replace(
        'name = "heart"', 'name = "lecture"') + '\n[serve]\nmode = "class"\n')
    out = _serve("--scene", str(scene), "--token", TOKEN)
    assert out.returncode == 2 and "--mode class needs --admin-token" in out.stderr, out.stderr
    srv = ServerProcess(str(scene), extra_args=["--token", TOKEN, "--admin-token", ADMIN])
    srv.start()
    try:
        with _http(srv) as lecturer, _http(srv, STUDENT) as student:
            assert lecturer.get("/api/class").status_code == 200
            assert student.get("/api/class").status_code == 403
    finally:
        assert srv.stop() == 0
