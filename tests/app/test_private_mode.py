"""Private and shared mode with real websocket viewer clients (viser's protocol, no
rendering) against an in-process ``TissueServer``: a drag, a PATCH or a reset in one tab's
session never reaches another's; in shared mode every tab drives the one tissue.
Browsers: tests/browser/test_sessions_browser.py."""

from __future__ import annotations

import asyncio

import httpx
import numpy as np
import pytest
from servers import still_heart
from timing import poll, until

from tissue_app.server import TissueServer
from tissue_tools.capacity import TabClient
from tissue_tools.load import free_port


async def _await(pred, timeout=30.0):
    """Poll ``pred()``, yielding to the event loop (the clients' readers) between tries."""
    return await until(pred, timeout)


def _server(mode: str, **kw) -> TissueServer:
    return TissueServer("heart", port=free_port(), api_port=free_port(), mode=mode,
                        **kw).start()


@pytest.fixture(scope="module")
def private_server(tmp_path_factory):
    """Private mode on the heart scene held still: tabs at rest send no mesh updates, so ten
    of them stay cheap on a busy machine (a drag makes its own tissue move and stream)."""
    scene = still_heart(tmp_path_factory.mktemp("scene"))
    srv = TissueServer(str(scene), port=free_port(), api_port=free_port(), mode="private",
                       max_sessions=12, sessions_per_client=12).start()  # ten tabs, one address
    yield srv
    srv.stop()


@pytest.fixture
def private(private_server):
    """The module's private-mode server; the sessions a test's tabs left are released after
    it (so a failing test does not fill the next one's class)."""
    yield private_server
    assert poll(lambda: all(not e["clients"] for e in private_server.sessions.list()), 10)
    for e in private_server.sessions.list():
        if e["id"] != "default":
            private_server.sessions.delete(e["id"])


def _drags(srv: TissueServer) -> dict[str, list[str]]:
    out = {}
    for s in srv.sessions.list():
        entry = srv.sessions.get(s["id"], touch=False)
        out[s["id"]] = entry.loop.call(lambda sim: sim.drag_ids())
    return out


async def _connect(url: str, n: int) -> list[TabClient]:
    clients = [TabClient(url, name=f"tab-{i}") for i in range(n)]
    for c in clients:
        await c.connect()
    ok = await _await(lambda: all(c.owner is not None and c.session_id and c.vertices is not None
                                  for c in clients), 60)
    if not ok:
        for c in clients:
            await c.close()
    assert ok, [(c.owner, c.session_id, c.errors, c.markdown) for c in clients
                if c.session_id is None or c.owner is None]
    return clients


