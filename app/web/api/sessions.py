"""``/api/sessions``: list, create and release sessions, and every session route under
``/api/sessions/{id}/...`` (the same handlers as today's ``/api/...``, which act on the
``default`` session).

The session-scoped routes are :func:`tissue_app.web.api.app.build_router` with a dependency
that resolves ``{session_id}`` to an :class:`~tissue_app.web.context.AppContext` whose
``session`` is that session (404 when unknown); every such call counts as use for the idle
clock. ``GET /api/ready`` answers 503 when this replica cannot take another session (a
balancer's readiness probe).

Who may do what (the roles of :class:`tissue_app.web.gateway.Policy`):

- the lecturer (role "admin": the admin token, or no token at all on a loopback server)
  lists, reads, drives and ends every session, and the ``default`` one behind ``/api/...``;
- a student (role "user": the class token) creates sessions of their own (``POST`` answers
  the ``id`` and a ``key``), uses a session only as its owner (``X-Session-Key: KEY``, or
  the browser whose tab made it) and lists only their own; another's session is a 404, as
  if it did not exist. In private mode ``/api/...`` (the default session) is the
  lecturer's: 403. Creation is bounded per client address (:data:`CREATE_BURST`, then one
  per :data:`CREATE_EVERY_S`; the live count by ``--sessions-per-client``).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Annotated

from fastapi import APIRouter, Depends, Header, HTTPException, Path, Request
from fastapi.responses import JSONResponse

from tissue_app.web.api import schemas as s
from tissue_app.web.connections import RateLimiter
from tissue_app.web.context import AppContext
from tissue_app.web.gateway import client_of, owner_of, role_of

#: routes that read about the server, not use a session (a probe must not wake one)
UNTOUCHED = ("/api/health", "/api/ready", "/api/sessions", "/api/scenes")
#: routes about the server that a student may use in private mode (not the default session)
SERVER_ROUTES = (*UNTOUCHED, "/api/calibrate")
#: session creations per client address: this many at once, then one per ``CREATE_EVERY_S``
CREATE_BURST = 4
CREATE_EVERY_S = 10.0
#: the header that proves ownership of a session made by POST /api/sessions
KEY_HEADER = "x-session-key"


def counts(ctx: AppContext) -> tuple[int, int, bool]:
    """(sessions, max_sessions, accepting) of this server: its process and its workers'."""
    m, pool = ctx.sessions, ctx.workers
    n, most, ok = m.count(), m.max_sessions, m.accepting
    if pool is not None:
        wn, wmost, wok = pool.totals()
        n, most, ok = n + wn, most + wmost, ok or wok
    return n, most, ok


def is_admin(request: Request) -> bool:
    return role_of(request.scope) == "admin"


def session_key(request: Request) -> str | None:
    key = request.headers.get(KEY_HEADER)
    return key if key is not None and len(key) <= 128 else None


def all_sessions(ctx: AppContext, request: Request) -> list[dict]:
    """The summaries of the sessions the caller may see (the lecturer: all; a student:
    their own): this process's, then each live worker's (``GET /api/sessions`` of its
    front, with the caller's role and identity; a worker that does not answer is left out)."""
    admin = is_admin(request)
    out = ctx.sessions.list(owner_of(request.scope), session_key(request), everyone=admin)
    pool = ctx.workers
    for w in pool.workers if pool is not None else ():
        r = pool.call(w, "GET", "api/sessions", timeout=5.0, scope=request.scope,
                      headers=_key_header(request)) if w.alive else None
        try:
            theirs = r.json() if r is not None else []
        except ValueError:
            continue
        # a worker's own "default" session is reachable by nobody (/api/... is ours)
        out += [e for e in theirs if e.get("id") != "default"]
    return out


def _key_header(request: Request) -> dict[str, str]:
    key = session_key(request)
    return {"X-Session-Key": key} if key is not None else {}


def health_sessions(ctx: AppContext, detail: bool = True) -> dict:
    """The session part of ``GET /api/health``: mode, how many sessions (every process of
    a ``--workers`` server), ``accepting``, and with ``detail`` (the lecturer) this
    process's sessions' load and ids (``GET /api/sessions`` lists every process's)."""
    m = ctx.sessions
    if m is None:
        return {}
    n, most, ok = counts(ctx)
    return {"mode": m.mode, "sessions": n, "max_sessions": most,
            "accepting": ok, "session_load": m.list() if detail else []}


def _manager(request: Request):
    m = request.app.state.ctx.sessions
    if m is None:
        raise HTTPException(status_code=404, detail="this server has a single session "
                            "(no session manager): use /api/... directly")
    return m


def session_context(request: Request) -> AppContext:
    """The AppContext a route acts on: the server's (default session), or under
    ``/api/sessions/{session_id}/...`` a copy whose ``session`` is that one (404 when
    unknown). Such a call counts as use for the session's idle clock."""
    ctx: AppContext = request.app.state.ctx
    sid = request.path_params.get("session_id")
    path = request.url.path
    if sid is None:
        if ctx.sessions is not None and ctx.sessions.mode in ("private", "class") and \
                not is_admin(request) and not path.startswith(SERVER_ROUTES):
            raise HTTPException(status_code=403, detail=(
                f"{path}: in {ctx.sessions.mode} mode /api/... is the lecturer's session; make your own "
                "with POST /api/sessions and use /api/sessions/{id}/... with the header "
                "X-Session-Key: {key} from its answer"))
        if ctx.sessions is not None and not path.startswith(UNTOUCHED):
            ctx.sessions.default.touch()  # /api/...: the default session is used (and woken)
        return ctx
    entry = _manager(request).get(sid, touch=False)
    if entry is None or not (is_admin(request) or entry.owned_by(owner_of(request.scope),
                                                                 session_key(request))):
        raise HTTPException(status_code=404, detail=f"no session {sid!r} of yours (it may "
                            "have been released for idleness; send its X-Session-Key); "
                            "GET /api/sessions lists yours")
    entry.touch()
    return dataclasses.replace(ctx, loop=entry.loop,
                               screenshot_png=ctx.screenshot_png if entry.id == "default"
                               else None)


