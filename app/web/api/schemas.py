"""Request / response bodies of the REST API (pydantic; they drive the OpenAPI spec).

Every number is validated finite; sizes are bounded so a request cannot make
the server allocate without limit. The parameter bodies are the scene schema's own
tables (:mod:`tissue.spec`), so the OpenAPI document shows every field and the API,
the GUI and scene files accept exactly the same values.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, Strict

from tissue.names import SERVE_MODES
from tissue.spec import GeometrySpec, InteractionSpec, PhysicsSpec, PlaybackSpec, partial_model

# Strict: a JSON ``false`` is not the number 0 (schemathesis' negative checks)
Finite = Annotated[float, Strict(), Field(allow_inf_nan=False)]
BoundedForce = Annotated[float, Strict(), Field(ge=-1e6, le=1e6, allow_inf_nan=False)]


def _not_bool(v: Any) -> Any:
    if isinstance(v, bool):
        raise ValueError("expected an integer, not true / false")
    return v


# an integer that may arrive as 7.0 (JSON Schema allows it) but not as true / false
# (the Field first: after a BeforeValidator pydantic leaves the bounds out of the JSON schema)
Index = Annotated[int, Field(ge=0, le=10_000_000), BeforeValidator(_not_bool)]
MAX_STEPS_PER_REQUEST = 100_000
#: ``GET /api/screenshot.png``: width and height limit, pixels (software WebGL; one at a time).
MAX_SCREENSHOT_SIDE = 2048


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class SessionLoad(BaseModel):
    """One session of this process (``GET /api/sessions``)."""

    id: str
    mode: Literal[SERVE_MODES]  # type: ignore[valid-type]
    origin: Literal["default", "tab", "rest"]
    clients: int = Field(description="browser tabs showing it")
    client_ids: list[int]
    created: float = Field(description="unix time")
    idle_s: float = Field(description="seconds without a tab or REST use (0 while a tab shows it)")
    scene: str
    frame_ms: float = Field(description="server frame time, median of the last 240 frames, ms")
    frame_ms_p95: float
    fps: float = Field(description="achieved simulation frames per second (0 while dormant)")
    dormant: bool = Field(False, description="private mode: no tab and no REST use for a while, "
                          "so no frames (no CPU) until the next call or tab")


class SessionCreated(SessionLoad):
    """``POST /api/sessions``: the new session and the key that proves its ownership."""

    key: str = Field(description="send it as the header X-Session-Key on this session's "
                     "routes (/api/sessions/{id}/...); it is shown only here")


class Health(BaseModel):
    status: Literal["ok", "degraded"] = Field(
        description='"degraded" when the simulation loop has not published a frame for 2 s '
        '(a dormant default session is "ok")')
    scene: str | None = Field(description="the scene's name; null without the token")
    frame_age_s: float = Field(description="seconds since the loop published its last frame")
    frame_ms_median: float
    fps: float
    version: str
    watchdog_cuts: int = Field(0, description="frames and step calls the simulation "
                               "thread's watchdog cut between substeps (over their time budget)")
    mode: Literal[SERVE_MODES] = "shared"  # type: ignore[valid-type]
    sessions: int = Field(1, description="sessions running in this process")
    max_sessions: int = 1
    accepting: bool = Field(True, description="whether this replica can take another session "
                            "(a balancer's readiness signal; also GET /api/ready)")
    session_load: list[SessionLoad] = Field(
        [], description="each session's load and id; the lecturer's token only (empty for "
        "everyone else)")


class Ready(BaseModel):
    accepting: bool
    sessions: int
    max_sessions: int


class SceneInfo(BaseModel):
    name: str
    title: str
    description: str


class SceneRequest(_Strict):
    name: Annotated[str, Field(min_length=1, max_length=256)] = Field(
        description="a built-in scene name, or a file (scene .toml or data file) under the "
        "server's data directory, given relative to it"
    )


class SceneLoaded(BaseModel):
    name: str
    title: str
    particles: int
    lattice: list[int]
    frames: int


class State(BaseModel):
    time: float = Field(description="simulation time, s")
    frame: int
    positions: list[list[float]] = Field(description="physics particles, (N, 3)")
    rest_positions: list[list[float]]
    residual: float = Field(description="max |F| over free particles")
    kinetic_energy: float
    physics_active: bool


class ForceRequest(_Strict):
    particle: Index
    force: tuple[BoundedForce, BoundedForce, BoundedForce]


class Forces(BaseModel):
    forces: list[ForceRequest]


class StepRequest(_Strict):
    steps: Annotated[int, Field(ge=1, le=MAX_STEPS_PER_REQUEST), BeforeValidator(_not_bool)] = 1


class StepResult(BaseModel):
    steps: int
    time: float
    residual: float
    wall_seconds: float


class PlaybackRequest(_Strict):
    playing: Annotated[bool, Strict()] | None = None
    frame: Index | None = None
    speed: Annotated[float, Strict(), Field(ge=0.0, le=10.0, allow_inf_nan=False)] | None = None


class Playback(BaseModel):
    playing: bool
    frame: int
    frames: int
    speed: float


class StepInfo(BaseModel):
    """The step the simulation uses (read-only; :class:`tissue.records.StepSetting`)."""

    integrator: str
    dt: float = Field(description="time step, s")
    substeps: int = Field(description="steps per display frame")
    source: Literal["manual", "provisional", "chosen"]
    reason: str = ""
    precision: str = "float64"


class Params(BaseModel):
    """The adjustable parameters: the scene schema's own ``geometry``, ``physics``,
    ``interaction`` and ``playback`` tables (:mod:`tissue.spec`: every field with its
    default, bounds and description; see docs/scenes.md), and ``step``, read-only:
    the step the simulation uses (``integrator``, ``dt``, ``substeps``, ``source`` manual /
    provisional / chosen, ``reason``); a PATCH naming it is refused."""

    model_config = ConfigDict(extra="forbid")
    geometry: GeometrySpec
    physics: PhysicsSpec
    interaction: InteractionSpec
    playback: PlaybackSpec
    step: StepInfo = Field(description="read-only: the step in use")


class ParamsPatch(BaseModel):
    """A partial parameter change: any of the ``geometry``, ``physics``, ``interaction`` and
    ``playback`` tables, each partial: the scene tables with every field optional
    (:func:`tissue.spec.partial_model`), so every bound is the scene format's (and the whole
    merged scene is validated again; see docs/scenes.md). ``step`` is read-only and not accepted here."""

    model_config = ConfigDict(extra="forbid")
    geometry: partial_model(GeometrySpec) | None = None  # type: ignore[valid-type]
    physics: partial_model(PhysicsSpec) | None = None  # type: ignore[valid-type]
    interaction: partial_model(InteractionSpec) | None = None  # type: ignore[valid-type]
    playback: partial_model(PlaybackSpec) | None = None  # type: ignore[valid-type]

    def to_patch(self) -> dict[str, Any]:
        """The partial dict ``Simulation.update_params`` takes: the fields given, as given (a
        null inside a table is a value: ``physics.tolerance = null`` clears it); a null
        table changes nothing."""
        return {k: v for k, v in self.model_dump(exclude_unset=True).items() if v is not None}


class ErrorBody(BaseModel):
    """A refusal. ``detail`` is a message (user errors: file, field, value, expectation), or
    FastAPI's list of request-validation errors (each with ``loc``, ``msg``, ``input``)."""

    detail: str | list[dict[str, Any]]
