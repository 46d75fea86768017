"""Class mode's lecturer routes (``tissue serve --mode class``; the lecturer's admin token only):

- ``GET /api/class``: the lecturer's session and every student's tab / session (watching or
  forked, spring k's, dragging, frame rate), at most ``MAX_ROWS`` rows, rebuilt at most every
  ``TABLE_EVERY_S`` (:meth:`tissue_app.runtime.classroom.Classroom.table`);
- ``POST /api/class/push``: a parameter patch (the scene schema's tables, as
  ``PATCH /api/params``) or a scene for the lecturer's and every student's session; a refused
  value changes nothing and is a 422 naming the field;
- ``POST /api/class/reset``: every student's session back to the lecturer's tissue now;
- ``GET /class``: the lecturer's page (``static/class.html``) polling ``GET /api/class``.

A student (the class token) gets 403, another mode's server 404. The body limit of every
route (:class:`tissue_app.web.api.limits.BodySizeLimit`, 1 MiB) bounds a push.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Request
from fastapi.responses import FileResponse
from pydantic import BaseModel, ConfigDict, Field

from tissue.scene import builtin_scene_names, resolve_scene
from tissue.texture import STATIC_PATH
from tissue_app.web.api import schemas as s
from tissue_app.web.gateway import role_of

CLASS_PAGE = STATIC_PATH / "class.html"


class ClassPush(BaseModel):
    """What the lecturer pushes to every session: ``params`` (partial scene tables, as
    ``PATCH /api/params``) or ``scene`` (a built-in name or a file under the data
    directory, as ``POST /api/scene``); exactly one of them."""

    model_config = ConfigDict(extra="forbid")
    params: s.ParamsPatch | None = None
    scene: Annotated[str, Field(min_length=1, max_length=256)] | None = None


class ClassDone(BaseModel):
    sessions: list[str] = Field(description="the sessions changed (the lecturer's is default)")


def _classroom(request: Request):
    ctx = request.app.state.ctx
    if getattr(ctx, "classroom", None) is None:
        raise HTTPException(status_code=404, detail="not a class: start the server with "
                            "--mode class")
    if role_of(request.scope) != "admin":
        raise HTTPException(status_code=403, detail="the lecturer's (the admin token) only")
    return ctx, ctx.classroom


def build_class_router(resolve_scene_request: Callable[[Any, str], str],
                       check_scene_files: Callable[[Any, Any, str], None]) -> APIRouter:
    """The class routes; ``resolve_scene_request`` / ``check_scene_files``: what
    ``POST /api/scene`` uses to keep a pushed scene inside the built-ins and the data
    directory."""
    errors = {400: {"model": s.ErrorBody}, 403: {"model": s.ErrorBody},
              404: {"model": s.ErrorBody}, 413: {"model": s.ErrorBody}}
    r = APIRouter(responses=errors)

    @r.get("/api/class", response_model=dict[str, Any])
    def table(request: Request):
        """The lecturer's session and every student's tab or session (the same answer for
        ``refresh_s`` seconds)."""
        return _classroom(request)[1].table()

    @r.post("/api/class/push", response_model=ClassDone,
            responses={422: {"model": s.ErrorBody}})
    def push(body: ClassPush, request: Request):
        """Parameters or a scene for the lecturer's and every student's session (through
        each one's simulation thread); a refused value changes nothing (422 naming it)."""
        ctx, room = _classroom(request)
        if (body.params is None) == (body.scene is None):
            raise HTTPException(status_code=422, detail="push: give exactly one of params "
                                "(scene tables) or scene (a name)")
        if body.scene is not None:
            spec = resolve_scene_request(ctx, body.scene)
            if spec not in builtin_scene_names():
                check_scene_files(ctx, resolve_scene(spec), f"scene {body.scene!r}")
            return ClassDone(sessions=room.push_scene(spec))
        patch = body.params.to_patch()
        src = ((patch.get("geometry") or {}).get("base_surface") or {}).get("source")
        if isinstance(src, str):  # the file guard of PATCH /api/params
            probe = room.lecturer.loop.simulation.scene.model_copy(deep=True)
            probe.geometry.base_surface.source = src
            check_scene_files(ctx, probe, "params")
        return ClassDone(sessions=room.push_params(patch))

    @r.post("/api/class/reset", response_model=ClassDone)
    def reset(request: Request):
        """Every student's session back to the lecturer's tissue now: its parameters,
        positions, velocities and loads (drags ended)."""
        return ClassDone(sessions=_classroom(request)[1].reset())

    @r.get("/class", include_in_schema=False)
    def page(request: Request):
        _classroom(request)
        return FileResponse(CLASS_PAGE, media_type="text/html",
                            headers={"Cache-Control": "no-store"})

    return r
