"""Class mode in real headless Chromium pages (``--mode class --token T --admin-token A``): two
student pages watch the lecturer's tissue and show the lecturer's change (panel and mesh);
one student takes their own and changes it while the other still shows the lecturer's
values; the lecturer's page ``/class`` lists every session. Screenshots of the lecturer's
page and of a student's tab go to the test's temporary directory."""

from __future__ import annotations

import contextlib
import re

import httpx
import numpy as np
import pytest
from servers import still_heart
from timing import poll

from tissue_app.rendering.chromium import hide_overlays, launch_context
from tissue_app.server import TissueServer

from .conftest import ALL_POSITIONS_JS, free_port, open_page
from .test_app_browser import APP_H, APP_W

pytestmark = pytest.mark.browser

TOKEN = "class-" + "c" * 26
ADMIN = "admin-" + "a" * 26
LECTURER = {"Authorization": f"Bearer {ADMIN}"}
PAGE_TIMEOUT_S = 90.0
SPEED = "speed (x real time)"  # the playback speed slider's label
#: the number box of the panel's slider labelled ``{label}``
_SLIDER_BOX = ("xpath=//*[normalize-space(text())='{label}']/following::input"
               "[contains(@class, 'NumberInput-input')][1]")


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    """A class-mode server on a still heart, one Chromium, two student pages watching."""
    scene = still_heart(tmp_path_factory.mktemp("scene"))
    srv = TissueServer(str(scene), port=free_port(), mode="class", token=TOKEN,
                       admin_token=ADMIN).start()
    pages = []
    try:
        with launch_context(APP_W, APP_H) as ctx:
            for i in range(2):  # the first logs the browser in (its cookie), the next reuses it
                url = srv.viewer_url + (f"?token={TOKEN}" if i == 0 else "")
                pages.append(open_page(ctx, url, size=(APP_W, APP_H), timeout=PAGE_TIMEOUT_S))
                hide_overlays(pages[-1].page)
            with httpx.Client(base_url=srv.api_url, headers=LECTURER, timeout=30) as api:
                yield srv, ctx, [rec.page for rec in pages], api, \
                    tmp_path_factory.mktemp("shots")
    finally:
        for rec in pages:
            with contextlib.suppress(Exception):
                rec.page.close()
        srv.stop()


def _panel(page) -> str:
    return page.evaluate("() => document.body.innerText")


def _session_label(page) -> str:
    m = re.search(r"session\s+([0-9a-f]{8}|default)\s+\(class, ([^)]*)\)", _panel(page))
    return f"{m.group(1)} {m.group(2)}" if m else ""


def _box(page, label: str) -> str:
    return page.locator(_SLIDER_BOX.format(label=label)).input_value()


def _positions(page) -> np.ndarray:
    return np.asarray(page.evaluate(ALL_POSITIONS_JS))


def test_a_lecturers_change_reaches_every_watching_students_tab(room):
    srv, _ctx, pages, api, _shots = room
    assert poll(lambda: all(_session_label(p) == "default the lecturer's: you watch it"
                             for p in pages), 30), [_session_label(p) for p in pages]
    assert [len(srv.sessions.list())] == [1]  # the two pages compute nothing of their own
    for p in pages:
        assert p.get_by_role("button", name="Take my own tissue").count() == 1
        assert p.locator(_SLIDER_BOX.format(label=SPEED)).count() == 1
    before = [_positions(p) for p in pages]
    assert api.patch("/api/params", json={"playback": {"speed": 2.5},
                                         "geometry": {"base_surface": {"enabled": False}}}
                     ).status_code == 200
    assert poll(lambda: all(_box(p, SPEED) == "2.5" for p in pages), 30), \
        [_box(p, SPEED) for p in pages]

    def shows_the_lecturers_mesh(page, old) -> bool:
        now = _positions(page)
        want = srv.classroom.lecturer.loop.latest().vertices.reshape(-1)
        return np.abs(now - old).max() > 0.05 and np.abs(now - want).max() < 1e-3

    assert poll(lambda: all(shows_the_lecturers_mesh(p, b) for p, b in zip(pages, before,
                                                                            strict=True)),
                 45, 0.25), "a student's mesh does not show the lecturer's change"


def test_take_my_own_leaves_the_other_student_on_the_lecturers_values(room):
    srv, _ctx, (a, b), api, shots = room
    a.bring_to_front()
    a.get_by_role("button", name="Take my own tissue").click()
    assert poll(lambda: _session_label(a).endswith("your own"), 60), _panel(a)[:300]
    own = _session_label(a).split()[0]
    assert own != "default"
    # the copy starts with the lecturer's values (speed 2.5 from the test before, or 1)
    speed = api.get("/api/params").json()["playback"]["speed"]
    assert api.get(f"/api/sessions/{own}/params").json()["playback"]["speed"] == speed
    assert poll(lambda: _box(a, SPEED) == f"{speed:g}", 30)
    box = a.locator(_SLIDER_BOX.format(label=SPEED))
    box.fill("4")
    box.press("Enter")
    assert poll(lambda: api.get(f"/api/sessions/{own}/params").json()["playback"]["speed"]
                 == 4.0, 30), "student A's slider did not reach A's session"
    assert api.get("/api/params").json()["playback"]["speed"] == speed  # not the lecturer's
    b.wait_for_timeout(1000)
    assert _session_label(b) == "default the lecturer's: you watch it"
    assert _box(b, SPEED) == f"{speed:g}", "student B's panel changed with A's slider"
    for page, name in ((a, "student_own.png"), (b, "student_watching.png")):
        page.bring_to_front()
        page.wait_for_timeout(500)
        page.screenshot(path=str(shots / name))
        assert (shots / name).stat().st_size > 20_000


def test_the_lecturers_page_lists_every_session(room):
    srv, ctx, pages, api, shots = room
    page = ctx.new_page()
    try:
        page.set_extra_http_headers(LECTURER)  # the lecturer's token on this page only
        page.set_viewport_size({"width": 1100, "height": 500})
        page.goto(srv.viewer_url + "class", wait_until="load")
        table = api.get("/api/class").json()
        ids = {r["session"] for r in table["rows"] if r["kind"] != "watching"}
        watching = [r["client"] for r in table["rows"] if r["kind"] == "watching"]
        assert len(watching) + len(ids) == len(pages)  # every student tab is listed
        want = {s["id"] for s in srv.sessions.list()} - {"default"}
        assert ids == want

        def listed() -> bool:
            text = page.locator("#rows").inner_text()
            return "lecturer" in text and text.count("watching") == len(watching) and \
                all(sid in text for sid in want)

        assert poll(listed, 20, 0.25), page.locator("#rows").inner_text()
        page.screenshot(path=str(shots / "lecturer.png"), full_page=True)
        assert (shots / "lecturer.png").stat().st_size > 10_000
        # a student's browser (the class cookie alone) gets no lecturer's page
        student = ctx.new_page()
        try:
            assert student.goto(srv.viewer_url + "class").status == 403
        finally:
            student.close()
    finally:
        page.close()
