"""Routes of the REST API.

Handlers never run physics: they read the last published frame, or post a
command to the simulation thread (``session.call`` / ``session.post``) and wait
for its answer. User errors become 422 with a message naming the problem;
state-changing calls need the token when the server has one.
"""

from __future__ import annotations

import hmac
import time
from pathlib import Path, PurePosixPath
from typing import Annotated, Literal

from fastapi import APIRouter, Depends, FastAPI, Header, HTTPException, Query, Request
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import JSONResponse, Response

import tissue
from app.api import schemas as s
from app.context import AppContext
from tissue.errors import TissueError
from tissue.scene import builtin_scene_names, resolve_scene

MESH_MEDIA = {
    "glb": "model/gltf-binary",
    "obj": "text/plain",
    "ply": "application/octet-stream",
    "stl": "model/stl",
}


def _ctx(request: Request) -> AppContext:
    return request.app.state.ctx


Ctx = Annotated[AppContext, Depends(_ctx)]


def require_token(
    request: Request,
    authorization: Annotated[str | None, Header()] = None,
    x_tissue_token: Annotated[str | None, Header()] = None,
) -> None:
    """State-changing calls: ``Authorization: Bearer <token>`` or ``X-Tissue-Token``."""
    token = request.app.state.ctx.settings.token
    if token is None:
        return
    given = x_tissue_token
    if authorization and authorization.lower().startswith("bearer "):
        given = authorization[7:].strip()
    if not given or not hmac.compare_digest(given.encode(), token.encode()):
        raise HTTPException(status_code=401, detail="missing or wrong token")


def resolve_scene_request(ctx: AppContext, name: str) -> str:
    """Map a requested scene to something :func:`tissue.scene.resolve_scene` may open.

    Built-in names pass. Anything else must be a relative path inside the
    configured data directory: absolute paths and ``..`` are refused (403),
    as is every file when no data directory is configured.
    """
    if name in builtin_scene_names():
        return name
    data_dir = ctx.settings.data_dir
    pure = PurePosixPath(name.replace("\\", "/"))
    if pure.is_absolute() or Path(name).is_absolute() or ".." in pure.parts or ":" in name:
        raise HTTPException(status_code=403, detail=f"scene {name!r}: only built-in scenes or "
                            "relative paths inside the data directory are allowed")
    if data_dir is None:
        raise HTTPException(
            status_code=422,
            detail=f"unknown scene {name!r}: expected one of {', '.join(builtin_scene_names())} "
            "(the server has no data directory for files)",
        )
    root = data_dir.resolve()
    target = (root / pure).resolve()
    if not target.is_relative_to(root):
        raise HTTPException(status_code=403, detail=f"scene {name!r} is outside the data directory")
    if not target.is_file():
        raise HTTPException(status_code=422, detail=f"scene {name!r}: no such file in the data "
                            "directory")
    return str(target)


