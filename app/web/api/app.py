"""Routes of the REST API.

Handlers never run physics: they read the last published frame, or post a
command to the simulation thread (``session.call`` / ``session.post``) and wait
for its answer. User errors become 422 with a message naming the problem.
Every request passes :class:`tissue_app.web.gateway.Guard` first (Host, Origin, and the
token when the server has one: reads too; only ``/api/health`` is public).
Expensive reads are bounded: one screenshot at a time, ``MESH_CONCURRENCY`` mesh
exports at a time, 429 beyond.
"""

from __future__ import annotations

import asyncio
import tempfile
import threading
import time
from collections.abc import Sequence
from pathlib import Path, PurePosixPath
from typing import Annotated, Literal

from fastapi import APIRouter, Depends, FastAPI, HTTPException, Query, Request
from fastapi.responses import JSONResponse, Response
from starlette.exceptions import HTTPException as StarletteHTTPException

import tissue
from tissue.errors import TissueError
from tissue.scene import Scene, builtin_scene_names, resolve_scene
from tissue.studies.scenes import NO_FILE_SOURCES
from tissue_app.runtime.loop import SimulationStopped
from tissue_app.web.api import schemas as s
from tissue_app.web.api.calibrate import CalibrationJobs, build_calibrate_router
from tissue_app.web.api.classroom import build_class_router
from tissue_app.web.api.limits import BodySizeLimit, StepQueue
from tissue_app.web.api.sessions import build_sessions_router, health_sessions, session_context
from tissue_app.web.context import AppContext, ScreenshotBusy
from tissue_app.web.gateway import Guard, Policy, is_authenticated, redact, role_of

#: ``POST /api/step`` runs in slices of at most this much simulation-thread time, so frames,
#: drags and other requests interleave with a long request.
STEP_SLICE_S = 0.01
#: Wall-clock budget of one ``POST /api/step``: it returns the steps done by then.
STEP_BUDGET_S = 60.0

#: ``/api/health`` says "degraded" when the loop has not published a frame for this long.
HEALTH_STALE_S = 2.0
#: ``GET /api/mesh``: exports encoded at once (each ~0.7 s of CPU for a GLB); more get 429.
MESH_CONCURRENCY = 2
MESH_WAIT_S = 1.0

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
                       ("geometry.base_surface.source", scene.geometry.base_surface.source),
                       ("measurement", scene.measurement or "")):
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


def _step_slice(remaining: int, loop):
    """A simulation-thread command: up to ``remaining`` steps, for at most ``STEP_SLICE_S``,
    then the frame published (``loop.publish_now``: a state read after the answer sees them).

    Returns (steps done, diverged, last ``Simulation.step`` answer)."""

    def steps(sim):
        t_end = time.perf_counter() + STEP_SLICE_S
        chunk = max(1, min(sim.step_setting.substeps, remaining))
        done = 0
        while True:
            n = min(chunk, remaining - done)
            out = sim.step(n)
            done += out["steps"]
            if out["diverged"]:  # the last good state is restored: the request stops
                return done, True, out
            if out["cut"]:  # the watchdog cut this slice: the next slice goes on
                return done, False, out
            if done >= remaining or time.perf_counter() >= t_end:
                return done, False, out

    def run(sim):
        result = steps(sim)
        loop.publish_now()
        return result

    return run