async def _session_path(
        session_id: Annotated[str, Path(max_length=64)],
        x_session_key: Annotated[str | None, Header(
            max_length=128, description="the key POST /api/sessions answered (not needed by "
            "the lecturer, nor by the browser whose tab made the session)")] = None) -> None:
    """Declares ``{session_id}`` and ``X-Session-Key`` for the OpenAPI schema (resolved by
    :func:`session_context`)."""


def build_sessions_router(session_routes: Callable[..., APIRouter]) -> APIRouter:
    """``/api/sessions`` and ``/api/ready``, plus ``session_routes`` (the per-session
    router builder) mounted under ``/api/sessions/{session_id}``. The token (when the
    server has one) is checked before any of them by :class:`tissue_app.web.gateway.Guard`."""
    # every route may answer 400 (a body that is not JSON) and 413 (a body over the limit),
    # and 404: an unknown (or released) session, or a server without a session manager
    r = APIRouter(prefix="/api", responses={400: {"model": s.ErrorBody},
                                            404: {"model": s.ErrorBody},
                                            413: {"model": s.ErrorBody}})

    @r.get("/ready", response_model=s.Ready, responses={503: {"model": s.Ready}})
    async def ready(request: Request):
        ctx = request.app.state.ctx
        if ctx.sessions is None:
            return s.Ready(accepting=True, sessions=1, max_sessions=1)
        n, most, ok = counts(ctx)
        body = s.Ready(accepting=ok, sessions=n, max_sessions=most)
        if not body.accepting:
            return JSONResponse(status_code=503, content=body.model_dump())
        return body

    creations = RateLimiter(CREATE_BURST, 1.0 / CREATE_EVERY_S)

    @r.get("/sessions", response_model=list[s.SessionLoad])
    def list_sessions(request: Request):
        """The lecturer: every session; a student: their own."""
        _manager(request)
        return all_sessions(request.app.state.ctx, request)

    @r.post("/sessions", response_model=s.SessionCreated, status_code=201,
            responses={429: {"model": s.ErrorBody}, 503: {"model": s.ErrorBody}})
    def create_session(request: Request):
        """A new session of the caller's (REST only until a client drives it): 201 with its
        ``id`` and ``key`` (send it as ``X-Session-Key`` on the session's routes), 503 when
        the server runs ``--max-sessions`` already, 429 when this address made too many."""
        from tissue_app.runtime.sessions import ClientLimitError, SessionLimitError

        m = _manager(request)
        admin, client = is_admin(request), client_of(request.scope)
        if not admin and not creations.take(client):
            wait = max(1, math.ceil(creations.retry_after(client)))
            raise HTTPException(status_code=429, headers={"Retry-After": str(wait)}, detail=(
                f"this address ({client}) made {CREATE_BURST} sessions in a short while; "
                f"one more every {CREATE_EVERY_S:g} s (try again in {wait} s)"))
        pool = request.app.state.ctx.workers
        worker = pool.pick() if pool is not None else None
        if worker is not None:  # a worker process has more room: it makes the session
            r = pool.call(worker, "POST", "api/sessions", timeout=60.0, scope=request.scope)
            if r is None:
                raise HTTPException(status_code=503, detail=f"worker {worker.index} did not answer",
                                    headers={"Retry-After": "5"})
            if r.status_code != 201:
                try:
                    detail = r.json().get("detail")
                except ValueError:  # not the worker's JSON error body
                    detail = r.text
                raise HTTPException(status_code=r.status_code, detail=detail)
            return r.json()
        try:
            entry = m.create(origin="rest", owner=owner_of(request.scope),
                             client=None if admin else client)
        except ClientLimitError as exc:
            raise HTTPException(status_code=429, detail=str(exc),
                                headers={"Retry-After": "30"}) from None
        except SessionLimitError as exc:
            raise HTTPException(status_code=503, detail=str(exc),
                                headers={"Retry-After": "30"}) from None
        return {**entry.summary(m.mode), "key": entry.key}

    @r.delete("/sessions/{session_id}", status_code=204,
              responses={404: {"model": s.ErrorBody}, 409: {"model": s.ErrorBody}})
    def delete_session(session_id: Annotated[str, Path(max_length=64)], request: Request,
                       _key: Annotated[None, Depends(_session_path)] = None):
        """End a session: the lecturer any, a student their own (404 for another's)."""
        m = _manager(request)
        admin = is_admin(request)
        entry = m.get(session_id, touch=False)
        if entry is None or not (admin or entry.owned_by(owner_of(request.scope),
                                                         session_key(request))):
            raise HTTPException(status_code=404, detail=f"no session {session_id!r} of yours")
        try:
            m.delete(session_id, "ended by the lecturer" if admin else "ended by its owner")
        except ValueError as exc:
            raise HTTPException(status_code=409, detail=str(exc)) from None

    r.include_router(session_routes(prefix="/sessions/{session_id}", server_routes=False,
                                    dependencies=[Depends(_session_path)]))
    return r
