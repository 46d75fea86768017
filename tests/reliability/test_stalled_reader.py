"""A viewer client that stops taking messages (suspended, or a link slower than the stream)
while its socket stays open is dropped by the front's proxy once one message has waited
``SEND_STALL_S``: both ends are closed and viser forgets the client. The proxy pumps a real
viser server's stream to a client whose sends never complete (filling real socket buffers
takes ~30 s at the stream's ~0.2 MB/s; the front's ping would drop it first)."""

from __future__ import annotations

import asyncio
import logging
import time

import pytest
from timing import limit, poll

import tissue_app.web.proxy as proxy_module
from tissue_app.viewer.viser_server import create_server
from tissue_app.web import passthrough
from tissue_tools.load import free_port
from tissue_tools.viser_client import camera_message, viser_subprotocol


class _StalledClient:
    """The client side of the proxy (a Starlette WebSocket's methods, and the front
    protocol's raw frames): it says hello with a camera message, then never takes a message
    and never says anything more: its transport's buffer stays full after the first write."""

    def __init__(self) -> None:
        self.scope = {"subprotocols": [viser_subprotocol()],
                      "extensions": {passthrough.EXTENSION: self}}
        self.sent = 0
        self.closed: int | None = None
        self._hello = True
        self.writable = asyncio.Event()
        self.writable.set()

    def send_frames(self, data: bytes) -> bool:
        self.sent += 1
        self.writable.clear()  # the link never drains
        return True

    async def accept(self, subprotocol=None) -> None:
        return None

    async def receive(self) -> dict:
        if self._hello:
            self._hello = False
            return {"type": "websocket.receive", "bytes": camera_message()}
        await asyncio.Event().wait()  # silent for good

    async def close(self, code: int = 1000) -> None:
        self.closed = code


def test_a_client_that_stops_taking_messages_is_dropped_after_the_send_stall(monkeypatch,
                                                                            caplog):
    monkeypatch.setattr(proxy_module, "SEND_STALL_S", 0.5)
    caplog.set_level(logging.WARNING, logger="tissue.front")
    viser = create_server("127.0.0.1", free_port())
    viser.scene.add_frame("/beat", show_axes=False)
    client = _StalledClient()

    async def run() -> float:
        pump = asyncio.ensure_future(proxy_module.proxy_viewer_socket(
            client, f"ws://127.0.0.1:{viser.get_port()}/", {}))
        t0 = time.perf_counter()
        await asyncio.wait_for(pump, limit(10.0))  # hangs without the stall's timeout
        return time.perf_counter() - t0

    try:
        took = asyncio.run(run())
        gone = poll(lambda: not viser.get_clients(), 10.0)
    finally:
        viser.stop()
    assert client.sent >= 1 and client.closed == 1001, (client.sent, client.closed)
    assert took < limit(3.0), took
    assert gone, "viser kept the dropped client"
    assert any("stopped reading" in r.getMessage() for r in caplog.records), \
        [r.getMessage() for r in caplog.records]


def test_a_client_gone_before_the_accept_leaves_no_connection_at_viser():
    """The browser hangs up while the front connects to viser: viser's end is dropped too
    (viser would otherwise hold a connection that never says hello)."""
    viser = create_server("127.0.0.1", free_port())
    client = _StalledClient()

    async def gone(subprotocol=None):
        raise OSError("the client hung up")

    client.accept = gone

    async def run() -> None:
        await proxy_module.proxy_viewer_socket(client, f"ws://127.0.0.1:{viser.get_port()}/", {})

    try:
        with pytest.raises(OSError, match="hung up"):
            asyncio.run(run())
        live = viser._websock_server._live_connections  # noqa: SLF001 - what viser holds
        closed = poll(lambda: not live, 10.0)
    finally:
        viser.stop()
    assert closed, f"viser still holds {len(live)} connection(s) of a client that never came"