def build_router(prefix: str = "/api", server_routes: bool = True,
                 dependencies: Sequence = ()) -> APIRouter:
    """The routes of one session: today's ``/api/...`` act on the default session, the same
    routes under ``/api/sessions/{session_id}/...`` on that one (``Ctx`` resolves it, see
    :mod:`tissue_app.web.api.sessions`). ``server_routes``: also the routes about the server
    rather than a session (health, scenes). The token is checked before any route, by
    :class:`tissue_app.web.gateway.Guard`."""
    # every route may answer 400 (a body that is not JSON) and 413 (a body over the limit)
    r = APIRouter(prefix=prefix, dependencies=list(dependencies),
                  responses={400: {"model": s.ErrorBody}, 413: {"model": s.ErrorBody}})

    if server_routes:
        @r.get("/health", response_model=s.Health)
        async def health(ctx: Ctx, request: Request):
            """Needs no token; the scene name and the sessions' ids only to an
            authenticated caller. "degraded" when the default session's loop has not
            published a frame for ``HEALTH_STALE_S``. ``accepting``: whether this replica
            can take another session (a balancer's readiness)."""
            # async: it only reads published numbers, so it answers on the event loop even
            # when every worker thread waits on the simulation (e.g. many POST /api/step).
            st = ctx.loop.stats()
            age = st["frame_age_s"]
            sim = ctx.loop.simulation
            authed = is_authenticated(request)
            lecturer = role_of(request.scope) == "admin"
            return s.Health(status="ok" if age <= HEALTH_STALE_S or st["dormant"] else "degraded",
                            scene=sim.scene.name if authed else None,
                            frame_age_s=age,
                            frame_ms_median=st["frame_ms_median"], fps=st["fps"],
                            version=tissue.__version__,
                            watchdog_cuts=getattr(sim, "watchdog_cuts", 0),
                            **health_sessions(ctx, detail=lecturer))

        @r.get("/scenes", response_model=list[s.SceneInfo])
        def scenes():
            out = []
            for name in builtin_scene_names():
                sc = resolve_scene(name)
                out.append(s.SceneInfo(name=name, title=sc.title, description=sc.description))
            return out

    @r.post("/scene", response_model=s.SceneLoaded,
            responses={422: {"model": s.ErrorBody}, 403: {"model": s.ErrorBody}})
    def load_scene(body: s.SceneRequest, ctx: Ctx):
        spec = resolve_scene_request(ctx, body.name)
        if spec not in builtin_scene_names():
            check_scene_files(ctx, resolve_scene(spec), f"scene {body.name!r}")
        sim = ctx.build_simulation(spec)  # validates; raises TissueError -> 422, old scene stays
        ctx.loop.replace_simulation(sim)
        return s.SceneLoaded(**sim.describe())

    @r.get("/state", response_model=s.State)
    def state(ctx: Ctx):
        info = ctx.loop.latest()
        return s.State(time=info.time, frame=info.frame, positions=info.positions.tolist(),
                       rest_positions=info.rest_positions.tolist(), residual=info.residual,
                       kinetic_energy=info.kinetic_energy, physics_active=info.physics_active)

    @r.get("/params", response_model=s.Params)
    def get_params(ctx: Ctx):
        return ctx.loop.call(lambda sim: sim.params(), reads=True)

    @r.patch("/params", response_model=s.Params,
             responses={422: {"model": s.ErrorBody}})
    def patch_params(body: s.ParamsPatch, ctx: Ctx):
        patch = body.to_patch()

        def apply(sim):
            src = ((patch.get("geometry") or {}).get("base_surface") or {}).get("source")
            if isinstance(src, str) and src != sim.scene.geometry.base_surface.source:
                probe = sim.scene.model_copy(deep=True)
                probe.geometry.base_surface.source = src
                check_scene_files(ctx, probe, "params")
            return sim.update_params(patch)

        return ctx.loop.call(apply)

    @r.get("/forces", response_model=s.Forces)
    def get_forces(ctx: Ctx):
        return {"forces": ctx.loop.call(lambda sim: sim.loads(), reads=True)}

    @r.post("/forces", response_model=s.Forces,
            responses={422: {"model": s.ErrorBody}})
    def add_force(body: s.ForceRequest, ctx: Ctx):
        def apply(sim):
            sim.set_load(body.particle, body.force)
            return sim.loads()

        return {"forces": ctx.loop.call(apply)}

    @r.delete("/forces", response_model=s.Forces)
    def clear_forces(ctx: Ctx):
        def apply(sim):
            sim.clear_loads()
            return sim.loads()

        return {"forces": ctx.loop.call(apply)}

    @r.post("/step", response_model=s.StepResult,
            responses={422: {"model": s.ErrorBody}, 429: {"model": s.ErrorBody}})
    async def step(body: s.StepRequest, request: Request, ctx: Ctx):
        """Run ``steps`` physics steps now, in slices of ``STEP_SLICE_S`` simulation-thread
        time (frames and other requests run between slices). Stops early when a step
        diverges (the last good state is restored) or after ``STEP_BUDGET_S`` seconds; ``steps`` in the answer is the number done.
        At most ``MAX_PENDING_STEPS`` calls run at once: more get 429 (try again later).
        async: it awaits the simulation thread without holding a worker thread."""
        queue: StepQueue = request.app.state.step_queue
        if not queue.try_enter():
            raise HTTPException(status_code=429, headers={"Retry-After": "1"}, detail=(
                f"{queue.limit} step calls are already running; try again when one is done"))
        try:
            t0 = time.perf_counter()
            done, stopped, out = 0, False, None
            while done < body.steps and not stopped and \
                    time.perf_counter() - t0 < STEP_BUDGET_S:
                n, stopped, out = await asyncio.wait_for(asyncio.wrap_future(
                    ctx.loop.submit(_step_slice(body.steps - done, ctx.loop))), 30.0)
                done += n
        finally:
            queue.leave()
        return s.StepResult(steps=done, time=out["time"], residual=out["residual"],
                            wall_seconds=time.perf_counter() - t0)

    @r.post("/reset", response_model=s.Playback)
    def reset(ctx: Ctx):
        def apply(sim):
            sim.reset()
            ctx.loop.publish_now()  # a state read after the answer shows the reset
            return sim.playback()

        return ctx.loop.call(apply)

    @r.get("/playback", response_model=s.Playback)
    def get_playback(ctx: Ctx):
        return ctx.loop.call(lambda sim: sim.playback(), reads=True)

    @r.post("/playback", response_model=s.Playback,
            responses={422: {"model": s.ErrorBody}})
    def playback(body: s.PlaybackRequest, ctx: Ctx):
        def apply(sim):
            sim.set_playback(playing=body.playing, frame=body.frame, speed=body.speed)
            return sim.playback()

        return ctx.loop.call(apply)

    @r.get("/mesh", responses={200: {"content": {m: {} for m in MESH_MEDIA.values()}},
                               429: {"model": s.ErrorBody}})
    def mesh(ctx: Ctx, request: Request, format: Literal["glb", "obj", "ply", "stl"] = "glb"):
        """At most ``MESH_CONCURRENCY`` exports at once; a request that finds no free slot
        within ``MESH_WAIT_S`` gets 429."""
        mesh_slots = request.app.state.mesh_slots  # one bound for every session's route
        if not mesh_slots.acquire(timeout=MESH_WAIT_S):
            raise HTTPException(status_code=429, detail="too many mesh exports at once; "
                                "try again", headers={"Retry-After": "1"})
        try:
            # Only the snapshot runs in the simulation thread (~1 ms); encoding the file (a
            # GLB with its texture: ~0.7 s) runs here, so the viewer does not freeze.
            verts, faces, uv = ctx.loop.call(
                lambda sim: (sim.vertices(), sim.display.faces.copy(), sim.display.uv.copy()),
                reads=True)
            data = mesh_file_bytes(verts, faces, uv, format)
        finally:
            mesh_slots.release()
        return Response(content=data, media_type=MESH_MEDIA[format], headers={
            "Content-Disposition": f'attachment; filename="tissue.{format}"'})

    @r.get("/screenshot.png", responses={200: {"content": {"image/png": {}}},
                                         429: {"model": s.ErrorBody},
                                         503: {"model": s.ErrorBody}})
    def screenshot(ctx: Ctx,
                   width: Annotated[int, Query(ge=64, le=s.MAX_SCREENSHOT_SIDE)] = 1280,
                   height: Annotated[int, Query(ge=64, le=s.MAX_SCREENSHOT_SIDE)] = 800):
        """One render at a time (a second request waits briefly, then 429), in a headless
        browser the server owns; each side 64..``MAX_SCREENSHOT_SIDE`` pixels."""
        if ctx.screenshot_png is None:
            raise HTTPException(status_code=503, detail="screenshots are not available")
        try:
            png = ctx.screenshot_png(width, height)
        except ScreenshotBusy as exc:
            raise HTTPException(status_code=429, detail=str(exc),
                                headers={"Retry-After": "5"}) from None
        except TimeoutError as exc:
            st = ctx.settings
            raise HTTPException(status_code=503, detail="screenshot timed out: "
                                f"{redact(str(exc), (st.token, st.admin_token))}") from None
        return Response(content=png, media_type="image/png")

    return r


