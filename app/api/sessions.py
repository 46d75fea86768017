"""``/api/sessions``: list, create and release sessions, and every session route under
``/api/sessions/{id}/...`` (the same handlers as today's ``/api/...``, which act on the
``default`` session).

The session-scoped routes are :func:`tissue_app.api.app.build_router` with a dependency
that resolves ``{session_id}`` to an :class:`~tissue_app.context.AppContext` whose
``session`` is that session (404 when unknown); every such call counts as use for the idle
clock. ``GET /api/ready`` answers 503 when this replica cannot take another session (a
balancer's readiness probe).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Annotated

from fastapi import APIRouter, Depends, HTTPException, Path, Request
from fastapi.responses import JSONResponse

from tissue_app.api import schemas as s
from tissue_app.context import AppContext

#: routes that read about the server, not use a session (a probe must not wake one)
UNTOUCHED = ("/api/health", "/api/ready", "/api/sessions", "/api/scenes")


def counts(ctx: AppContext) -> tuple[int, int, bool]:
    """(sessions, max_sessions, accepting) of this server: its process and its workers'."""
    m, pool = ctx.sessions, ctx.workers
    n, most, ok = m.count(), m.max_sessions, m.accepting
    if pool is not None:
        wn, wmost, wok = pool.totals()
        n, most, ok = n + wn, most + wmost, ok or wok
    return n, most, ok


def all_sessions(ctx: AppContext) -> list[dict]:
    """Every session's summary: this process's, then each live worker's (``GET
    /api/sessions`` of its front; a worker that does not answer is left out)."""
    out = ctx.sessions.list()
    pool = ctx.workers
    for w in pool.workers if pool is not None else ():
        r = pool.call(w, "GET", "api/sessions", timeout=5.0) if w.alive else None
        try:
            theirs = r.json() if r is not None else []
        except ValueError:
            continue
        # a worker's own "default" session is reachable by nobody (/api/... is ours)
        out += [e for e in theirs if e.get("id") != "default"]
    return out


def health_sessions(ctx: AppContext, detail: bool = True) -> dict:
    """The session part of ``GET /api/health``: mode, how many sessions (every process of
    a ``--workers`` server), ``accepting``, and with ``detail`` (an authenticated caller)
    this process's sessions' load and ids (``GET /api/sessions`` lists every process's)."""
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
    if sid is None:
        if ctx.sessions is not None and not request.url.path.startswith(UNTOUCHED):
            ctx.sessions.default.touch()  # /api/...: the default session is used (and woken)
        return ctx
    entry = _manager(request).get(sid)
    if entry is None:
        raise HTTPException(status_code=404, detail=f"no session {sid!r} (it may have been "
                            "released for idleness); GET /api/sessions lists them")
    return dataclasses.replace(ctx, session=entry.session,
                               screenshot_png=ctx.screenshot_png if entry.id == "default"
                               else None)


async def _session_path(session_id: Annotated[str, Path(max_length=64)]) -> None:
    """Declares ``{session_id}`` for the OpenAPI schema (resolved by :func:`session_context`)."""


def build_sessions_router(session_routes: Callable[..., APIRouter]) -> APIRouter:
    """``/api/sessions`` and ``/api/ready``, plus ``session_routes`` (the per-session
    router builder) mounted under ``/api/sessions/{session_id}``. The token (when the
    server has one) is checked before any of them by :class:`tissue_app.front.Guard`."""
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

    @r.get("/sessions", response_model=list[s.SessionLoad])
    def list_sessions(request: Request):
        _manager(request)
        return all_sessions(request.app.state.ctx)

    @r.post("/sessions", response_model=s.SessionLoad, status_code=201,
            responses={503: {"model": s.ErrorBody}})
    def create_session(request: Request):
        """A new session (REST only until a client drives it): 201 with its id, 503 when
        the server runs ``--max-sessions`` already."""
        from tissue_app.sessions import SessionLimitError

        m = _manager(request)
        pool = request.app.state.ctx.workers
        worker = pool.pick() if pool is not None else None
        if worker is not None:  # a worker process has more room: it makes the session
            r = pool.call(worker, "POST", "api/sessions", timeout=60.0)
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
            entry = m.create(origin="rest")
        except SessionLimitError as exc:
            raise HTTPException(status_code=503, detail=str(exc),
                                headers={"Retry-After": "30"}) from None
        return entry.summary(m.mode)

    @r.delete("/sessions/{session_id}", status_code=204,
              responses={404: {"model": s.ErrorBody}, 409: {"model": s.ErrorBody}})
    def delete_session(session_id: str, request: Request):
        m = _manager(request)
        try:
            found = m.delete(session_id)
        except ValueError as exc:
            raise HTTPException(status_code=409, detail=str(exc)) from None
        if not found:
            raise HTTPException(status_code=404, detail=f"no session {session_id!r}")

    r.include_router(session_routes(prefix="/sessions/{session_id}", server_routes=False,
                                    dependencies=[Depends(_session_path)]))
    return r