def _isolation(srv: TissueServer, n: int) -> None:
    async def run():
        clients = await _connect(srv.viewer_url, n)
        try:
            ids = [c.session_id for c in clients]
            assert len(set(ids)) == n and "default" not in ids
            listed = {s["id"]: s for s in srv.sessions.list()}
            for c in clients:
                assert listed[c.session_id]["client_ids"] == [int(c.owner)]
            # every tab drags its own tissue in turn: only its own session gets the drag
            for i, c in enumerate(clients):
                # a still tissue streams nothing: the tabs not dragged yet got no update
                assert all(d.mesh_updates == 0 for d in clients[i:]), \
                    [d.mesh_updates for d in clients]
                hit = c.vertices[len(c.vertices) // 2].astype(float)
                await c.drag_own("start", hit, hit + np.array([0.0, 0.0, 4.0]))
                ok = await _await(lambda c=c: _drags(srv)[c.session_id] != [], 10)
                assert ok, f"tab {i}: the drag did not reach its session"
                holding = {sid for sid, d in _drags(srv).items() if d}
                assert holding == {c.session_id}, (i, holding)
                await c.drag_own("end", hit, hit)
                assert await _await(lambda c=c: _drags(srv)[c.session_id] == [], 10)
            # every tab streamed its own drag, nothing non-finite
            assert await _await(lambda: all(c.mesh_updates > 5 for c in clients), 20)
            for c in clients:
                assert c.errors == [] and c.nonfinite == 0, (c.name, c.errors)
        finally:
            for c in clients:
                await c.close()

    asyncio.run(run())
    # the tabs left: their sessions stay (idle clock running) with no tab
    assert poll(lambda: all(not e["clients"] for e in srv.sessions.list()), 10)
    assert len(srv.sessions.list()) == n + 1


def test_two_tabs_get_two_sessions_and_a_drag_stays_in_its_own(private):
    _isolation(private, 2)


def test_ten_tabs_each_drag_only_their_own_tissue(private):
    _isolation(private, 10)


def test_rest_drives_the_tissue_a_tab_shows_and_no_other(private):
    api = httpx.Client(base_url=private.api_url, timeout=30)

    async def run():
        a, b = await _connect(private.viewer_url, 2)
        try:
            for c in (a, b):
                assert api.post(f"/api/sessions/{c.session_id}/playback",
                                json={"playing": False}).status_code == 200
            r = api.patch(f"/api/sessions/{a.session_id}/params",
                          json={"geometry": {"resolution": 24}})
            assert r.status_code == 200
            # the new topology goes to a's tab only (a new mesh of 24 x 24 vertices)
            a.vertices = b.vertices = None
            a.owner = b.owner = None
            assert await _await(lambda: a.vertices is not None, 20)
            await asyncio.sleep(1.0)
            assert a.vertices.shape == (24 * 24, 3) and b.vertices is None
            assert api.get(f"/api/sessions/{b.session_id}/params").json()[
                "geometry"]["resolution"] == 64
            assert api.post(f"/api/sessions/{b.session_id}/reset").status_code == 200
            assert api.get(f"/api/sessions/{a.session_id}/params").json()[
                "geometry"]["resolution"] == 24
        finally:
            for c in (a, b):
                await c.close()

    asyncio.run(run())


def test_a_tab_beyond_max_sessions_is_told_the_class_is_full():
    srv = _server("private", max_sessions=2)  # two tabs (the hidden default not counted)
    try:
        async def run():
            first, second = await _connect(srv.viewer_url, 2)
            late = TabClient(srv.viewer_url, name="late")
            await late.connect()
            assert await _await(lambda: late.full_notice, 20), late.types
            assert late.session_id is None and late.mesh_updates == 0
            r = httpx.get(srv.api_url + "api/ready")
            assert r.status_code == 503 and r.json()["accepting"] is False
            await late.close()
            await first.close()
            await second.close()

        asyncio.run(run())
        assert srv.sessions.refused == 1
    finally:
        srv.stop()


def test_a_reload_on_a_full_server_shows_the_same_tissue_over_real_sockets():
    """--max-sessions 1, one browser (its owner cookie from the page): a reload whose new
    websocket opens before the old one closed gets the tissue back, not "the class is full"."""
    from tissue_app.web.gateway import OWNER_COOKIE

    srv = _server("private", max_sessions=1)
    try:
        page = httpx.get(srv.viewer_url)
        assert OWNER_COOKIE in page.cookies, page.cookies
        cookie = f"{OWNER_COOKIE}={page.cookies[OWNER_COOKIE]}"

        async def run():
            old = TabClient(srv.viewer_url, name="old")
            await old.connect(headers={"Cookie": cookie})
            assert await _await(lambda: old.session_id is not None, 30), old.types
            new = TabClient(srv.viewer_url, name="reload")
            await new.connect(headers={"Cookie": cookie})
            assert await _await(lambda: new.session_id is not None or new.full_notice, 30)
            assert not new.full_notice and new.session_id == old.session_id
            await old.close()
            await asyncio.sleep(1.0)
            assert await _await(lambda: new.mesh_updates > 0, 20), "the reload shows the tissue"
            await new.close()
            return old.session_id

        sid = asyncio.run(run())
        assert srv.sessions.refused == 0 and [e["id"] for e in srv.sessions.list()] == \
            ["default", sid]
    finally:
        srv.stop()


def test_a_session_left_by_its_tab_is_released_after_idle_minutes():
    srv = _server("private", max_sessions=4, idle_minutes=0.02)  # 1.2 s
    try:
        async def run():
            (c,) = await _connect(srv.viewer_url, 1)
            await asyncio.sleep(2.0)  # a tab that stays keeps its session
            assert srv.sessions.get(c.session_id, touch=False) is not None
            await c.close()
            return c.session_id

        sid = asyncio.run(run())
        assert poll(lambda: srv.sessions.get(sid, touch=False) is None, 10)
        assert [s["id"] for s in srv.sessions.list()] == ["default"]
    finally:
        srv.stop()


def test_shared_mode_every_tab_drives_the_one_tissue():
    srv = _server("shared")
    try:
        async def run():
            a, b = await _connect(srv.viewer_url, 2)
            try:
                assert a.session_id == b.session_id == "default"
                assert a.owner == b.owner == ""  # the shared scene, not a client's
                hit = a.vertices[len(a.vertices) // 2].astype(float)
                await a.drag_own("start", hit, hit + np.array([0.0, 0.0, 4.0]))
                assert await _await(lambda: srv.loop.call(lambda s: s.drag_ids()) != [], 10)
                n0 = b.mesh_updates
                assert await _await(lambda: b.mesh_updates > n0 + 10, 10)  # b sees it move
                await a.drag_own("end", hit, hit)
            finally:
                for c in (a, b):
                    await c.close()

        asyncio.run(run())
        assert [s["id"] for s in srv.sessions.list()] == ["default"]
    finally:
        srv.stop()