def create_api(ctx: AppContext) -> FastAPI:
    api = FastAPI(
        title="tissue REST API",
        version=tissue.__version__,
        description="Control and read the running soft-tissue simulation. When the server has "
        "a token every route except /api/health needs it (`Authorization: Bearer <token>`).",
    )
    api.state.ctx = ctx
    api.state.step_queue = StepQueue()
    api.state.mesh_slots = threading.BoundedSemaphore(MESH_CONCURRENCY)
    st = ctx.settings
    # Host / Origin / token checks for every request (one place: tissue_app.web.gateway.Guard).
    if ctx.workers is not None:  # added before the Guard: it runs inside it (token checked)
        from tissue_app.web.forwarding import WorkerRoutes

        api.add_middleware(WorkerRoutes, pool=ctx.workers)
    api.add_middleware(Guard, policy=Policy(token=st.token, admin_token=st.admin_token,
                                            hosts=st.allowed_hosts, port=st.port,
                                            wildcard=st.host in ("0.0.0.0", "::"),
                                            behind_pool=st.behind_pool,
                                            trusted_proxies=st.trusted_proxies))

    @api.exception_handler(TissueError)
    async def _user_error(_request: Request, exc: TissueError):
        return JSONResponse(status_code=422, content={"detail": str(exc)})

    @api.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException):
        headers = dict(exc.headers or {})
        if exc.status_code == 405:  # list every method of the path, not only the matched route
            methods = sorted({m for rt in api.routes if getattr(rt, "path", None) ==
                              request.url.path for m in (getattr(rt, "methods", None) or ())})
            headers["Allow"] = ", ".join(methods)
        return JSONResponse(status_code=exc.status_code, content={"detail": exc.detail},
                            headers=headers)

    @api.exception_handler(SimulationStopped)
    async def _stopped(_request: Request, exc: SimulationStopped):
        return JSONResponse(status_code=503, content={"detail": f"{exc} (the session ended, or "
                                                      "the server is stopping)"})

    @api.exception_handler(TimeoutError)
    async def _timeout(_request: Request, exc: TimeoutError):
        return JSONResponse(status_code=503, content={"detail": "the simulation did not answer "
                                                      "in time; try again"})

    api.include_router(build_router())
    api.state.calibration_jobs = CalibrationJobs()  # the server's stop cancels them
    api.include_router(build_calibrate_router(_ctx, resolve_scene_request,
                                              api.state.calibration_jobs))
    api.include_router(build_sessions_router(build_router))
    api.include_router(build_class_router(resolve_scene_request, check_scene_files))
    # last added = outermost: the body limit runs before anything reads the body
    api.add_middleware(BodySizeLimit)
    return api
