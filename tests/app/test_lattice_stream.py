"""What a tab receives for its surface: the lattice its browser evaluates (16 x 16 rows of
float32, ~3 KB a frame), not the 48 KB display mesh, in shared and private mode; never a
non-finite number. Real servers, websocket clients decoding every message. That the browser
draws the server's vertices from it: tests/browser/test_surface_stream.py."""

from __future__ import annotations

import asyncio
import contextlib
import time

import pytest
from timing import until

from tissue_app.server import TissueServer
from tissue_tools.capacity import TabClient
from tissue_tools.load import free_port

#: bytes per surface update: the lattice rows (257 x 3 float32 = 3 KB) and the message around
#: them, with the panel's plot and status updates of the same frames (the mesh was 48 KB)
MAX_BYTES_PER_UPDATE = 8_000


@pytest.mark.parametrize("mode", ["shared", "private"])
def test_a_watching_tab_receives_the_lattice_not_the_mesh(mode):
    srv = TissueServer("heart", port=free_port(), api_port=free_port(), mode=mode).start()

    async def run():
        tab = TabClient(srv.viewer_url)
        await tab.connect()
        try:
            assert await until(lambda: tab.vertices is not None and tab.mesh_updates > 5, 30)
            assert tab.vertices.shape == (64 * 64, 3)  # the mesh itself came once
            tab.t_count = time.perf_counter() + 0.5
            await asyncio.sleep(3.5)
            return tab.counted, tab.bytes_counted, tab.nonfinite, tab.errors
        finally:
            with contextlib.suppress(Exception):
                await tab.close()

    try:
        n, b, nonfinite, errors = asyncio.run(run())
    finally:
        srv.stop()
    assert not errors and nonfinite == 0
    assert n > 30, n  # watch_fps 30 for 3 s
    assert b / n < MAX_BYTES_PER_UPDATE, (b, n)


def test_a_drag_evaluates_one_vertex_a_frame_not_the_surface(monkeypatch):
    """While a tab drags, the grab sphere sits on one display vertex: each frame evaluates
    that vertex alone (DisplaySurface.vertex), not the whole 64 x 64 surface (~2.6x the
    work), which only the drag's first frame reads (to find the nearest vertex)."""
    from tissue.geometry.surface import DisplaySurface
    from tissue_tools import capacity

    calls = {"evaluate": 0, "vertex": 0}
    evaluate, vertex = DisplaySurface.evaluate, DisplaySurface.vertex

    def counted(name, fn):
        def wrapper(self, *args):
            calls[name] += 1
            return fn(self, *args)
        return wrapper

    monkeypatch.setattr(DisplaySurface, "evaluate", counted("evaluate", evaluate))
    monkeypatch.setattr(DisplaySurface, "vertex", counted("vertex", vertex))
    monkeypatch.setattr(capacity, "DRAG_S", 1000.0)  # one long drag
    srv = TissueServer("heart", port=free_port(), api_port=free_port(), mode="private").start()

    async def run():
        tab = TabClient(srv.viewer_url)
        await tab.connect()
        stop = asyncio.Event()
        try:
            assert await until(lambda: tab.vertices is not None and tab.owner is not None, 30)
            drive = asyncio.ensure_future(capacity._drive(tab, stop, 0.0))
            assert await until(lambda: calls["vertex"] > 5, 30)
            before = dict(calls)
            await asyncio.sleep(2.0)
            stop.set()
            await drive
            return before, dict(calls), tab.nonfinite
        finally:
            with contextlib.suppress(Exception):
                await tab.close()

    try:
        before, after, nonfinite = asyncio.run(run())
    finally:
        srv.stop()
    assert after["vertex"] - before["vertex"] >= 30, (before, after)  # ~60 dragging frames
    assert after["evaluate"] - before["evaluate"] <= 2, (before, after)
    assert nonfinite == 0
