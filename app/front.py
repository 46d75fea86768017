"""The public front: one ASGI app (FastAPI) on ``--host:--port`` for the REST API and the viewer.

Design (README "Exposure"): viser 1.1.1 has no authentication hook, so it listens on
127.0.0.1 on a port of its own and this app stands in front of it:

- ``/api/...``, ``/docs``, ``/openapi.json``: the REST API (:mod:`tissue_app.api.app`);
- every other ``GET``: viser's bundled client files, read from the installed wheel
  (``viser/client/build``; the same files viser's own HTTP handler serves);
- a websocket on any path: proxied to viser's websocket (:func:`proxy_viewer_socket`).

:class:`Guard` checks every request and websocket handshake *before* any of that runs:

1. exactly one ``Host`` header, and it names this server (:func:`allowed_hosts`): a
   DNS-rebound name (``evil.example`` resolving to 127.0.0.1) is refused;
2. ``Origin``, when present, is this server's own origin (``http(s)://`` + the Host);
3. with a token set, the token: ``Authorization: Bearer T`` (or ``X-Tissue-Token: T``), or
   the HttpOnly, SameSite=Strict cookie that ``GET /?token=T`` sets before redirecting to
   the same URL without the token. Compared with :func:`hmac.compare_digest`.

``GET /api/health`` and ``GET /api/ready`` need no token (container health checks, a
balancer's readiness probe); health shows the scene name and the sessions' ids only to an
authenticated caller. Without a token (loopback only) checks 1 and 2 still apply.

Refusals: HTTP 400 (Host), 403 (Origin), 401 (token; a browser asking for a page gets a
small login form); a refused websocket handshake is answered 403 and nothing is proxied.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import hmac
import html
import ipaddress
import logging
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import parse_qsl, urlencode, urlsplit

from fastapi import WebSocket

log = logging.getLogger("tissue.front")

COOKIE_NAME = "tissue_session"
TOKEN_PARAM = "token"
#: Paths that answer without the token (they show no scene data to an unauthenticated caller).
PUBLIC_PATHS = frozenset({"/api/health", "/api/ready"})
#: Header the front sends upstream; viser drops websocket connections without it.
UPSTREAM_HEADER = "X-Tissue-Upstream"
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


def _loopback(name: str) -> bool:
    if name == "localhost":
        return True
    try:
        return ipaddress.ip_address(name.strip("[]")).is_loopback
    except ValueError:
        return False


def _ip_literal(name: str) -> bool:
    try:
        ipaddress.ip_address(name.strip("[]"))
        return True
    except ValueError:
        return False


def allowed_hosts(bind_host: str, port: int, extra: Iterable[str] = ()) -> frozenset[str]:
    """The ``Host`` header values this server answers to (lower case, ``name:port``).

    The bound host, 127.0.0.1 / localhost / [::1] with the port, and every ``extra``
    name (``--allow-host``) both bare (as a reverse proxy on port 80/443 sends it) and
    with the port. A wildcard bind (0.0.0.0 / ::) additionally accepts any IP literal
    with the port (see :meth:`Policy.host_ok`): an IP cannot be DNS-rebound."""
    names = {"127.0.0.1", "localhost", "[::1]"}
    if bind_host not in ("0.0.0.0", "::", ""):
        names.add(f"[{bind_host}]" if ":" in bind_host else bind_host)
    out = {f"{n}:{port}".lower() for n in names}
    for name in extra:
        n = name.strip().lower()
        if n:
            out.add(n)
            if not n.rsplit(":", 1)[-1].isdigit() or n.endswith("]"):
                out.add(f"{n}:{port}")
    return frozenset(out)


@dataclass(frozen=True)
class Policy:
    """What :class:`Guard` enforces. ``hosts=None`` skips the Host check (in-process
    test clients only: :class:`tissue_app.server.TissueServer` always sets it)."""

    token: str | None = None
    hosts: frozenset[str] | None = None
    port: int = 0
    wildcard: bool = False

    @property
    def cookie_value(self) -> str:
        """The cookie's value: an HMAC of the token (the token itself never sits in it)."""
        assert self.token is not None
        return hmac.new(self.token.encode(), b"tissue viewer cookie", hashlib.sha256).hexdigest()

    def host_ok(self, host: str) -> bool:
        if self.hosts is None:
            return True
        host = host.lower()
        if host in self.hosts:
            return True
        name, _, port = host.rpartition(":")
        return self.wildcard and port == str(self.port) and _ip_literal(name)

    def authenticated(self, headers: dict[str, str], cookies: dict[str, str]) -> bool:
        if self.token is None:
            return True
        given = headers.get("x-tissue-token")
        auth = headers.get("authorization", "")
        if auth.lower().startswith("bearer "):
            given = auth[7:].strip()
        if given is not None:
            return hmac.compare_digest(given.encode(), self.token.encode())
        cookie = cookies.get(COOKIE_NAME)
        return cookie is not None and hmac.compare_digest(cookie.encode(),
                                                          self.cookie_value.encode())


def _headers(scope) -> tuple[dict[str, str], int]:
    """(lower-cased header dict, number of Host headers) of an ASGI scope."""
    out: dict[str, str] = {}
    n_host = 0
    for k, v in scope.get("headers", ()):
        key = k.decode("latin-1").lower()
        n_host += key == "host"
        out[key] = v.decode("latin-1")
    return out, n_host


