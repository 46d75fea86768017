"""Routes of the REST API.

Handlers never run physics: they read the last published frame, or post a
command to the simulation thread (``session.call`` / ``session.post``) and wait
for its answer. User errors become 422 with a message naming the problem;
state-changing calls need the token when the server has one.
"""

from __future__ import annotations

import hmac
import ipaddress
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path, PurePosixPath
from typing import Annotated, Literal
from urllib.parse import urlsplit

from fastapi import APIRouter, Depends, FastAPI, Header, HTTPException, Query, Request
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import JSONResponse, Response

import tissue
from tissue.errors import TissueError
from tissue.scene import Scene, builtin_scene_names, resolve_scene
from tissue_app.api import schemas as s
from tissue_app.api.sessions import build_sessions_router, health_sessions, session_context
from tissue_app.context import AppContext

#: ``POST /api/step`` runs in slices of at most this much simulation-thread time, so frames,
#: drags and other requests interleave with a long request (reliability issue 6).
STEP_SLICE_S = 0.01
#: Wall-clock budget of one ``POST /api/step``: it returns the steps done by then.
STEP_BUDGET_S = 60.0
#: Scene / base-surface ``source`` values that name no file.
NO_FILE_SOURCES = ("sample", "generated", "", "none")

MESH_MEDIA = {
    "glb": "model/gltf-binary",
    "obj": "text/plain",
    "ply": "application/octet-stream",
    "stl": "model/stl",
}


async def _ctx(request: Request) -> AppContext:
    # async: FastAPI runs sync dependencies on its worker threads; this one must not wait
    # for a free thread (GET /api/health stays answerable when all of them are busy).
    # Under /api/sessions/{session_id}/... it is that session's context.
    return session_context(request)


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
    try:
        target = (root / pure).resolve()
        is_file = target.is_file()
    except (OSError, ValueError) as exc:  # NUL byte, name too long, ...
        raise HTTPException(status_code=422, detail=f"scene {name!r}: not a usable file name "
                            f"({exc})") from None
    if not target.is_relative_to(root):
        raise HTTPException(status_code=403, detail=f"scene {name!r} is outside the data directory")
    if not is_file:
        raise HTTPException(status_code=422, detail=f"scene {name!r}: no such file in the data "
                            "directory")
    return str(target)


def check_scene_files(ctx: AppContext, scene: Scene, what: str) -> None:
    """Refuse (403) a scene whose data or base-surface file lies outside the data directory.

    A scene file inside the data directory may name other files (``data.source``,
    ``geometry.base_surface.source``, resolved relative to the scene file): the
    API opens them only when they, symlinks resolved, are inside it too."""
    root = ctx.settings.data_dir.resolve() if ctx.settings.data_dir else None
    for field, src in (("data.source", scene.data.source),
                       ("geometry.base_surface.source", scene.geometry.base_surface.source)):
        if src in NO_FILE_SOURCES:
            continue
        try:
            target = scene.resolve(src).resolve()
        except (OSError, ValueError) as exc:
            raise HTTPException(status_code=422, detail=f"{what}: {field} = {src!r}: not a "
                                f"usable file name ({exc})") from None
        if root is None or not target.is_relative_to(root):
            raise HTTPException(status_code=403, detail=f"{what}: {field} = {src!r} is outside "
                                "the server's data directory; the API reads only files in it")


def mesh_file_bytes(vertices, faces, uv, fmt: str) -> bytes:
    """One surface file's bytes (what ``Simulation.export_bytes`` writes), from arrays:
    vertices (V, 3) float64, faces (F, 3) int, uv (V, 2) float64."""
    from tissue.export import export_mesh

    with tempfile.TemporaryDirectory() as tmp:
        main = Path(tmp) / f"tissue.{fmt}"
        export_mesh(vertices, faces, uv, None, main)
        return main.read_bytes()


def _step_slice(remaining: int):
    """A simulation-thread command: up to ``remaining`` steps, for at most ``STEP_SLICE_S``.

    Returns (steps done, diverged, last ``Simulation.step`` answer)."""

    def run(sim):
        t_end = time.perf_counter() + STEP_SLICE_S
        chunk = max(1, min(sim.step_setting.substeps, remaining))
        done = 0
        while True:
            n = min(chunk, remaining - done)
            out = sim.step(n)
            done += out["steps"]
            if out["steps"] < n:
                return done, True, out
            if done >= remaining or time.perf_counter() >= t_end:
                return done, False, out

    return run


