"""Forwarding a worker session's REST routes to the worker process that runs it.

A ``--workers N`` server's sessions ``wK-...`` live in child K (:mod:`tissue_app.runtime.workers`);
:class:`WorkerRoutes` sits inside the gateway and forwards their routes, by name, to that child.
"""

from __future__ import annotations

import asyncio
import logging

from tissue_app.runtime.workers import WorkerPool, worker_of

log = logging.getLogger("tissue.workers")

#: a call forwarded to a child gets this long to answer (s), unless ``ROUTE_TIMEOUT_S`` names
#: its route
FORWARD_TIMEOUT_S = 5.0
#: routes that legitimately take longer (s): a step runs up to the API's 60 s budget plus
#: its last slice; loading a scene or a PATCH that rebuilds the model builds a simulation;
#: an export waits for a slot and encodes the file
ROUTE_TIMEOUT_S = {"step": 75.0, "scene": 30.0, "params": 30.0, "mesh": 15.0}
#: forwarded calls in flight at once (all children together); one more gets 429 at once
MAX_FORWARDS = 16
#: the per-session routes a worker session forwards, by name (and ``DELETE`` of the session
#: itself); anything else under a worker session's id is a 404
SESSION_ROUTES = frozenset({"state", "params", "forces", "step", "reset", "playback",
                            "scene", "mesh"})
#: HTTP methods a forwarded call may have (the child's routes answer 405 for the others)
FORWARD_METHODS = frozenset({"GET", "HEAD", "POST", "PUT", "PATCH", "DELETE"})
#: the child's request headers forwarded as they are (with the caller's identity headers)
FORWARD_HEADERS = (b"content-type", b"accept")
#: a forwarded ``X-Session-Key`` longer than this is dropped (no key the server makes is)
MAX_KEY_CHARS = 128
#: the child's response headers passed back
ANSWER_HEADERS = ("content-type", "content-disposition", "retry-after", "allow")


def _json(status: int, detail: str, headers: dict[str, str] | None = None):
    from fastapi.responses import JSONResponse

    return JSONResponse({"detail": detail}, status_code=status, headers=headers)


