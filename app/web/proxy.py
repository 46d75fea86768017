"""The viewer behind the gateway: viser's bundled client files, the websocket proxy to viser's
own port (127.0.0.1, a port of its own), and the hook on viser's side that takes only the
gateway's connections (:func:`guard_upstream`).

viser 1.1.1 has no authentication hook, so the gateway (:mod:`tissue_app.web.gateway`) checks
every handshake and this module pumps the accepted socket to viser and back.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import logging
from pathlib import Path

from fastapi import WebSocket

from tissue_app.runtime.workers import WorkerRestarting
from tissue_app.web.gateway import (
    CLIENT_HEADER,
    OWNER_HEADER,
    OWNER_RE,
    identity_headers,
    owner_of,
    role_of,
)

log = logging.getLogger("tissue.front")

#: Header the front sends upstream; viser drops websocket connections without it.
UPSTREAM_HEADER = "X-Tissue-Upstream"
#: the tab's role ("admin" / "user") on the front -> viser hop (class mode: lecturer or student)
ROLE_HEADER = "X-Tissue-Role"
#: A viewer connection whose client takes longer than this to accept one message
#: (it stopped reading: crashed, suspended, unplugged; or it takes < ~17 kB/s) is
#: closed and its drag ended. While the mesh streams this is what detects a dead client
#: (once the socket buffers are full, a few seconds at 60 frames/s).
SEND_STALL_S = 3.0
#: uvicorn's websocket keepalive: a ping every ``PING_INTERVAL_S``, a pong due within
#: ``PING_TIMEOUT_S``: a silent client on an idle stream is dropped within ~6 s.
PING_INTERVAL_S = 2.0
PING_TIMEOUT_S = 4.0
#: Messages from viser waiting to be sent to one client (each ~50 kB at 64 x 64).
DOWN_QUEUE = 4
#: Largest client -> server websocket message (camera, GUI and drag messages are < 1 kB).
CLIENT_MAX_MESSAGE = 1 << 20


def viser_client_dir() -> Path:
    """The viser client bundle shipped in the viser wheel (what viser's own HTTP serves)."""
    import viser

    return Path(viser.__file__).resolve().parent / "client" / "build"


async def proxy_viewer_socket(ws, upstream_url: str, headers: dict[str, str]) -> None:
    """Pump one viewer websocket (``ws``, a FastAPI / Starlette WebSocket) to viser's and back until either ends.

    Both directions run as tasks, viser -> client through a queue of ``DOWN_QUEUE``
    messages (bounded: a slow client slows viser's sender for it). A client that does not take a
    message within ``SEND_STALL_S`` has stopped reading: both ends are closed, viser sees
    the disconnect and the viewer ends that client's drag."""
    import websockets

    offered = ws.scope.get("subprotocols") or []
    proto = next((p for p in offered if p.startswith("viser-v")), None)
    try:
        upstream = await websockets.connect(
            upstream_url, subprotocols=[proto] if proto else None, max_size=None,
            compression=None, ping_interval=None, open_timeout=10,
            additional_headers=headers)
    except (OSError, TimeoutError, websockets.InvalidHandshake) as exc:
        log.warning("viewer upstream unavailable: %s", exc)
        await ws.close(1011)
        return
    await ws.accept(subprotocol=proto)

    # viser -> client in two tasks joined by a small bounded queue, so reading the next
    # message from viser overlaps sending the previous one (one task doing both in turn
    # halved the messages a client got); a full queue stops the reader, which stops viser's
    # sender for this client (viser then coalesces its updates, as for a slow browser).
    queue: asyncio.Queue = asyncio.Queue(DOWN_QUEUE)

    async def read_upstream() -> None:
        async for msg in upstream:
            await queue.put(msg)

    async def down() -> None:
        while True:
            msg = await queue.get()
            async with asyncio.timeout(SEND_STALL_S):  # not wait_for: no task per message
                if isinstance(msg, bytes):
                    await ws.send_bytes(msg)
                else:
                    await ws.send_text(msg)

    async def up() -> None:
        while True:
            msg = await ws.receive()
            if msg["type"] == "websocket.disconnect":
                return
            data = msg.get("bytes")
            await upstream.send(data if data is not None else msg.get("text", ""))

    tasks = [asyncio.create_task(t()) for t in (read_upstream, down, up)]
    try:
        done, _ = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        for t in done:
            if isinstance(t.exception(), TimeoutError):
                log.warning("viewer client stopped reading for %.0f s: disconnected",
                            SEND_STALL_S)
    finally:
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        # Abort, not a close handshake: the upstream may be paused (its reader stopped with
        # the stalled client), so viser's close reply could never arrive. viser sees the
        # connection drop at once and runs its disconnect hooks (the drag ends).
        upstream.transport.abort()
        with contextlib.suppress(Exception):
            await asyncio.wait_for(ws.close(1001), 1.0)


def add_viewer_routes(api, upstream_port: int, secret: str, pool=None) -> None:
    """Serve the viewer (files + websocket proxy to viser on 127.0.0.1:``upstream_port``)
    from ``api`` (the FastAPI app), after its own routes. ``pool``: a
    :class:`tissue_app.runtime.workers.WorkerPool`, whose :meth:`~WorkerPool.pick` may send a new
    viewer to a worker process's front instead."""
    from fastapi.staticfiles import StaticFiles

    url = f"ws://127.0.0.1:{upstream_port}/"

    async def socket(ws: WebSocket) -> None:
        try:
            worker = pool.pick_tab(owner_of(ws.scope)) if pool is not None else None
        except WorkerRestarting as exc:
            # refused at once: viser's client retries every second, and one held open would
            # be abandoned by the browser and then take the tissue from its next try
            log.info("a tab waits for worker %d, which holds its tissue and is restarting", exc.index)
            await ws.close(1013)
            return
        who = identity_headers(ws.scope)  # the tab's owner and address go along
        if worker is None:
            role = {ROLE_HEADER: role_of(ws.scope) or ""}
            await proxy_viewer_socket(ws, url, {UPSTREAM_HEADER: secret, **who, **role})
        else:
            await proxy_viewer_socket(ws, worker.url.replace("http", "ws", 1),
                                      {**pool.headers(role_of(ws.scope)), **who})

    api.add_api_websocket_route("/{path:path}", socket)
    api.mount("/", StaticFiles(directory=viser_client_dir(), html=True))


def upstream_identity(viser_server, client_id: int) -> tuple[str | None, str | None]:
    """(owner id, client address key) the front sent with viser client ``client_id``'s
    websocket (:func:`identity_headers`; trusted: viser takes only the front's connections,
    :func:`guard_upstream`). (None, None) when the connection is gone."""
    infra = viser_server._websock_server  # noqa: SLF001 - private, pinned viser
    live = infra._live_connections.get(client_id)  # noqa: SLF001
    headers = live.request.headers if live is not None and live.request else {}
    owner, addr = headers.get(OWNER_HEADER), headers.get(CLIENT_HEADER)
    return (owner if owner and OWNER_RE.fullmatch(owner) else None,
            addr[:64] if addr else None)


def upstream_role(viser_server, client_id: int) -> str | None:
    """The role ("admin" / "user") the front gave viser client ``client_id``'s websocket
    (trusted like :func:`upstream_identity`); None when the connection is gone."""
    infra = viser_server._websock_server  # noqa: SLF001 - private, pinned viser
    live = infra._live_connections.get(client_id)  # noqa: SLF001
    role = live.request.headers.get(ROLE_HEADER) if live is not None and live.request else None
    return role if role in ("admin", "user") else None


def guard_upstream(viser_server, secret: str) -> None:
    """Make viser's own (loopback) websocket accept only the front's connections.

    An infra-level connect hook runs before viser starts sending or reading anything
    on a new connection (private viser API, pinned viser==1.1.1): a connection without
    the front's ``UPSTREAM_HEADER`` secret is closed there, so even a local process that
    finds viser's port gets no scene and sends no message."""
    infra = viser_server._websock_server  # noqa: SLF001 - private, pinned viser

    async def check(conn) -> None:
        live = infra._live_connections.get(conn.client_id)  # noqa: SLF001
        given = live.request.headers.get(UPSTREAM_HEADER, "") if live and live.request else ""
        if live is not None and not hmac.compare_digest(given.encode(), secret.encode()):
            log.warning("refused a direct connection to viser's internal port")
            await live.close(1008, "connect through the front")

    infra.on_client_connect(check)