def build_router(prefix: str = "/api", server_routes: bool = True,
                 dependencies: Sequence = ()) -> APIRouter:
    """The routes of one session: today's ``/api/...`` act on the default session, the same
    routes under ``/api/sessions/{session_id}/...`` on that one (``Ctx`` resolves it, see
    :mod:`tissue_app.api.sessions`). ``server_routes``: also the routes about the server
    rather than a session (health, scenes)."""
    r = APIRouter(prefix=prefix, dependencies=list(dependencies))
    write = [Depends(require_token)]

    if server_routes:
        @r.get("/health", response_model=s.Health)
        async def health(ctx: Ctx):
            # async: it only reads published numbers, so it answers on the event loop even
            # when every worker thread waits on the simulation (e.g. many POST /api/step).
            st = ctx.session.stats()
            return s.Health(status="ok", scene=ctx.session.simulation.scene.name,
                            frame_ms_median=st["frame_ms_median"], fps=st["fps"],
                            version=tissue.__version__, **health_sessions(ctx))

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
        if spec not in builtin_scene_names():
            check_scene_files(ctx, resolve_scene(spec), f"scene {body.name!r}")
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

        def apply(sim):
            src = ((patch.get("geometry") or {}).get("base_surface") or {}).get("source")
            if isinstance(src, str) and src != sim.scene.geometry.base_surface.source:
                probe = sim.scene.model_copy(deep=True)
                probe.geometry.base_surface.source = src
                check_scene_files(ctx, probe, "params")
            return sim.update_params(patch)

        return ctx.session.call(apply)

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
        """Run ``steps`` physics steps now, in slices of ``STEP_SLICE_S`` simulation-thread
        time (frames and other requests run between slices). Stops early when a step
        diverges (the last good state is restored) or after ``STEP_BUDGET_S`` seconds;
        ``steps`` in the answer is the number done."""
        t0 = time.perf_counter()
        done, diverged, out = 0, False, None
        while done < body.steps and not diverged and time.perf_counter() - t0 < STEP_BUDGET_S:
            n, diverged, out = ctx.session.call(_step_slice(body.steps - done))
            done += n
        return s.StepResult(steps=done, time=out["time"], residual=out["residual"],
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
        # Only the snapshot runs in the simulation thread (~1 ms); encoding the file (a GLB
        # with its texture: ~0.7 s) runs here, so the viewer does not freeze meanwhile.
        verts, faces, uv = ctx.session.call(
            lambda sim: (sim.vertices(), sim.display.faces.copy(), sim.display.uv.copy()))
        data = mesh_file_bytes(verts, faces, uv, format)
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


def _origin_allowed(origin: str, request: Request, allowed: list[str], bind_host: str) -> bool:
    """The viewer's origin, or the API's own (see :func:`same_origin`)."""
    return origin in allowed or same_origin(origin, request.headers.get("host", ""), bind_host)


def same_origin(origin: str, host_header: str, bind_host: str) -> bool:
    """Whether a browser ``Origin`` is the server's own: the same host:port as the request's
    ``Host``. On a loopback bind the Host must be a loopback name too, so a DNS-rebound
    foreign name (``evil.example`` resolving to 127.0.0.1) does not count as our own."""
    if urlsplit(origin).netloc != host_header:
        return False
    name = urlsplit(f"//{host_header}").hostname or ""
    return _loopback(name) or not _loopback(bind_host)


def _loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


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

    @api.middleware("http")
    async def _no_cross_site_writes(request: Request, call_next):
        # CORS only hides answers: a foreign page can still *send* a simple POST (e.g.
        # /api/reset, no body) to 127.0.0.1. Browsers send Origin with every such request:
        # refuse state changes from origins other than the viewer's and the API's own.
        origin = request.headers.get("origin")
        if request.method not in ("GET", "HEAD", "OPTIONS") and origin is not None and \
                not _origin_allowed(origin, request, origins, ctx.settings.host):
            return JSONResponse(status_code=403, content={
                "detail": f"cross-origin {request.method} from {origin} refused"})
        return await call_next(request)

    @api.exception_handler(TissueError)
    async def _user_error(_request: Request, exc: TissueError):
        return JSONResponse(status_code=422, content={"detail": str(exc)})

    @api.exception_handler(TimeoutError)
    async def _timeout(_request: Request, exc: TimeoutError):
        return JSONResponse(status_code=503, content={"detail": "the simulation did not answer "
                                                      "in time; try again"})

    api.include_router(build_router())
    api.include_router(build_sessions_router(build_router, require_token))
    return api