def build_router() -> APIRouter:
    r = APIRouter(prefix="/api")
    write = [Depends(require_token)]

    @r.get("/health", response_model=s.Health)
    def health(ctx: Ctx):
        st = ctx.session.stats()
        return s.Health(status="ok", scene=ctx.session.simulation.scene.name,
                        frame_ms_median=st["frame_ms_median"], fps=st["fps"],
                        version=tissue.__version__)

    @r.get("/scenes", response_model=list[s.SceneInfo])
    def scenes():
        out = []
        for name in builtin_scene_names():
            sc = resolve_scene(name)
            out.append(s.SceneInfo(name=name, title=sc.title, description=sc.description))
        return out

    @r.post("/scene", response_model=s.SceneLoaded, dependencies=write,
            responses={422: {"model": s.ErrorBody}, 403: {"model": s.ErrorBody}})
    def load_scene(body: s.SceneRequest, ctx: Ctx):
        spec = resolve_scene_request(ctx, body.name)
        sim = ctx.build_simulation(spec)  # validates; raises TissueError -> 422, old scene stays
        ctx.session.replace_simulation(sim)
        return s.SceneLoaded(**sim.describe())

    @r.get("/state", response_model=s.State)
    def state(ctx: Ctx):
        info = ctx.session.latest()
        return s.State(time=info.time, frame=info.frame, positions=info.positions.tolist(),
                       rest_positions=info.rest_positions.tolist(), residual=info.residual,
                       kinetic_energy=info.kinetic_energy, physics_active=info.physics_active)

    @r.get("/params", response_model=s.Params)
    def get_params(ctx: Ctx):
        return ctx.session.call(lambda sim: sim.params())

    @r.patch("/params", response_model=s.Params, dependencies=write,
             responses={422: {"model": s.ErrorBody}})
    def patch_params(body: s.Params, ctx: Ctx):
        patch = body.model_dump(exclude_none=True)
        return ctx.session.call(lambda sim: sim.update_params(patch))

    @r.get("/forces", response_model=s.Forces)
    def get_forces(ctx: Ctx):
        return {"forces": ctx.session.call(lambda sim: sim.loads())}

    @r.post("/forces", response_model=s.Forces, dependencies=write,
            responses={422: {"model": s.ErrorBody}})
    def add_force(body: s.ForceRequest, ctx: Ctx):
        def apply(sim):
            sim.set_load(body.particle, body.force)
            return sim.loads()

        return {"forces": ctx.session.call(apply)}

    @r.delete("/forces", response_model=s.Forces, dependencies=write)
    def clear_forces(ctx: Ctx):
        def apply(sim):
            sim.clear_loads()
            return sim.loads()

        return {"forces": ctx.session.call(apply)}

    @r.post("/step", response_model=s.StepResult, dependencies=write,
            responses={422: {"model": s.ErrorBody}})
    def step(body: s.StepRequest, ctx: Ctx):
        t0 = time.perf_counter()
        out = ctx.session.call(lambda sim: sim.step(body.steps), timeout=120.0)
        return s.StepResult(steps=body.steps, time=out["time"], residual=out["residual"],
                            wall_seconds=time.perf_counter() - t0)

    @r.post("/reset", response_model=s.Playback, dependencies=write)
    def reset(ctx: Ctx):
        def apply(sim):
            sim.reset()
            return sim.playback()

        return ctx.session.call(apply)

    @r.get("/playback", response_model=s.Playback)
    def get_playback(ctx: Ctx):
        return ctx.session.call(lambda sim: sim.playback())

    @r.post("/playback", response_model=s.Playback, dependencies=write,
            responses={422: {"model": s.ErrorBody}})
    def playback(body: s.PlaybackRequest, ctx: Ctx):
        def apply(sim):
            sim.set_playback(playing=body.playing, frame=body.frame, speed=body.speed)
            return sim.playback()

        return ctx.session.call(apply)

    @r.get("/mesh", responses={200: {"content": {m: {} for m in MESH_MEDIA.values()}}})
    def mesh(ctx: Ctx, format: Literal["glb", "obj", "ply", "stl"] = "glb"):
        data = ctx.session.call(lambda sim: sim.export_bytes(format))
        return Response(content=data, media_type=MESH_MEDIA[format], headers={
            "Content-Disposition": f'attachment; filename="tissue.{format}"'})

    @r.get("/screenshot.png", responses={200: {"content": {"image/png": {}}},
                                         503: {"model": s.ErrorBody}})
    def screenshot(ctx: Ctx, width: Annotated[int, Query(ge=64, le=4096)] = 1280,
                   height: Annotated[int, Query(ge=64, le=4096)] = 800):
        if ctx.screenshot_png is None:
            raise HTTPException(status_code=503, detail="screenshots are not available")
        try:
            png = ctx.screenshot_png(width, height)
        except TimeoutError as exc:
            raise HTTPException(status_code=503, detail=f"screenshot timed out: {exc}") from None
        return Response(content=png, media_type="image/png")

    return r


def create_api(ctx: AppContext) -> FastAPI:
    api = FastAPI(
        title="tissue REST API",
        version=tissue.__version__,
        description="Control and read the running soft-tissue simulation. State-changing calls "
        "need the server's token when it has one (`Authorization: Bearer <token>`).",
    )
    api.state.ctx = ctx
    origins = [ctx.settings.viewer_origin] if ctx.settings.viewer_origin else []
    api.add_middleware(CORSMiddleware, allow_origins=origins, allow_methods=["GET", "POST",
                       "PATCH", "DELETE"], allow_headers=["Authorization", "Content-Type",
                       "X-Tissue-Token"], allow_credentials=False)

    @api.exception_handler(TissueError)
    async def _user_error(_request: Request, exc: TissueError):
        return JSONResponse(status_code=422, content={"detail": str(exc)})

    @api.exception_handler(TimeoutError)
    async def _timeout(_request: Request, exc: TimeoutError):
        return JSONResponse(status_code=503, content={"detail": "the simulation did not answer "
                                                      "in time; try again"})

    api.include_router(build_router())
    return api
