"""Two real headless Chromium pages on one server: in private mode a mouse drag in one page
moves only that page's tissue (read through each page's own ``/api/sessions/{id}/state``,
the id shown in its panel); in shared mode both pages show the one tissue moving."""

from __future__ import annotations

import contextlib
import re

import httpx
import numpy as np
import pytest
from timing import poll

from tissue_app.rendering.chromium import hide_overlays, launch_context
from tissue_app.server import TissueServer

from .conftest import ALL_POSITIONS_JS, free_port, open_page
from .test_app_browser import APP_H, APP_W, _grab_point, _press_and_move

pytestmark = pytest.mark.browser

#: software WebGL under load: pages get 90 s to be ready
PAGE_TIMEOUT_S = 90.0


@pytest.fixture(scope="module")
def context():
    with launch_context(APP_W, APP_H) as ctx:
        yield ctx


def _session_id(page) -> str:
    """The session id the page's panel shows (``session `abcd1234` (private)``)."""
    found = {}

    def shown():
        m = re.search(r"session\s+([0-9a-f]{8}|default)\s+\((private|shared)\)",
                      page.evaluate("() => document.body.innerText"))
        if m:
            found["id"] = m.group(1)
        return bool(m)

    assert poll(shown, 20, 0.25), "the panel shows no session id"
    return found["id"]


def _state(api: httpx.Client, sid: str) -> dict:
    st = api.get(f"/api/sessions/{sid}/state").json()
    return {k: np.asarray(st[k]) for k in ("positions", "rest_positions")}


def _deviation(api: httpx.Client, sid: str) -> float:
    st = _state(api, sid)
    return float(np.abs(st["positions"] - st["rest_positions"]).max())


def _drags(srv: TissueServer, sid: str) -> list[str]:
    return srv.sessions.get(sid, touch=False).loop.call(lambda sim: sim.drag_ids())


def _two_pages(context, srv):
    pages = [open_page(context, srv.viewer_url, size=(APP_W, APP_H), timeout=PAGE_TIMEOUT_S)
             for _ in range(2)]
    for rec in pages:
        hide_overlays(rec.page)
    return pages


def _drag_in(page, api: httpx.Client, sid: str) -> None:
    st = _state(api, sid)
    (x0, y0), _right, sign = _grab_point(page, st["positions"], 30, 0, 5)
    _press_and_move(page, x0, y0, sign * 30, 0)


def test_private_mode_a_drag_in_one_page_moves_only_that_pages_tissue(context):
    srv = TissueServer("heart", port=free_port(), api_port=free_port(), mode="private").start()
    pages = []
    try:
        pages = _two_pages(context, srv)
        ids = [_session_id(rec.page) for rec in pages]
        assert len(set(ids)) == 2 and "default" not in ids
        with httpx.Client(base_url=srv.api_url, timeout=30) as api:
            for sid in ids:
                assert api.post(f"/api/sessions/{sid}/playback",
                                json={"playing": False}).status_code == 200
            a, b = pages
            _drag_in(a.page, api, ids[0])
            assert poll(lambda: _drags(srv, ids[0]) != [], 20), "the drag did not reach page A's session"
            assert poll(lambda: _deviation(api, ids[0]) > 0.1, 10), "page A's tissue did not move"
            assert _drags(srv, ids[1]) == [] and _deviation(api, ids[1]) < 1e-6, \
                "page B's tissue moved with page A's drag"
            assert _drags(srv, "default") == []
            a.page.mouse.up()
            assert poll(lambda: _drags(srv, ids[0]) == [], 10), "release did not end the drag"
    finally:
        for rec in pages:
            with contextlib.suppress(Exception):
                rec.page.close()
        srv.stop()


def test_shared_mode_a_drag_in_one_page_moves_the_tissue_both_pages_show(context):
    srv = TissueServer("heart", port=free_port(), api_port=free_port(), mode="shared").start()
    pages = []
    try:
        pages = _two_pages(context, srv)
        assert [_session_id(rec.page) for rec in pages] == ["default", "default"]
        with httpx.Client(base_url=srv.api_url, timeout=30) as api:
            api.post("/api/playback", json={"playing": False})
            a, b = pages

            def b_synced():  # page B shows the paused frame (software WebGL lags)
                got = np.asarray(b.page.evaluate(ALL_POSITIONS_JS))
                want = srv.viewer.vertices.reshape(-1)
                return len(got) == len(want) and np.abs(got - want).max() < 1e-5

            assert poll(b_synced, 30, 0.25), "page B never showed the paused frame"
            rest = np.asarray(b.page.evaluate(ALL_POSITIONS_JS))
            _drag_in(a.page, api, "default")
            assert poll(lambda: _drags(srv, "default") != [], 20), "the drag did not reach the model"
            assert poll(lambda: _deviation(api, "default") > 0.1, 10), "the tissue did not move"

            def b_moved():
                return np.abs(np.asarray(b.page.evaluate(ALL_POSITIONS_JS)) - rest).max() > 0.05

            assert poll(b_moved, 30, 0.25), "page B does not show page A's drag"
            a.page.mouse.up()
            assert poll(lambda: _drags(srv, "default") == [], 10)
    finally:
        for rec in pages:
            with contextlib.suppress(Exception):
                rec.page.close()
        srv.stop()