class WorkerRoutes:
    """ASGI middleware (inside the Guard): the routes of a worker session
    (``/api/sessions/wK-XXXXXXXX[/ROUTE]``) go to child K's front; everything else to the app.

    The id must match :data:`SESSION_ID_RE` and ROUTE be one of :data:`SESSION_ROUTES`
    (the session itself: ``DELETE`` only), else 404 (any ``/api/sessions/X`` with X not a
    session id included: no path of the caller's reaches a child). The body is read in
    full before the call takes a forwarding slot (a client that sends headers and no body
    holds no slot; the front's BodySizeLimit answers 408 / 413). Forwarded: the method,
    the query, the body, ``content-type``, ``accept``, ``X-Session-Key`` (up to
    ``MAX_KEY_CHARS``) and the caller's identity and role's token
    (:meth:`WorkerPool.upstream_headers`). A child whose process ended and is being
    restarted, one starting (it restores its sessions first), or one whose last status read
    failed: 503 with Retry-After; one given up (it died too often): 404; one that does not
    answer within the route's timeout: 503 naming it."""

    def __init__(self, app, pool: WorkerPool, max_forwards: int = MAX_FORWARDS) -> None:
        self.app = app
        self.pool = pool
        self.max_forwards = max_forwards
        self.in_flight = 0  # forwarded calls not answered yet (one event loop: no lock)
        self._http = None  # the httpx.AsyncClient of this event loop (made on first use)

    async def __call__(self, scope, receive, send) -> None:
        path = scope.get("path", "")
        prefix = "/api/sessions/"
        if scope["type"] != "http" or not path.startswith(prefix):
            return await self.app(scope, receive, send)
        sid, sep, route = path[len(prefix):].partition("/")
        k = worker_of(sid)
        if k is None:
            return await _json(404, f"no session {sid[:80]!r}: a session id is 'default' or "
                               "like 1a2b3c4d / w1-1a2b3c4d (GET /api/sessions lists "
                               "yours)")(scope, receive, send)
        if k == 0:
            return await self.app(scope, receive, send)
        if sep and route not in SESSION_ROUTES:
            return await _json(404, f"no route {route[:80]!r} of session {sid}; a session has "
                               f"{', '.join(sorted(SESSION_ROUTES))}")(scope, receive, send)
        method = scope.get("method", "GET")
        if route == "" and method != "DELETE" or method not in FORWARD_METHODS:
            allow = "DELETE" if route == "" else "GET, POST, PATCH, DELETE"
            return await _json(405, f"{method} is not a method of /api/sessions/{sid}"
                               + (f"/{route}" if route else ""), {"Allow": allow}
                               )(scope, receive, send)
        body = await self._body(receive)
        if body is None:
            return None  # the client went away, or the body limit answered it already
        if self.in_flight >= self.max_forwards:
            return await _json(429, f"{self.in_flight} calls to worker sessions are in flight "
                               f"(at most {self.max_forwards}); retry shortly",
                               {"Retry-After": "1"})(scope, receive, send)
        self.in_flight += 1
        try:
            resp = await self._forward(scope, k, sid, route, body)
        finally:
            self.in_flight -= 1
        await resp(scope, receive, send)

    @staticmethod
    async def _body(receive) -> bytes | None:
        """The whole request body, or None when the client disconnected first."""
        chunks = []
        while True:
            msg = await receive()
            if msg["type"] == "http.disconnect":
                return None
            chunks.append(msg.get("body", b""))
            if not msg.get("more_body"):
                return b"".join(chunks)

    def _client(self):

        import httpx

        loop = asyncio.get_running_loop()
        if self._http is None or self._http[0] is not loop:
            self._http = (loop, httpx.AsyncClient(verify=False, limits=httpx.Limits(
                max_connections=self.max_forwards, max_keepalive_connections=4)))
        return self._http[1]

    async def _forward(self, scope, k: int, sid: str, route: str, body: bytes):
        """The child's answer to the call, or the error response standing in for it."""
        from urllib.parse import parse_qsl

        import httpx
        from fastapi.responses import Response

        w = self.pool.worker(k)
        if w is not None and self.pool.restarting(w):
            return _json(503, f"worker {k} is restarting; its sessions come back within "
                         "seconds (from rest); retry shortly", {"Retry-After": "2"})
        if w is None or w.exited:
            return _json(404, f"no session {sid!r}: its worker process "
                         f"{'ended' if w is not None else 'does not exist'}; GET "
                         "/api/sessions lists yours")
        if not w.url or not w.alive:
            why = "is starting" if not w.url else "did not answer its last status check"
            return _json(503, f"worker {k} {why}; retry shortly", {"Retry-After": "2"})
        headers = {name.decode("latin-1"): value.decode("latin-1")
                   for name, value in scope.get("headers", ()) if name in FORWARD_HEADERS}
        key = dict(scope.get("headers", ())).get(b"x-session-key")
        if key is not None and len(key) <= MAX_KEY_CHARS:
            headers["X-Session-Key"] = key.decode("latin-1")
        query = parse_qsl(scope.get("query_string", b"").decode("latin-1"),
                          keep_blank_values=True)
        url = f"{w.url.rstrip('/')}/api/sessions/{sid}" + (f"/{route}" if route else "")
        timeout = ROUTE_TIMEOUT_S.get(route, FORWARD_TIMEOUT_S)
        try:
            r = await asyncio.wait_for(self._client().request(
                scope["method"], url, params=query, content=body, timeout=timeout,
                headers=self.pool.upstream_headers(scope, headers)), timeout)
        except (TimeoutError, httpx.TimeoutException):
            log.warning("worker %d did not answer %s %s within %g s", k, scope["method"],
                        route or "(session)", timeout)
            return _json(503, f"worker {k} did not answer within {timeout:g} s; retry "
                         "shortly", {"Retry-After": "5"})
        except httpx.HTTPError as exc:
            if w.exited and not self.pool.restarting(w):
                return _json(404, f"no session {sid!r}: its worker process ended")
            return _json(503, f"worker {k} did not answer: {type(exc).__name__}",
                         {"Retry-After": "2"})
        keep = {h: r.headers[h] for h in ANSWER_HEADERS if h in r.headers}
        return Response(r.content, status_code=r.status_code, headers=keep)
