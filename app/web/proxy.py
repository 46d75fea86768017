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
from tissue_app.web import passthrough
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
#: bytes read from viser's stream at a time for one client
DOWN_CHUNK = 1 << 16
#: Largest client -> server websocket message (camera, GUI and drag messages are < 1 kB).
CLIENT_MAX_MESSAGE = 1 << 20


def viser_client_dir() -> Path:
    """The viser client bundle shipped in the viser wheel (what viser's own HTTP serves)."""
    import viser

    return Path(viser.__file__).resolve().parent / "client" / "build"


async def proxy_viewer_socket(ws, upstream_url: str, headers: dict[str, str]) -> None:
    """Pump one viewer websocket (``ws``, a FastAPI / Starlette WebSocket on the front's own
    websocket protocol) to viser's and back until either ends.

    viser -> client: viser's frames relayed as raw bytes (:mod:`tissue_app.web.passthrough`),
    read only while the client's transport takes them (a slow client stops the reading, and
    with it viser's sender for that client: viser then coalesces its updates). A client that
    takes nothing for ``SEND_STALL_S`` has stopped reading: both ends are closed, viser sees
    the disconnect and the viewer ends that client's drag. Client -> viser: the messages
    uvicorn decoded (at most ``CLIENT_MAX_MESSAGE`` bytes), framed again for viser."""
    raw: passthrough.RawFrames | None = (ws.scope.get("extensions") or {}).get(
        passthrough.EXTENSION)
    if raw is None:  # not the front's websocket protocol (connections.guarded_protocols)
        log.error("viewer socket without the %s extension: refused", passthrough.EXTENSION)
        await ws.close(1011)
        return
    offered = ws.scope.get("subprotocols") or []
    proto = next((p for p in offered if p.startswith("viser-v")), None)
    try:
        reader, writer = await passthrough.open_upstream(upstream_url, headers, proto)
    except (OSError, TimeoutError, passthrough.ProtocolError) as exc:
        log.warning("viewer upstream unavailable: %s", exc)
        await ws.close(1011)
        return
    try:
        await ws.accept(subprotocol=proto)
    except BaseException:
        writer.transport.abort()  # the client went away before the accept: drop viser's end too
        raise
    splitter = passthrough.FrameSplitter()

    async def down() -> None:
        while True:
            if not raw.writable.is_set():
                async with asyncio.timeout(SEND_STALL_S):  # not wait_for: no task per wait
                    await raw.writable.wait()
            chunk = await reader.read(DOWN_CHUNK)
            if not chunk:
                return  # viser closed the connection
            data, controls = splitter.feed(chunk)
            if data and not raw.send_frames(data):
                return  # the client is gone
            for opcode, payload in controls:
                if opcode == passthrough.Opcode.PING:
                    writer.write(passthrough.pong(payload))
                elif opcode == passthrough.Opcode.CLOSE:
                    return

    async def up() -> None:
        while True:
            msg = await ws.receive()
            if msg["type"] == "websocket.disconnect":
                return
            data = msg.get("bytes")
            writer.write(passthrough.client_frame(data if data is not None else msg.get("text", "")))
            await writer.drain()

    tasks = [asyncio.create_task(t()) for t in (down, up)]
    try:
        done, _ = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        for t in done:
            exc = t.exception()
            if isinstance(exc, TimeoutError):
                log.warning("viewer client stopped reading for %.0f s: disconnected",
                            SEND_STALL_S)
            elif isinstance(exc, passthrough.ProtocolError):
                log.error("viewer upstream: %s; disconnected", exc)
    finally:
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        # Abort, not a close handshake: the upstream may be paused (its reader stopped with
        # the stalled client), so viser's close reply could never arrive. viser sees the
        # connection drop at once and runs its disconnect hooks (the drag ends).
        writer.transport.abort()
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
        role = role_of(ws.scope)
        as_role = {ROLE_HEADER: role or ""}
        if worker is None:
            await proxy_viewer_socket(ws, url, {UPSTREAM_HEADER: secret, **who, **as_role})
        elif worker.upstream:  # straight to the child's viser: its front would only relay
            await proxy_viewer_socket(ws, worker.upstream,
                                      {UPSTREAM_HEADER: pool.upstream_secret, **who, **as_role})
        else:  # a child that has not said where its viser is: through its front
            await proxy_viewer_socket(ws, worker.url.replace("http", "ws", 1),
                                      {**pool.headers(role), **who})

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