def _cookies(header: str) -> dict[str, str]:
    out = {}
    for part in header.split(";"):
        k, sep, v = part.strip().partition("=")
        if sep:
            out[k] = v
    return out


def is_authenticated(request) -> bool:
    """Whether a request (Starlette) carried the token; for handlers on public paths."""
    return bool(request.scope.get("tissue_authenticated", False))


LOGIN_PAGE = """<!doctype html><html><head><meta charset="utf-8"><title>tissue: token</title>
<style>body{{font:16px sans-serif;max-width:32em;margin:4em auto}}input{{font-size:1em}}</style>
</head><body><h1>Heart soft-tissue viewer</h1><p>{message}</p>
<form method="get" action="{action}"><label>Token <input type="password" name="token"
autofocus></label> <button>Open the viewer</button></form>
<p><small>Or open <code>/?token=...</code> once; the browser then keeps an HttpOnly cookie.
</small></p></body></html>"""


class Guard:
    """ASGI middleware applying :class:`Policy` to every HTTP request and websocket."""

    def __init__(self, app, policy: Policy) -> None:
        self.app = app
        self.policy = policy

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] not in ("http", "websocket"):
            return await self.app(scope, receive, send)
        headers, n_host = _headers(scope)
        p = self.policy
        host = headers.get("host", "")
        origin = headers.get("origin")
        if p.hosts is not None and (n_host != 1 or not p.host_ok(host)):
            return await self._refuse(scope, receive, send, 400, f"unknown Host {host!r}"
                                      if n_host == 1 else "expected exactly one Host header")
        if origin is not None and urlsplit(origin).netloc.lower() != host.lower() or \
                origin is not None and urlsplit(origin).scheme not in ("http", "https"):
            log.warning("refused a %s from origin %s", scope["type"], origin)
            return await self._refuse(scope, receive, send, 403, f"origin {origin} refused")
        query = dict(parse_qsl(scope.get("query_string", b"").decode("latin-1"),
                               keep_blank_values=True))
        path = scope.get("path", "")
        if scope["type"] == "http" and TOKEN_PARAM in query and p.token is not None:
            return await self._login(scope, receive, send, query)
        authed = p.authenticated(headers, _cookies(headers.get("cookie", "")))
        scope["tissue_authenticated"] = authed
        if not authed and path not in PUBLIC_PATHS:
            return await self._refuse(scope, receive, send, 401, "missing or wrong token")
        return await self.app(scope, receive, send)

    async def _login(self, scope, receive, send, query: dict[str, str]) -> None:
        """``GET /?token=T``: set the cookie and redirect to the URL without the token."""
        from fastapi.responses import RedirectResponse

        given = query.pop(TOKEN_PARAM)
        if not hmac.compare_digest(given.encode(), self.policy.token.encode()):
            return await self._refuse(scope, receive, send, 401, "wrong token")
        qs = urlencode(query, safe=",")
        resp = RedirectResponse(scope.get("path", "/") + (f"?{qs}" if qs else ""), 303)
        resp.set_cookie(COOKIE_NAME, self.policy.cookie_value, httponly=True, samesite="strict",
                        path="/")
        await resp(scope, receive, send)

    async def _refuse(self, scope, receive, send, status: int, detail: str) -> None:
        from fastapi.responses import HTMLResponse, JSONResponse

        if scope["type"] == "websocket":
            # Before accept: the server answers the handshake with HTTP 403.
            await send({"type": "websocket.close", "code": 1008, "reason": detail[:100]})
            return
        path = scope.get("path", "")
        wants_page = status == 401 and not path.startswith("/api/") and \
            b"text/html" in dict(scope.get("headers", ())).get(b"accept", b"")
        if wants_page:
            resp = HTMLResponse(LOGIN_PAGE.format(message=html.escape(
                "This viewer needs its token." if detail.startswith("missing") else
                "Wrong token."), action=html.escape(path or "/")), status_code=401)
        else:
            resp = JSONResponse({"detail": detail}, status_code=status)
        await resp(scope, receive, send)


# --------------------------------------------------------------------- the viewer routes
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
            if isinstance(msg, bytes):
                await asyncio.wait_for(ws.send_bytes(msg), SEND_STALL_S)
            else:
                await asyncio.wait_for(ws.send_text(msg), SEND_STALL_S)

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
    :class:`tissue_app.workers.WorkerPool`, whose :meth:`~WorkerPool.pick` may send a new
    viewer to a worker process's front instead."""
    from fastapi.staticfiles import StaticFiles

    url = f"ws://127.0.0.1:{upstream_port}/"

    async def socket(ws: WebSocket) -> None:
        worker = pool.pick() if pool is not None else None
        if worker is None:
            await proxy_viewer_socket(ws, url, {UPSTREAM_HEADER: secret})
        else:
            await proxy_viewer_socket(ws, worker.url.replace("http", "ws", 1), pool.headers())

    api.add_api_websocket_route("/{path:path}", socket)
    api.mount("/", StaticFiles(directory=viser_client_dir(), html=True))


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
